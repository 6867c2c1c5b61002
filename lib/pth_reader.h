// Reading PyTorch `.pth` checkpoints (torch.save's zip format) without torch.
//
// A checkpoint is an uncompressed ("stored") zip archive holding `<prefix>/data.pkl` (a pickle),
// `<prefix>/version` and one raw little-endian buffer per storage, `<prefix>/data/<key>`. The
// pickle is run by a small VM that knows only the opcodes and globals torch.save emits for a
// `{'model': state_dict, 'args': ..., 'epoch': ...}` checkpoint; unknown globals become opaque
// objects. Tensor data is not copied: tensors refer to their storage inside the mapped file.
//
// Every malformed input (truncated file, bad zip, bad pickle, out-of-range storage, huge sizes)
// gives a failure status and a message; nothing is read out of bounds and no allocation is sized
// from an unchecked field.
#pragma once

#include <cstddef>
#include <cstdint>
#include <map>
#include <string>
#include <vector>

#include "mapped_file.h"
#include "mut3r/status.h"

namespace mut3r {

enum class PthDType : int { f32, f16, bf16, f64, other };
const char* pth_dtype_name(PthDType t);

// One storage record of the archive, as typed by its persistent id.
struct PthStorage {
  std::string key;        // record name below <prefix>/data/
  std::string type_name;  // e.g. "FloatStorage"
  PthDType dtype = PthDType::other;
  size_t elem_size = 0;           // bytes per element
  int64_t numel = 0;              // elements, as declared by the persistent id
  const uint8_t* data = nullptr;  // inside the archive (not necessarily aligned)
  size_t nbytes = 0;              // numel * elem_size (checked against the record size)
};

// A tensor of the state dict: a strided view of a storage.
struct PthTensor {
  std::string name;             // state_dict key, a leading "module." removed
  std::vector<int64_t> shape;   // PyTorch order, outermost first
  std::vector<int64_t> stride;  // in elements
  int64_t offset = 0;           // storage offset, in elements
  int storage = -1;             // index into PthCheckpoint::storages()
  int64_t numel() const;
  bool contiguous() const;  // row-major contiguous (any offset)
};

class PthCheckpoint {
 public:
  PthCheckpoint() = default;
  ~PthCheckpoint();
  PthCheckpoint(const PthCheckpoint&) = delete;
  PthCheckpoint& operator=(const PthCheckpoint&) = delete;

  // Maps the file read-only and parses it. io_error if it cannot be opened; format_error for a
  // malformed archive or pickle; unsupported for valid input this reader does not handle
  // (compressed or encrypted entries, big-endian archives, unknown opcodes).
  Status open(const std::string& path, std::string* err);
  // Parses a caller-owned blob in place (it must outlive this object).
  Status open_memory(const void* data, size_t size, std::string* err);

  // The state dict, in checkpoint order. Public so that callers (and tests) may edit the list.
  std::vector<PthTensor> tensors;

  const std::vector<PthStorage>& storages() const { return storages_; }
  const PthTensor* find(const std::string& name) const;

  // args.model: the constructor string ("" when the checkpoint has none).
  const std::string& constructor() const { return constructor_; }
  // Class of ckpt['args'] ("argparse.Namespace", "omegaconf.dictconfig.DictConfig", ...).
  const std::string& args_type() const { return args_type_; }
  // Archive prefix in front of data.pkl (e.g. "model/" or "archive/").
  const std::string& prefix() const { return prefix_; }
  bool has_epoch() const { return has_epoch_; }
  int64_t epoch() const { return epoch_; }
  // Number of stripped "module." prefixes.
  int stripped_module_prefixes() const { return stripped_module_; }

  // The tensor's bytes inside the archive when it is a contiguous little-endian f32 tensor on a
  // little-endian host (zero copy; may be unaligned: read with memcpy). nullptr otherwise.
  const void* f32_bytes(const PthTensor& t) const;
  // Materialises the tensor as contiguous f32 (converting f16/bf16/f64, honouring offset and
  // strides). Re-checks the view against its storage, so an edited PthTensor cannot read out of
  // bounds. `dst` must hold t.numel() floats.
  Status to_f32(const PthTensor& t, float* dst, size_t dst_count, std::string* err) const;
  Status to_f32(const PthTensor& t, std::vector<float>* out, std::string* err) const;

 private:
  Status parse(std::string* err);
  void reset();
  const uint8_t* base_ = nullptr;
  size_t size_ = 0;
  MappedFile map_;  // open when we own a mapping
  std::vector<PthStorage> storages_;
  std::map<std::string, size_t> index_;
  std::string constructor_, args_type_, prefix_;
  bool has_epoch_ = false;
  int64_t epoch_ = 0;
  int stripped_module_ = 0;
};

// --- Lower-level pieces, exposed for tests and tools ---

// One entry of a zip central directory.
struct ZipEntry {
  std::string name;
  uint64_t data_offset = 0;  // of the (stored) payload
  uint64_t size = 0;
  uint16_t method = 0;  // 0 = stored
};
// Reads the central directory (zip64 aware). Compressed or encrypted entries are refused
// (unsupported) with the entry's name.
Status zip_read_directory(const uint8_t* data, size_t size, std::vector<ZipEntry>* entries,
                          std::string* err);

}  // namespace mut3r
