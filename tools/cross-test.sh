#!/usr/bin/env bash
# Kernel variants under test: the x86-64 suite once per instruction-set variant this CPU runs
# (MUT3R_ISA override), then cross builds for aarch64 and armv7 (armhf) run under qemu-user:
# aarch64 on a CPU with the dot-product extension (-cpu max: neon-dotprod) and on one without
# (cortex-a57: neon), armv7 on cortex-a15 (NEON + VFPv4). Under qemu only the tests the
# kernels decide run: test_kernels (every variant inside), test_golden, test_gating and
# test_quantized (the f16 and Q8_0 conversions through the engine), each once per variant, and
# once per architecture test_bad_input (corrupt model files; 32-bit sizes on armv7) and the
# installed library's package, with tests/consumer cross-built against it and run. The x86-64
# build's test_kernels and test_quantized also run under qemu-x86_64 -cpu Haswell, for the
# int8 path of CPUs without VNNI.
#
# Packages it needs (Debian):
#   g++-aarch64-linux-gnu g++-arm-linux-gnueabihf qemu-user
#   (plus what the native build needs: cmake g++ libxsimd-dev libstb-dev doctest-dev)
#
# Usage: tools/cross-test.sh [native|aarch64|armhf]...   (default: all three)
# Environment: NATIVE_BUILD (default build-isa), AARCH64_BUILD (build-aarch64), ARMHF_BUILD
# (build-armhf), JOBS (2), NATIVE_TESTS (ctest regex run once per x86 variant).
set -euo pipefail

ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"
NATIVE_BUILD="${NATIVE_BUILD:-build-isa}"
AARCH64_BUILD="${AARCH64_BUILD:-build-aarch64}"
ARMHF_BUILD="${ARMHF_BUILD:-build-armhf}"
JOBS="${JOBS:-2}"
NATIVE_TESTS="${NATIVE_TESTS:-^(test_kernels|test_golden|test_gating|test_no_alloc|test_shapes|test_quantized)$}"
QEMU_TESTS='^(test_kernels|test_golden|test_gating|test_quantized)$'
STAGES=("$@")
[ ${#STAGES[@]} -eq 0 ] && STAGES=(native aarch64 armhf)

t_start=$(date +%s)
stamp() { echo "[cross-test +$(( $(date +%s) - t_start ))s] $*"; }
want() { local s; for s in "${STAGES[@]}"; do [ "$s" = "$1" ] && return 0; done; return 1; }

for tool in cmake ctest; do
  command -v "$tool" >/dev/null || { echo "cross-test: $tool not found" >&2; exit 1; }
done

# The native build converts the golden checkpoints; its converter also serves the cross builds
# (GGUF files are architecture-independent, and without binfmt_misc an ARM converter could not
# run from the CTest fixture).
stamp "native build in $NATIVE_BUILD"
cmake -S . -B "$NATIVE_BUILD" -DCMAKE_BUILD_TYPE=Release >/dev/null
cmake --build "$NATIVE_BUILD" -j"$JOBS" >/dev/null
CONVERT="$NATIVE_BUILD/apps/mut3r_convert"

# Prints the variant lines of test_kernels (variant in use, variants supported, CPU features).
variants() { "$@" -tc='kernel variants*' | grep '^kernels:' ; }

# Runs `probe OBJECT` over the variant objects (isa_*, q8_*, attention_*_*); a non-empty output
# names what is wrong in that object (message: $2). Returns 1 if any object had some.
check_variant_objects() {
  local dir="$1/kernels/CMakeFiles/mut3r_kernels.dir" what="$2" probe="$3" o found bad=0
  for o in "$dir"/isa_*.cpp.o "$dir"/q8_*.cpp.o "$dir"/attention_*_*.cpp.o; do
    [ -e "$o" ] || continue
    found=$("$probe" "$o")
    if [ -n "$found" ]; then
      echo "cross-test: $o: $what:" >&2
      echo "$found" | head -20 >&2
      bad=1
    fi
  done
  return "$bad"
}

# Code compiled for one ISA must not be shared with the others through the linker: every
# variant object may define no weak (mergeable) symbol of its own (all of its code has
# internal linkage), else the baseline could end up calling an AVX-512 copy of an inline.
# Allowed: the exception personality reference, and xsimd's NEON wrappers of the
# vreinterpret/vget intrinsics (no instruction of their own, identical in every variant).
weak_symbols() {
  "$NM" -C --defined-only "$1" | awk '$2 ~ /^[WVu]$/' |
    grep -v -e 'DW.ref.__gxx_personality_v0' -e 'xsimd::kernel::wrap::' || true
}
check_isa_objects() {
  NM="${2:-nm}"
  command -v "$NM" >/dev/null || { echo "cross-test: $NM not found, skipping the symbol check"; return 0; }
  check_variant_objects "$1" "defines weak symbols (must have internal linkage)" weak_symbols &&
    echo "variant objects: no shared weak symbols"
}

# The int8 GEMM's micro-kernels (Q8Gemm::ukernel_upto, the tile loop's body) must call
# nothing: a call there (an epilogue helper the inliner left out of line) makes the compiler
# keep the whole tile around it differently, and it once cost the 224 q8_0 decoder 5%. Checked
# on the x86 objects only: the ARM ones still call gelu_v in the tile epilogue (forced inline
# there, GCC leaves xsimd's NEON operators out of line instead, see simd_body.h).
q8_microkernel_calls() {
  "$OBJDUMP" -d -C --no-show-raw-insn "$1" |
    awk '/^[0-9a-f]+ <.*>:$/ { fn = $0; q8 = (fn ~ /Q8Gemm<.*::ukernel/); next }
         q8 && /\t(call|bl)[ \t]/ { print substr(fn, 1, 160) }' | sort -u
}
check_q8_microkernels() {
  OBJDUMP="${2:-objdump}"
  command -v "$OBJDUMP" >/dev/null || { echo "cross-test: $OBJDUMP not found, skipping the micro-kernel check"; return 0; }
  check_variant_objects "$1" "int8 micro-kernels with calls in them" q8_microkernel_calls &&
    echo "int8 micro-kernels: no calls"
}

if want native; then
  stamp "x86-64: variant objects"
  check_isa_objects "$NATIVE_BUILD"
  check_q8_microkernels "$NATIVE_BUILD"
  stamp "x86-64: variants"
  variants "$NATIVE_BUILD/tests/test_kernels"
  isas=$("$NATIVE_BUILD/tests/test_kernels" -tc='kernel variants*' | sed -n 's/^kernels: variants supported here: //p')
  for isa in ${isas//,/ }; do
    stamp "x86-64: MUT3R_ISA=$isa"
    MUT3R_ISA="$isa" ctest --test-dir "$NATIVE_BUILD" -R "$NATIVE_TESTS" --output-on-failure
  done
  # The avx2 variant's int8 path for CPUs without VNNI (vpmaddubsw: Haswell to Zen 3) runs
  # only where AVX-VNNI is absent, so it is also run under qemu-x86_64 emulating a Haswell.
  command -v qemu-x86_64 >/dev/null || { echo "cross-test: qemu-x86_64 not found (package qemu-user)" >&2; exit 1; }
  for t in test_kernels test_quantized; do
    stamp "x86-64 under qemu -cpu Haswell (int8 path without VNNI): $t"
    OMP_WAIT_POLICY=PASSIVE MUT3R_ISA=avx2 qemu-x86_64 -cpu Haswell "$NATIVE_BUILD/tests/$t" \
      2> >(grep -v "TCG doesn't support" >&2)
  done
fi

# cross <build dir> <toolchain> <qemu> <sysroot> <cpu>:<isa list>...
cross() {
  local dir="$1" toolchain="$2" qemu="$3" sysroot="$4"
  shift 4
  command -v "$qemu" >/dev/null || { echo "cross-test: $qemu not found (package qemu-user)" >&2; exit 1; }
  stamp "$dir: configure + build ($toolchain)"
  cmake -S . -B "$dir" -DCMAKE_TOOLCHAIN_FILE="toolchains/$toolchain.cmake" \
        -DCMAKE_BUILD_TYPE=Release -DMUT3R_BUILD_BENCH=OFF >/dev/null
  cmake --build "$dir" -j"$JOBS" --target test_kernels test_golden test_gating test_quantized \
        test_bad_input >/dev/null
  check_isa_objects "$dir" "$toolchain-nm"
  mkdir -p "$dir/tests/out"
  cmake -DCONVERT="$CONVERT" -DDATA="$ROOT/tests/data" -DOUT="$dir/tests/out" \
        -P tests/convert_golden.cmake
  local spec cpu isas isa
  for spec in "$@"; do
    cpu="${spec%%:*}"
    isas="${spec#*:}"
    stamp "$dir: qemu cpu $cpu"
    QEMU_CPU="$cpu" variants "$qemu" -L "$sysroot" "$dir/tests/test_kernels"
    for isa in ${isas//,/ }; do
      stamp "$dir: qemu cpu $cpu, MUT3R_ISA=$isa"
      # -FS: the golden GGUF fixture was made above by the native converter.
      QEMU_CPU="$cpu" MUT3R_ISA="$isa" ctest --test-dir "$dir" -R "$QEMU_TESTS" -FS golden_gguf \
        --output-on-failure
    done
  done
  # Corrupt model files once per architecture (32-bit size_t on armv7), not per variant.
  stamp "$dir: qemu cpu ${1%%:*}, corrupt model files"
  QEMU_CPU="${1%%:*}" ctest --test-dir "$dir" -R '^test_bad_input$' -FS golden_gguf --output-on-failure
  # The installed library (component lib) as a cross-compiled application finds it: the
  # consumer of tests/consumer built with the same toolchain, run on the golden model.
  stamp "$dir: installed library, tests/consumer built against it"
  rm -rf "$dir/install" "$dir/consumer"
  cmake --install "$dir" --prefix "$ROOT/$dir/install" --component lib >/dev/null
  cmake -S tests/consumer -B "$dir/consumer" -DCMAKE_TOOLCHAIN_FILE="$ROOT/toolchains/$toolchain.cmake" \
        -DCMAKE_PREFIX_PATH="$ROOT/$dir/install" -DCMAKE_BUILD_TYPE=Release >/dev/null
  cmake --build "$dir/consumer" -j"$JOBS" >/dev/null
  QEMU_CPU="${1%%:*}" "$qemu" -L "$sysroot" "$dir/consumer/golden_run_c" "$dir/tests/out/tiny-dpt.gguf" \
    tests/data/golden/tiny-dpt 80 48 6
  QEMU_CPU="${1%%:*}" "$qemu" -L "$sysroot" "$dir/consumer/golden_run_cpp" "$dir/tests/out/tiny-dpt.gguf" \
    tests/data/golden/tiny-dpt
}

if want aarch64; then
  # test_kernels loops over every variant itself; the engine tests run once per variant.
  cross "$AARCH64_BUILD" aarch64-linux-gnu qemu-aarch64 /usr/aarch64-linux-gnu \
        max:neon-dotprod,neon,generic cortex-a57:neon
fi
if want armhf; then
  cross "$ARMHF_BUILD" arm-linux-gnueabihf qemu-arm /usr/arm-linux-gnueabihf \
        cortex-a15:neon,generic
fi

stamp "all passed"
