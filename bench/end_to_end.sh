#!/usr/bin/env bash
# End-to-end benchmark at the released shapes: the 224 linear and 512x384 DPT architectures,
# each in f32, f16 and q8_0, ungated / two-pass / streaming, through bench_stream.
#
# Usage: bench/end_to_end.sh [BUILD_DIR] [MODEL_DIR]
#   BUILD_DIR  a Release build with bench_stream and mut3r_convert (default: build)
#   MODEL_DIR  where the seeded random models are written if missing (default:
#              BUILD_DIR/models; about 10 GB for the six files)
# Environment: THREADS (2), FRAMES (2), WARMUP (1), MODES (ungated,two-pass,streaming),
#              ARCHS (cut3r-224-linear cut3r-512-dpt), TYPES (f32 f16 q8_0),
#              WEIGHTS (map; or read: bench_stream --weights read).
# Prints each bench_stream report in full; timings need an otherwise idle machine (the cpu
# column of each report says whether it was).
set -euo pipefail

BUILD="${1:-build}"
MODELS="${2:-$BUILD/models}"
THREADS="${THREADS:-2}"
FRAMES="${FRAMES:-2}"
WARMUP="${WARMUP:-1}"
MODES="${MODES:-ungated,two-pass,streaming}"
ARCHS="${ARCHS:-cut3r-224-linear cut3r-512-dpt}"
TYPES="${TYPES:-f32 f16 q8_0}"
WEIGHTS="${WEIGHTS:-map}"

for exe in "$BUILD/bench/bench_stream" "$BUILD/apps/mut3r_convert"; do
  [ -x "$exe" ] || { echo "end_to_end.sh: $exe not found (build $BUILD first)" >&2; exit 1; }
done
mkdir -p "$MODELS"

for arch in $ARCHS; do
  for type in $TYPES; do
    model="$MODELS/$arch-$type.gguf"
    if [ ! -f "$model" ]; then
      echo "== writing $model"
      "$BUILD/apps/mut3r_convert" --random "$arch" "$model" --type "$type" --seed 0
    fi
    echo
    echo "== $arch $type: bench_stream $model --threads $THREADS --frames $FRAMES --warmup $WARMUP --modes $MODES --interleave --weights $WEIGHTS"
    "$BUILD/bench/bench_stream" "$model" --threads "$THREADS" --frames "$FRAMES" \
      --warmup "$WARMUP" --modes "$MODES" --interleave --weights "$WEIGHTS"
  done
done
