#!/usr/bin/env bash
# Installs, builds and runs the whole test suite: natively, once more built with
# AddressSanitizer + UndefinedBehaviorSanitizer, once per x86 kernel variant, and
# cross-compiled for aarch64 and armv7 under qemu-user (tools/cross-test.sh).
set -euo pipefail
cd "$(dirname "$0")/.."
bash tools/install-deps.sh --cross
cmake -S . -B build -DCMAKE_BUILD_TYPE=Release
cmake --build build -j"$(nproc)"
ctest --test-dir build --output-on-failure -j"$(nproc)"
# Sanitized: any invalid access or undefined behaviour aborts the test that reaches it (bad
# input read past an end or misaligned, a null passed to memcpy, ...). The kernels' scalar
# versions only (MUT3R_SIMD=OFF): the input handling is the library's, and the ISA variants,
# checked against those versions, would triple the build.
cmake -S . -B build-sanitize -DCMAKE_BUILD_TYPE=Release -DMUT3R_SANITIZE=ON -DMUT3R_SIMD=OFF \
      -DMUT3R_BUILD_BENCH=OFF
cmake --build build-sanitize -j"$(nproc)"
ctest --test-dir build-sanitize --output-on-failure -j"$(nproc)"
NATIVE_BUILD=build JOBS="$(nproc)" bash tools/cross-test.sh
