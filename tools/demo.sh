#!/usr/bin/env bash
# Installs, builds, converts the shipped tiny model and runs mut3r_edge on the shipped frames.
# Output goes to ./demo-out (point cloud, depth, confidence, trajectory, motion maps).
set -euo pipefail
cd "$(dirname "$0")/.."
bash tools/install-deps.sh
cmake -S . -B build -DCMAKE_BUILD_TYPE=Release -DMUT3R_BUILD_TESTS=OFF
cmake --build build -j"$(nproc)" --target mut3r_edge mut3r_convert
./build/apps/mut3r_convert tests/data/golden/tiny-dpt/model.pth build/tiny-dpt.gguf
./build/apps/mut3r_edge -m build/tiny-dpt.gguf -o demo-out "$@" tests/data/golden/tiny-dpt/frames
