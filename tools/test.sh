#!/usr/bin/env bash
# Installs, builds and runs the whole test suite: natively, once per x86 kernel variant, and
# cross-compiled for aarch64 and armv7 under qemu-user (tools/cross-test.sh).
set -euo pipefail
cd "$(dirname "$0")/.."
bash tools/install-deps.sh --cross
cmake -S . -B build -DCMAKE_BUILD_TYPE=Release
cmake --build build -j"$(nproc)"
ctest --test-dir build --output-on-failure -j"$(nproc)"
NATIVE_BUILD=build JOBS="$(nproc)" bash tools/cross-test.sh
