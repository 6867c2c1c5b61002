// Shared helpers for the tests: golden file access and tensor comparisons.
#pragma once

#include <doctest/doctest.h>

#include <algorithm>
#include <cmath>
#include <cstdio>
#include <string>
#include <vector>

#include "mut3r/io.h"

namespace test {

inline std::string data_dir() { return MUT3R_TEST_DATA; }
inline std::string out_dir() { return MUT3R_TEST_OUT; }
inline std::string golden(const std::string& model) { return data_dir() + "/golden/" + model; }

inline std::string frame_tag(int t) {
  char b[16];
  std::snprintf(b, sizeof b, "%03d", t);
  return b;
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

}  // namespace test
