# A stand-alone application of an installed mut3r (tests/install_test.cmake builds it):
#   cmake -S tests/consumer -B build-consumer -DCMAKE_PREFIX_PATH=<mut3r install prefix>
# The libraries are C++: a C application enables CXX as well, for the link.
cmake_minimum_required(VERSION 3.16)
project(mut3r_consumer LANGUAGES C CXX)

find_package(mut3r 0.1 REQUIRED)

add_executable(golden_run_c main.c golden_run.c)
set_target_properties(golden_run_c PROPERTIES C_STANDARD 99 C_STANDARD_REQUIRED ON C_EXTENSIONS OFF)
target_compile_options(golden_run_c PRIVATE -Wall -Wextra -pedantic-errors -Werror)
target_link_libraries(golden_run_c PRIVATE mut3r::mut3r m)

add_executable(golden_run_cpp consumer.cpp)
target_compile_features(golden_run_cpp PRIVATE cxx_std_17)
target_link_libraries(golden_run_cpp PRIVATE mut3r::mut3r)
