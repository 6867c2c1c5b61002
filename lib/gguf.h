// GGUF v3 reading (mmap'd, zero-copy) and writing.
// Format: https://github.com/ggerganov/ggml/blob/master/docs/gguf.md
// Tensor dims are stored ggml-style (ne[0] is the innermost, fastest-varying dimension);
// the helpers below speak PyTorch order (outermost first) to the rest of the library.
#pragma once

#include <cstddef>
#include <cstdint>
#include <map>
#include <string>
#include <vector>

#include "mapped_file.h"
#include "mut3r/model_config.h"
#include "mut3r/status.h"

namespace mut3r {

enum class GgmlType : uint32_t { f32 = 0, f16 = 1, q8_0 = 8 };

const char* ggml_type_name(GgmlType t);
// Bytes for `n` elements of a row of type t (n must be a multiple of the block size).
size_t ggml_row_bytes(GgmlType t, int64_t n);

// Tensors and bytes per storage type (converter logs, benchmark headers).
struct GgmlTypeTally {
  size_t n[3] = {}, bytes[3] = {};  // f32, f16, q8_0
  void add(GgmlType t, size_t nbytes);
  // "424 f32 (2291240 bytes), 120 q8_0 (567936 bytes)"; the types present, in that order.
  std::string str() const;
};

struct GgufTensor {
  std::string name;
  GgmlType type = GgmlType::f32;
  std::vector<int64_t> shape;  // PyTorch order, outermost first
  const void* data = nullptr;  // points into the mapping
  size_t nbytes = 0;
  int64_t numel() const;
};

// A GGUF metadata value: only the kinds this project writes and reads.
struct GgufValue {
  enum Kind { u32, i32, f32, boolean, str, arr_i32 } kind = u32;
  uint32_t u = 0;
  int32_t i = 0;
  float f = 0;
  bool b = false;
  std::string s;
  std::vector<int32_t> ai;
};

class GgufFile {
 public:
  GgufFile() = default;
  ~GgufFile();
  GgufFile(const GgufFile&) = delete;
  GgufFile& operator=(const GgufFile&) = delete;

  // Maps the file read-only, every page brought in (or, with `read`, reads it into memory:
  // MappedFile::Access). Any malformed or truncated content is a format_error naming what is
  // wrong; nothing is read out of bounds.
  Status open(const std::string& path, std::string* err, bool read = false);
  // Parses a caller-owned blob in place (it must outlive this object). No copy.
  Status open_memory(const void* data, size_t size, std::string* err);

  const GgufTensor* tensor(const std::string& name) const;
  const std::vector<GgufTensor>& tensors() const { return tensors_; }
  const GgufValue* value(const std::string& key) const;
  const std::map<std::string, GgufValue>& values() const { return kv_; }

  size_t size_bytes() const { return size_; }

 private:
  Status parse(std::string* err);
  const uint8_t* base_ = nullptr;
  size_t size_ = 0;
  MappedFile map_;  // open when we own a mapping
  std::map<std::string, GgufValue> kv_;
  std::vector<GgufTensor> tensors_;
  std::map<std::string, size_t> index_;
};

class GgufWriter {
 public:
  void set(const std::string& key, const GgufValue& v);
  void set_u32(const std::string& key, uint32_t v);
  void set_i32(const std::string& key, int32_t v);
  void set_f32(const std::string& key, float v);
  void set_bool(const std::string& key, bool v);
  void set_str(const std::string& key, const std::string& v);
  void set_arr_i32(const std::string& key, const std::vector<int32_t>& v);
  // Copies nothing: `data` must stay valid until write() returns.
  void add_tensor(const std::string& name, GgmlType type, const std::vector<int64_t>& shape,
                  const void* data, size_t nbytes);
  Status write(const std::string& path, std::string* err) const;

 private:
  std::vector<std::pair<std::string, GgufValue>> kv_;
  struct T {
    std::string name;
    GgmlType type;
    std::vector<int64_t> shape;
    const void* data;
    size_t nbytes;
  };
  std::vector<T> tensors_;
};

// ModelConfig <-> "cut3r.*" metadata (general.architecture = "cut3r").
void config_to_gguf(const ModelConfig& cfg, GgufWriter* w);
Status config_from_gguf(const GgufFile& f, ModelConfig* cfg, std::string* err);

// Every tensor of expected_tensors(cfg) is present with its shape and a supported type, and
// no other tensor is. The error names the first tensor at fault.
Status validate_tensors(const GgufFile& f, const ModelConfig& cfg, std::string* err);

// The shape a tensor of `spec` is stored with as `type`: the spec's (PyTorch order), except
// Q8_0 convolution weights, which are tap-major, [out, k, k, in] (each block of 32 is then 32
// input channels at one tap; see kernels::Conv2dArgs).
std::vector<int64_t> stored_shape(const TensorSpec& spec, GgmlType type);

}  // namespace mut3r
