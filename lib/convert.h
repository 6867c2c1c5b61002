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

struct ConvertOptions {
  GgmlType type = GgmlType::f32;  // only f32 for now; f16 / q8_0 are refused as unsupported
  std::string name;               // general.name; default: the output file's stem
  std::string constructor;        // overrides the checkpoint's args.model when not empty
};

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

}  // namespace mut3r
