find_package(doctest REQUIRED)
include(CTest)

set(MUT3R_TEST_DATA ${CMAKE_CURRENT_SOURCE_DIR}/data)
set(MUT3R_TEST_OUT ${CMAKE_CURRENT_BINARY_DIR}/out)
file(MAKE_DIRECTORY ${MUT3R_TEST_OUT})

function(mut3r_test name)
  add_executable(${name} ${ARGN} test_main.cpp)
  target_link_libraries(${name} PRIVATE mut3r doctest::doctest)
  target_compile_definitions(${name} PRIVATE
    MUT3R_TEST_DATA="${MUT3R_TEST_DATA}" MUT3R_TEST_OUT="${MUT3R_TEST_OUT}"
    MUT3R_EDGE_EXE="$<TARGET_FILE:mut3r_edge>" MUT3R_CONVERT_EXE="$<TARGET_FILE:mut3r_convert>")
  add_dependencies(${name} mut3r_edge mut3r_convert)
  add_test(NAME ${name} COMMAND ${name})
  # Test binaries run two at a time on small CI machines: idle OpenMP threads sleep instead of
  # spinning (results do not depend on it).
  set_tests_properties(${name} PROPERTIES ENVIRONMENT "OMP_WAIT_POLICY=PASSIVE")
endfunction()

# The golden checkpoints are converted once; the tests that need the GGUF files depend on it.
add_test(NAME convert_golden_models
  COMMAND ${CMAKE_COMMAND} -DCONVERT=$<TARGET_FILE:mut3r_convert> -DDATA=${MUT3R_TEST_DATA}
          -DOUT=${MUT3R_TEST_OUT} -P ${CMAKE_CURRENT_SOURCE_DIR}/convert_golden.cmake)
set_tests_properties(convert_golden_models PROPERTIES FIXTURES_SETUP golden_gguf)

mut3r_test(test_kernels test_kernels.cpp)
mut3r_test(test_preprocess test_preprocess.cpp)
if(MUT3R_SANITIZE)  # stb_image_write's JPEG encoder (test inputs only) shifts negative ints
  set_source_files_properties(test_preprocess.cpp PROPERTIES COMPILE_OPTIONS -fno-sanitize=shift-base)
endif()
mut3r_test(test_io test_io.cpp)
set_tests_properties(test_io PROPERTIES FIXTURES_REQUIRED golden_gguf)

mut3r_test(test_convert test_convert.cpp)
target_link_libraries(test_convert PRIVATE mut3r_pth)
set_tests_properties(test_convert PROPERTIES FIXTURES_REQUIRED golden_gguf)

mut3r_test(test_random_model test_random_model.cpp)
target_link_libraries(test_random_model PRIVATE mut3r_pth)

mut3r_test(test_golden test_golden.cpp)
set_tests_properties(test_golden PROPERTIES FIXTURES_REQUIRED golden_gguf)

# Replaces the global allocator: its own binary, nothing else linked in (and not with the
# sanitizers, whose allocator it would replace).
if(NOT MUT3R_SANITIZE)
  mut3r_test(test_no_alloc test_no_alloc.cpp)
  set_tests_properties(test_no_alloc PROPERTIES FIXTURES_REQUIRED golden_gguf)
endif()

mut3r_test(test_cli test_cli.cpp)
set_tests_properties(test_cli PROPERTIES FIXTURES_REQUIRED golden_gguf)

mut3r_test(test_gating test_gating.cpp)
set_tests_properties(test_gating PROPERTIES FIXTURES_REQUIRED golden_gguf)

mut3r_test(test_quantized test_quantized.cpp)
target_link_libraries(test_quantized PRIVATE mut3r_pth)
set_tests_properties(test_quantized PROPERTIES FIXTURES_REQUIRED golden_gguf)

mut3r_test(test_shapes test_shapes.cpp)
set_tests_properties(test_shapes PROPERTIES FIXTURES_REQUIRED golden_gguf)

mut3r_test(test_outputs test_outputs.cpp)
set_tests_properties(test_outputs PROPERTIES FIXTURES_REQUIRED golden_gguf)

mut3r_test(test_bad_input test_bad_input.cpp)
set_tests_properties(test_bad_input PROPERTIES FIXTURES_REQUIRED golden_gguf)

# The C API from C (consumer/golden_run.c as strict C99, mut3r_c.h as C89).
mut3r_test(test_c_api test_c_api.cpp consumer/golden_run.c consumer/c89_header.c)
target_include_directories(test_c_api PRIVATE ${CMAKE_CURRENT_SOURCE_DIR})
target_compile_definitions(test_c_api PRIVATE MUT3R_PROJECT_VERSION="${PROJECT_VERSION}")
set_target_properties(test_c_api PROPERTIES C_STANDARD 99 C_STANDARD_REQUIRED ON C_EXTENSIONS OFF)
set_source_files_properties(consumer/golden_run.c PROPERTIES
  COMPILE_OPTIONS "-Wall;-Wextra;-pedantic-errors;-Werror")
set_source_files_properties(consumer/c89_header.c PROPERTIES
  COMPILE_OPTIONS "-std=c89;-Wall;-Wextra;-pedantic-errors;-Werror")
set_tests_properties(test_c_api PROPERTIES FIXTURES_REQUIRED golden_gguf)

# The installed package seen from an application (install_test.cmake): not with the sanitizers
# (an application would have to link their runtimes), nor without the install rules.
find_program(MUT3R_PKG_CONFIG NAMES pkg-config pkgconf)
if(MUT3R_INSTALL AND NOT MUT3R_SANITIZE AND NOT CMAKE_CROSSCOMPILING)
  if(NOT MUT3R_PKG_CONFIG)
    message(FATAL_ERROR "pkg-config not found (Debian package pkgconf): the install test needs it")
  endif()
  add_test(NAME install_consumer
    COMMAND ${CMAKE_COMMAND} -DBUILD=${PROJECT_BINARY_DIR} -DSRC=${CMAKE_CURRENT_SOURCE_DIR}/consumer
            -DWORK=${CMAKE_CURRENT_BINARY_DIR}/install_consumer -DMODEL=${MUT3R_TEST_OUT}/tiny-dpt.gguf
            -DGOLDEN=${MUT3R_TEST_DATA}/golden/tiny-dpt -DCC=${CMAKE_C_COMPILER}
            -DCXX=${CMAKE_CXX_COMPILER} -DPKG_CONFIG=${MUT3R_PKG_CONFIG}
            -P ${CMAKE_CURRENT_SOURCE_DIR}/install_test.cmake)
  set_tests_properties(install_consumer PROPERTIES FIXTURES_REQUIRED golden_gguf
                       ENVIRONMENT "OMP_WAIT_POLICY=PASSIVE")
endif()

# Fuzz targets (tests/fuzz/fuzz_*.cpp): each is built with fuzz_main.cpp and run as a test on
# its corpus (seeds and past findings, tests/fuzz/corpus/<target>/; the gguf target also on the
# converted golden models); with MUT3R_FUZZ also as a libFuzzer binary (tests/fuzz/README.md).
foreach(target image gguf pth stdin_frames)
  set(sources fuzz/fuzz_${target}.cpp)
  if(target STREQUAL "stdin_frames")
    list(APPEND sources ${PROJECT_SOURCE_DIR}/apps/stdin_frames.cpp)
  endif()
  add_executable(fuzz_${target}_corpus ${sources} fuzz/fuzz_main.cpp)
  target_include_directories(fuzz_${target}_corpus PRIVATE ${PROJECT_SOURCE_DIR}/apps)
  target_link_libraries(fuzz_${target}_corpus PRIVATE mut3r_pth)
  mut3r_warnings(fuzz_${target}_corpus)
  set(inputs ${CMAKE_CURRENT_SOURCE_DIR}/fuzz/corpus/${target})
  if(target STREQUAL "gguf")
    list(APPEND inputs ${MUT3R_TEST_OUT}/tiny-linear-q8_0.gguf ${MUT3R_TEST_OUT}/tiny-dpt-f16.gguf)
  endif()
  add_test(NAME fuzz_${target}_corpus COMMAND fuzz_${target}_corpus ${inputs})
  if(target STREQUAL "gguf")
    set_tests_properties(fuzz_${target}_corpus PROPERTIES FIXTURES_REQUIRED golden_gguf)
  endif()
  if(MUT3R_FUZZ)
    add_executable(fuzz_${target} ${sources})
    target_include_directories(fuzz_${target} PRIVATE ${PROJECT_SOURCE_DIR}/apps)
    target_link_libraries(fuzz_${target} PRIVATE mut3r_pth)
    target_link_options(fuzz_${target} PRIVATE -fsanitize=fuzzer)
  endif()
endforeach()

# The benchmarks' analytic model of a frame (bench/frame_macs.*).
mut3r_test(test_frame_macs test_frame_macs.cpp ${PROJECT_SOURCE_DIR}/bench/frame_macs.cpp)
target_include_directories(test_frame_macs PRIVATE ${PROJECT_SOURCE_DIR}/bench)
