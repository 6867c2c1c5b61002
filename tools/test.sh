#!/usr/bin/env bash
# Installs, builds and runs the whole test suite: natively, once more built with
# AddressSanitizer + UndefinedBehaviorSanitizer, once per x86 kernel variant, and
# cross-compiled for aarch64 and armv7 under qemu-user (tools/cross-test.sh).
set -euo pipefail
cd "$(dirname "$0")/.."
bash tools/install-deps.sh --test
cmake -S . -B build -DCMAKE_BUILD_TYPE=Release
cmake --build build -j"$(nproc)"
ctest --test-dir build --output-on-failure -j"$(nproc)"
# Sanitized: any invalid access or undefined behaviour aborts the test that reaches it (bad
# input read past an end or misaligned, a null passed to memcpy, a NaN converted to an
# integer, ...). Built with clang, whose UndefinedBehaviorSanitizer checks more than GCC's
# (float-to-integer conversions, offsets added to a null pointer). The kernels' scalar
# versions only (MUT3R_SIMD=OFF): the input handling is the library's, and the ISA variants,
# checked against those versions, would triple the build.
CC=clang-14 CXX=clang++-14 cmake -S . -B build-sanitize-clang -DCMAKE_BUILD_TYPE=Release \
      -DMUT3R_SANITIZE=ON -DMUT3R_SIMD=OFF -DMUT3R_BUILD_BENCH=OFF
cmake --build build-sanitize-clang -j"$(nproc)"
ctest --test-dir build-sanitize-clang --output-on-failure -j"$(nproc)"
NATIVE_BUILD=build JOBS="$(nproc)" bash tools/cross-test.sh
