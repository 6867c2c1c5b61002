// Fuzz target: checkpoint reading (the zip archive, the pickle VM, tensor views on their
// storages) and the conversion plan (the constructor string and the tensor set).
#include <cstddef>
#include <cstdint>
#include <string>
#include <vector>

#include "convert.h"
#include "pth_reader.h"

extern "C" int LLVMFuzzerTestOneInput(const uint8_t* data, size_t size) {
  mut3r::PthCheckpoint ckpt;
  std::string err;
  if (ckpt.open_memory(data, size, &err) != mut3r::Status::ok) return 0;
  std::vector<float> values;
  std::vector<mut3r::CheckpointTensorInfo> infos;
  for (const mut3r::PthTensor& t : ckpt.tensors) {
    infos.push_back(mut3r::CheckpointTensorInfo{t.name, t.shape});
    if (t.numel() <= (int64_t(1) << 16)) (void)ckpt.to_f32(t, &values, &err);
  }
  mut3r::ConversionPlan plan;
  (void)mut3r::plan_conversion(infos, ckpt.constructor(), &plan, &err);
  return 0;
}
