// CUT3R checkpoint (.pth) -> GGUF conversion.
//
// The checkpoint's tensors are checked against the config derived from it: every tensor of
// expected_tensors() must be present with its exact shape, the only other tensors allowed are
// unused_tensors() (ray-map encoder, masked tokens, DPT aliases, refinenet4.resConfUnit1), and
// anything else is refused with a message naming the tensor.
#pragma once

#include <string>
#include <vector>

#include "gguf.h"
#include "mut3r/model_config.h"
#include "mut3r/status.h"
#include "pth_reader.h"

namespace mut3r {

// Weight storage policy. `type` is the target of the weight matrices (Linear layers and the
// patch embedding); the other tensors keep more precision:
//  - norms, biases, tokens, positional data, memory and transposed-conv weights: f32 (the
//    engine reads them as plain floats; they are a fraction of a percent of the bytes);
//  - Conv2d weights (the DPT head): with q8_0, Q8_0 stored tap-major (stored_shape()) when
//    the input channels are a multiple of 32 (the int8 path); otherwise f32, the operand the
//    f32 convolution kernel reads in place;
//  - matrices whose name matches a keep pattern: one step up (q8_0 -> f16, f16 -> f32), or
//    the type the pattern names ("PATTERN=f32"); convolutions matching one: f32 (or the type
//    named);
//  - with q8_0, a matrix whose rows are not a multiple of 32 (the block rule): f16.
// Keep patterns are shell globs on GGUF tensor names ('*' also matches dots).
struct ConvertOptions {
  GgmlType type = GgmlType::f32;
  std::vector<std::string> keep;  // "GLOB" or "GLOB=f32|f16"; see keep_given
  bool keep_given = false;        // keep replaces default_keep_patterns() (else it is unused)
  std::string name;               // general.name; default: the output file's stem
  std::string constructor;        // overrides the checkpoint's args.model when not empty
};

// The default keep list: the patch embedding and the heads' last layers (the layers whose
// error reaches the outputs unfiltered). docs/quantization.md has what each choice costs.
std::vector<std::string> default_keep_patterns();
// The keep patterns `opt` applies (its own or the defaults).
std::vector<std::string> effective_keep_patterns(const ConvertOptions& opt);
// invalid_argument naming the pattern if one is empty or names a type other than f32 / f16.
Status check_keep_patterns(const std::vector<std::string>& keep, std::string* err);
// The type the converter stores `spec` as under `opt` (patterns assumed valid).
GgmlType storage_type(const TensorSpec& spec, const ConvertOptions& opt);
// 1x1 convolutions with fewer outputs stay f32 under --type q8_0 (see storage_type): the
// f32 kernels' few-output path (outputs below their micro-tile's 6 rows).
constexpr int64_t kQ8Conv1x1MinOutputs = 6;
// f32 values of `spec` (PyTorch order) -> its bytes stored as `type` (row rule already
// checked), in the layout of stored_shape(spec, type).
void encode_tensor(const float* x, const TensorSpec& spec, GgmlType type,
                   std::vector<uint8_t>* out);

// A checkpoint tensor as the validation sees it.
struct CheckpointTensorInfo {
  std::string name;  // torch name ("module." already removed)
  std::vector<int64_t> shape;
};

struct ConversionPlan {
  ModelConfig cfg;
  struct Entry {
    std::string gguf_name;
    std::string torch_name;
    std::vector<int64_t> shape;
    size_t source = 0;  // index into the checkpoint tensor list
    TensorUse use = TensorUse::param;
  };
  std::vector<Entry> tensors;       // in expected_tensors() order
  std::vector<std::string> unused;  // checkpoint tensors accepted and skipped
};

// Derives the config from (names, shapes) and the constructor string and checks the tensor set.
// model_mismatch naming the tensor for a missing, unknown, duplicated or mis-shaped tensor;
// invalid_argument / unsupported for a constructor this engine cannot run.
Status plan_conversion(const std::vector<CheckpointTensorInfo>& tensors,
                       const std::string& constructor, ConversionPlan* plan, std::string* err);

// Converts an opened checkpoint and writes `out_path` atomically (via out_path + ".tmp").
// `log` (optional) receives a few human-readable lines: constructor, config, tensors written.
Status convert_checkpoint(const PthCheckpoint& ckpt, const std::string& out_path,
                          const ConvertOptions& opt, std::string* err, std::string* log);
// Opens `in_path` and converts it.
Status convert_checkpoint(const std::string& in_path, const std::string& out_path,
                          const ConvertOptions& opt, std::string* err, std::string* log);

// One-line summaries, for logs.
std::string describe_config(const ModelConfig& cfg);

// ---------------------------------------------------------------------------------------------
// Seeded random models of the released architectures, for benchmarks and tests.
//
// Presets:
//   cut3r-224-linear       the released 224 linear checkpoint's architecture
//   cut3r-512-dpt          the released 512 DPT checkpoint's architecture
//   cut3r-mini-224-linear  the same structure, small: encoder 256 x 6 (4 heads), decoder 192 x 4
//   cut3r-mini-512-dpt     (3 heads; state stream 4 heads), state 256, memory 64, DPT 64/32/
//                          24,48,96,192. Head widths are the released ones (64, 48, 128).
// The full presets use the released constructor strings verbatim (state_dec_num_heads and
// local_mem_size absent: 16 and 256).

// The preset names, in the order above.
std::vector<std::string> random_model_presets();

// The preset's constructor string and the torch-named tensor shapes of its checkpoint (the
// image-only tensors; the ray-map encoder and aliases are not synthesised).
Status random_model_checkpoint(const std::string& preset, std::string* constructor,
                               std::vector<CheckpointTensorInfo>* tensors, std::string* err);

// The preset's config, derived exactly as the converter derives a checkpoint's: from the
// synthesised shapes and the constructor string, through plan_conversion(). `plan` (optional)
// receives the whole plan. invalid_argument for an unknown preset.
Status random_model_config(const std::string& preset, ModelConfig* cfg, std::string* err,
                           ConversionPlan* plan = nullptr);

// Writes a GGUF model of the preset with weights drawn deterministically from `seed` (the
// same preset, seed and options give a byte-identical file on every run; see convert.cpp for
// the distributions). Metadata as a converted checkpoint, plus cut3r.random_preset and
// cut3r.random_seed (decimal string). opt.type and opt.keep as for a checkpoint (each tensor is
// drawn in f32, then stored); opt.name sets general.name
// (default: the output file's stem); opt.constructor, if set, replaces the preset's constructor
// string (the shapes stay the preset's). The file is written atomically, one tensor in memory
// at a time (peak memory is the largest tensor, not the model). `log` as convert_checkpoint.
Status write_random_model(const std::string& preset, const std::string& out_path, uint64_t seed,
                          const ConvertOptions& opt, std::string* err, std::string* log);

}  // namespace mut3r
