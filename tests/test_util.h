// Shared helpers for the tests: golden file access, tensor comparisons, guarded blobs.
#pragma once

#include <doctest/doctest.h>
#include <sys/mman.h>
#include <unistd.h>

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cstdio>
#include <cstring>
#include <filesystem>
#include <fstream>
#include <iterator>
#include <string>
#include <vector>

#include "mut3r/io.h"
#include "mut3r/model_config.h"

namespace test {

// A blob that ends at an inaccessible page (to within `align` bytes, keeping its start aligned),
// so that reading past its end crashes the test instead of reading whatever memory follows.
class GuardedBlob {
 public:
  explicit GuardedBlob(size_t capacity) : capacity_(capacity) {
    const size_t page = size_t(sysconf(_SC_PAGESIZE));
    len_ = (capacity + 64 + page - 1) / page * page + page;
    void* m = mmap(nullptr, len_, PROT_READ | PROT_WRITE, MAP_PRIVATE | MAP_ANONYMOUS, -1, 0);
    REQUIRE(m != MAP_FAILED);
    map_ = static_cast<uint8_t*>(m);
    guard_ = map_ + len_ - page;
    REQUIRE(mprotect(guard_, page, PROT_NONE) == 0);
  }
  ~GuardedBlob() { munmap(map_, len_); }
  GuardedBlob(const GuardedBlob&) = delete;
  GuardedBlob& operator=(const GuardedBlob&) = delete;
  // The first n bytes of src (n <= capacity), placed against the guard page.
  uint8_t* place(const uint8_t* src, size_t n, size_t align = 64) {
    REQUIRE(n <= capacity_);
    uint8_t* p = guard_ - (n + align - 1) / align * align;
    std::memcpy(p, src, n);
    return p;
  }

 private:
  uint8_t* map_ = nullptr;
  uint8_t* guard_ = nullptr;
  size_t len_ = 0, capacity_ = 0;
};

// A whole file's bytes (the test fails if it cannot be read).
inline std::vector<uint8_t> read_bytes(const std::string& path) {
  std::ifstream f(path, std::ios::binary);
  REQUIRE_MESSAGE(f.good(), "cannot read " << path);
  return std::vector<uint8_t>((std::istreambuf_iterator<char>(f)), std::istreambuf_iterator<char>());
}

inline std::string data_dir() { return MUT3R_TEST_DATA; }
inline std::string out_dir() { return MUT3R_TEST_OUT; }
inline std::string golden(const std::string& model) { return data_dir() + "/golden/" + model; }
inline bool exists(const std::string& path) { return std::filesystem::exists(path); }

// Subdirectories of dir, sorted (none if it does not exist).
inline std::vector<std::string> subdirectories(const std::string& dir) {
  std::vector<std::string> names;
  if (!exists(dir)) return names;
  for (const auto& e : std::filesystem::directory_iterator(dir))
    if (e.is_directory()) names.push_back(e.path().filename().string());
  std::sort(names.begin(), names.end());
  return names;
}

// The golden models: every directory of `root` (tests/data/golden) with a model.pth, sorted.
// The shipped ones (tiny-linear, tiny-dpt, tiny-dpt-portrait, tiny-linear-p8) and any other
// golden directory of the same layout (tests/data/README.md) dropped there are converted
// (convert_golden.cmake) and checked by the golden tests, the quantization tests, the MUT3R
// variants and the preprocessing cases.
inline std::vector<std::string> golden_models(const std::string& root = data_dir() + "/golden") {
  std::vector<std::string> names;
  for (const std::string& d : subdirectories(root))
    if (std::filesystem::is_regular_file(root + "/" + d + "/model.pth")) names.push_back(d);
  return names;
}
// The two main golden models, which the tests also name (and whose intermediates are
// required; tiny-dpt has the MUT3R runs and the preprocessing cases those tests name). Every
// other one (tiny-dpt-portrait and tiny-linear-p8, shipped with outputs, intermediates and,
// the first, two MUT3R runs, and any dropped beside them) goes through the generic cases.
inline bool main_golden_model(const std::string& model) {
  return model == "tiny-linear" || model == "tiny-dpt";
}

inline std::string frame_tag(int t) {
  char b[16];
  std::snprintf(b, sizeof b, "%03d", t);
  return b;
}

// A golden model's frame count: its inputs/img_XXX.npy files, consecutive from 000.
inline int golden_frames(const std::string& model) {
  int n = 0;
  while (exists(golden(model) + "/inputs/img_" + frame_tag(n) + ".npy")) n++;
  REQUIRE_MESSAGE(n >= 2, model << ": a golden model needs two or more frames in inputs/");
  return n;
}

inline mut3r::NpyArray load_npy(const std::string& path) {
  mut3r::NpyArray a;
  std::string err;
  mut3r::Status s = mut3r::npy_read(path, &a, &err);
  REQUIRE_MESSAGE(s == mut3r::Status::ok, err);
  return a;
}

struct Diff {
  double max_abs = 0;  // max |a - b|
  double max_ref = 0;  // max |b|
  bool finite = true;
};

inline Diff diff(const float* a, const float* b, size_t n) {
  Diff d;
  for (size_t i = 0; i < n; i++) {
    if (!std::isfinite(a[i])) d.finite = false;
    d.max_abs = std::max(d.max_abs, double(std::fabs(a[i] - b[i])));
    d.max_ref = std::max(d.max_ref, double(std::fabs(b[i])));
  }
  return d;
}

// max|a - b| <= rel * max|ref|
inline void check_rel(const std::string& what, const float* a, const std::vector<float>& ref,
                      size_t n, double rel) {
  REQUIRE_MESSAGE(n == ref.size(), what << ": size " << n << " vs golden " << ref.size());
  const Diff d = diff(a, ref.data(), n);
  CHECK_MESSAGE(d.finite, what << ": non-finite values");
  CHECK_MESSAGE(d.max_abs <= rel * d.max_ref,
                what << ": max|diff| " << d.max_abs << " > " << rel << " * max|ref| " << d.max_ref);
}

// max|a - b| <= tol
inline void check_abs(const std::string& what, const float* a, const std::vector<float>& ref,
                      size_t n, double tol) {
  REQUIRE_MESSAGE(n == ref.size(), what << ": size " << n << " vs golden " << ref.size());
  const Diff d = diff(a, ref.data(), n);
  CHECK_MESSAGE(d.finite, what << ": non-finite values");
  CHECK_MESSAGE(d.max_abs <= tol, what << ": max|diff| " << d.max_abs << " > " << tol);
}

// Every field of two configs is equal.
inline void check_same_config(const mut3r::ModelConfig& a, const mut3r::ModelConfig& b) {
  CHECK(a.patch_size == b.patch_size);
  CHECK(a.enc_dim == b.enc_dim);
  CHECK(a.enc_depth == b.enc_depth);
  CHECK(a.enc_heads == b.enc_heads);
  CHECK(a.dec_dim == b.dec_dim);
  CHECK(a.dec_depth == b.dec_depth);
  CHECK(a.dec_heads == b.dec_heads);
  CHECK(a.state_heads == b.state_heads);
  CHECK(a.state_size == b.state_size);
  CHECK(a.state_pos_width == b.state_pos_width);
  CHECK(a.mem_size == b.mem_size);
  CHECK(a.mem_dim == b.mem_dim);
  CHECK(a.mem_heads == b.mem_heads);
  CHECK(a.mem_depth == b.mem_depth);
  CHECK(a.mlp_ratio == b.mlp_ratio);
  CHECK(a.rope_base == b.rope_base);
  CHECK(a.rope_f0 == b.rope_f0);
  CHECK(a.ln_eps == b.ln_eps);
  CHECK(a.head_type == b.head_type);
  CHECK(a.final_transform_blocks == b.final_transform_blocks);
  CHECK(a.final_transform_heads == b.final_transform_heads);
  CHECK(a.pose_mlp_hidden == b.pose_mlp_hidden);
  CHECK(a.linear_hidden == b.linear_hidden);
  CHECK(a.dpt_feature_dim == b.dpt_feature_dim);
  CHECK(a.dpt_last_dim == b.dpt_last_dim);
  for (int k = 0; k < 4; ++k) CHECK(a.dpt_layer_dims[k] == b.dpt_layer_dims[k]);
  CHECK(a.train_size == b.train_size);
}

}  // namespace test
