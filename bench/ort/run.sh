#!/usr/bin/env bash
# ONNX Runtime CPU baseline for the 512x384 encoder: installs onnxruntime-node (pinned in
# package-lock.json) if needed, then runs bench.js with the given options.
# usage: bash bench/ort/run.sh [--threads 2] [--warmup 2] [--runs 7] [--seed 0]
set -euo pipefail
cd "$(dirname "$0")"

if [ ! -d node_modules/onnxruntime-node ]; then
  # The CPU provider ships inside the npm package; skip the optional CUDA download.
  ONNXRUNTIME_NODE_INSTALL=skip npm ci --no-audit --no-fund
fi

echo "cpu: $(grep -m1 'model name' /proc/cpuinfo | cut -d: -f2- | sed 's/^ *//'), $(nproc) logical cores"
echo "load average before: $(cut -d' ' -f1-3 /proc/loadavg)"
node bench.js "$@"
echo "load average after: $(cut -d' ' -f1-3 /proc/loadavg)"
