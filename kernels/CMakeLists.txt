# Scalar reference kernels (*_generic.cpp). ISA variants are added as separate sources
# compiled with their own flags and selected at run time behind the same entry points.
add_library(mut3r_kernels STATIC
  matmul_generic.cpp
  attention_generic.cpp
  norm_generic.cpp
  rope_generic.cpp
  conv_generic.cpp
  runtime.cpp
)
target_include_directories(mut3r_kernels PUBLIC ${CMAKE_CURRENT_SOURCE_DIR})
if(MUT3R_OPENMP)
  target_link_libraries(mut3r_kernels PUBLIC OpenMP::OpenMP_CXX)
endif()
mut3r_warnings(mut3r_kernels)
