# mut3r_kernels: the scalar references (*_generic.cpp), the dispatcher, and one source per
# instruction-set variant compiled with that variant's flags (never the build host's own -march). Which
# variant runs is decided at run time from the CPU's features (dispatch.cpp).
option(MUT3R_SIMD "Build the hand-vectorised ISA variants (xsimd + intrinsics)" ON)

add_library(mut3r_kernels STATIC
  matmul_generic.cpp
  attention_generic.cpp
  norm_generic.cpp
  rope_generic.cpp
  conv_generic.cpp
  conv_q8.cpp
  runtime.cpp
  dispatch.cpp
)
# kernels.h: for the library, the tests and the benchmarks; not installed.
target_include_directories(mut3r_kernels PUBLIC $<BUILD_INTERFACE:${CMAKE_CURRENT_SOURCE_DIR}>)
if(MUT3R_OPENMP)
  target_link_libraries(mut3r_kernels PUBLIC OpenMP::OpenMP_CXX)
endif()
mut3r_warnings(mut3r_kernels)
# No implicit a*b+c -> fma contraction anywhere: every fused multiply-add in the kernels is
# written out (xsimd::fma), so the scalar reference computes the same on x86 (no FMA in the
# baseline) and ARM, and a variant's scalar tails match the reference bit for bit.
target_compile_options(mut3r_kernels PRIVATE -ffp-contract=off)

# xsimd trips GCC 12's -Wmaybe-uninitialized on its _mm*_undefined_* uses: a false positive
# (the flag is GCC's; clang has -Wuninitialized only).
set(MUT3R_XSIMD_NO_WARN "$<$<CXX_COMPILER_ID:GNU>:-Wno-maybe-uninitialized>;-Wno-uninitialized")

# variant(<NAME> <source> <flags>...): adds the source with its own flags and tells the
# dispatcher the variant exists (MUT3R_HAVE_<NAME>).
function(mut3r_variant name src)
  target_sources(mut3r_kernels PRIVATE ${src})
  set_source_files_properties(${src} PROPERTIES COMPILE_OPTIONS "${ARGN};${MUT3R_XSIMD_NO_WARN}")
  set_property(SOURCE dispatch.cpp APPEND PROPERTY COMPILE_DEFINITIONS MUT3R_HAVE_${name})
endfunction()

if(MUT3R_SIMD)
  # xsimd is header-only; look in the host's /usr/include even when cross-compiling.
  find_path(XSIMD_INCLUDE_DIR xsimd/xsimd.hpp PATHS /usr/include NO_CMAKE_FIND_ROOT_PATH REQUIRED)
  target_include_directories(mut3r_kernels SYSTEM PRIVATE ${XSIMD_INCLUDE_DIR})
  string(TOLOWER "${CMAKE_SYSTEM_PROCESSOR}" _proc)
  if(_proc MATCHES "^(x86_64|amd64)$")
    mut3r_variant(AVX2 isa_x86_avx2.cpp -mavx2 -mfma -mf16c)
    target_sources(mut3r_kernels PRIVATE q8_x86_avxvnni.cpp)
    set_source_files_properties(q8_x86_avxvnni.cpp PROPERTIES
      COMPILE_OPTIONS "-mavx2;-mfma;-mf16c;-mavxvnni;${MUT3R_XSIMD_NO_WARN}")
    mut3r_variant(AVX512 isa_x86_avx512.cpp
                  -mavx512f -mavx512bw -mavx512dq -mavx512vl -mavx512vnni -mavx2 -mfma -mf16c)
    # The avx512 variant's bf16 attention: its own source, as the variant runs without BF16.
    mut3r_variant(AVX512BF16 attention_x86_avx512bf16.cpp
                  -mavx512f -mavx512bw -mavx512dq -mavx512vl -mavx512vnni -mavx512bf16 -mavx2 -mfma -mf16c)
  elseif(_proc MATCHES "^(aarch64|arm64)$")
    mut3r_variant(NEON isa_arm_neon.cpp -march=armv8-a)
    mut3r_variant(NEON_DOTPROD isa_arm_neon_dotprod.cpp -march=armv8.2-a+dotprod)
    # Both variants' bf16 attention, for CPUs with the BF16 extension.
    mut3r_variant(NEON_BF16 attention_arm_neon_bf16.cpp -march=armv8.2-a+bf16)
  elseif(_proc MATCHES "^arm")
    mut3r_variant(NEON isa_arm_neon.cpp -mfpu=neon-vfpv4 -mfp16-format=ieee)
  endif()
endif()
