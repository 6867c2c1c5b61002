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

# The benchmarks' analytic model of a frame (bench/frame_macs.*).
mut3r_test(test_frame_macs test_frame_macs.cpp ${PROJECT_SOURCE_DIR}/bench/frame_macs.cpp)
target_include_directories(test_frame_macs PRIVATE ${PROJECT_SOURCE_DIR}/bench)
