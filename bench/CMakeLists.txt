# Kernels: GFLOP/s at CUT3R's shapes against the measured peak, and against OpenBLAS's
# cblas_sgemm when it is installed (libopenblas-dev; optional, the bench builds without it).
add_executable(bench_kernels bench_kernels.cpp frame_macs.cpp)
# mut3r_pth: the converter's encoding of the convolution weights (tap-major Q8_0).
target_link_libraries(bench_kernels PRIVATE mut3r_kernels mut3r_pth)
mut3r_warnings(bench_kernels)
find_library(MUT3R_OPENBLAS_LIBRARY NAMES openblas)
find_path(MUT3R_CBLAS_INCLUDE_DIR cblas.h PATH_SUFFIXES openblas-pthread openblas)
if(MUT3R_OPENBLAS_LIBRARY AND MUT3R_CBLAS_INCLUDE_DIR)
  message(STATUS "bench_kernels: comparing with OpenBLAS (${MUT3R_OPENBLAS_LIBRARY})")
  target_compile_definitions(bench_kernels PRIVATE MUT3R_HAVE_CBLAS)
  target_include_directories(bench_kernels SYSTEM PRIVATE ${MUT3R_CBLAS_INCLUDE_DIR})
  target_link_libraries(bench_kernels PRIVATE ${MUT3R_OPENBLAS_LIBRARY})
endif()

# End-to-end: preprocessing + Stream::step per gating mode, with analytic MAC counts.
add_executable(bench_stream bench_stream.cpp frame_macs.cpp)
target_link_libraries(bench_stream PRIVATE mut3r)
mut3r_warnings(bench_stream)
