cmake_minimum_required(VERSION 3.16)
# The version is written once, in lib/mut3r/version.h (the libraries report it at run time).
file(STRINGS ${CMAKE_CURRENT_SOURCE_DIR}/lib/mut3r/version.h _mut3r_version
     REGEX "^#define MUT3R_VERSION_STRING \"[0-9]+\\.[0-9]+\\.[0-9]+\"$")
string(REGEX REPLACE ".*\"(.*)\".*" "\\1" _mut3r_version "${_mut3r_version}")
project(mut3r VERSION ${_mut3r_version} LANGUAGES C CXX)

set(CMAKE_CXX_STANDARD 17)
set(CMAKE_CXX_STANDARD_REQUIRED ON)
set(CMAKE_CXX_EXTENSIONS OFF)
set(CMAKE_POSITION_INDEPENDENT_CODE ON)
if(NOT CMAKE_BUILD_TYPE AND NOT CMAKE_CONFIGURATION_TYPES)
  set(CMAKE_BUILD_TYPE Release CACHE STRING "Build type" FORCE)
endif()

# Built on its own, mut3r builds everything; as a subdirectory of another project
# (add_subdirectory), only the libraries unless asked.
if(CMAKE_SOURCE_DIR STREQUAL PROJECT_SOURCE_DIR)
  set(_mut3r_top_level ON)
else()
  set(_mut3r_top_level OFF)
endif()
option(MUT3R_OPENMP "Use OpenMP threads in the kernels" ON)
option(MUT3R_BUILD_APPS "Build mut3r_edge and mut3r_convert" ${_mut3r_top_level})
option(MUT3R_BUILD_TESTS "Build the doctest suite (needs the apps)" ${_mut3r_top_level})
option(MUT3R_BUILD_BENCH "Build the benchmarks" ${_mut3r_top_level})
option(MUT3R_INSTALL "Install rules: libraries, headers, CMake package, pkg-config file, apps"
       ${_mut3r_top_level})
# AddressSanitizer + UndefinedBehaviorSanitizer on everything built here (tools/test.sh runs
# the test suite so, test_no_alloc aside): any report aborts the process, so a test fails on it.
option(MUT3R_SANITIZE "Build with -fsanitize=address,undefined, every report fatal" OFF)
if(MUT3R_SANITIZE)
  add_compile_options(-fsanitize=address,undefined -fno-sanitize-recover=all -fno-omit-frame-pointer)
  add_link_options(-fsanitize=address,undefined)
endif()
# libFuzzer binaries of the fuzz targets (tests/fuzz/, clang only; with MUT3R_SANITIZE):
# everything built with the fuzzer's coverage instrumentation.
option(MUT3R_FUZZ "Build the libFuzzer binaries of tests/fuzz (clang)" OFF)
if(MUT3R_FUZZ)
  if(NOT CMAKE_CXX_COMPILER_ID MATCHES "Clang")
    message(FATAL_ERROR "MUT3R_FUZZ needs clang (libFuzzer): -DCMAKE_CXX_COMPILER=clang++-14")
  endif()
  add_compile_options(-fsanitize=fuzzer-no-link)
endif()

# Debian ships stb and doctest as headers under /usr/include/<name>/.
find_path(STB_INCLUDE_DIR stb_image.h PATH_SUFFIXES stb REQUIRED)

if(MUT3R_OPENMP)
  find_package(OpenMP REQUIRED COMPONENTS CXX)
else()
  add_compile_options(-Wno-unknown-pragmas)  # the kernels' omp pragmas, then one thread
endif()

# Warnings for our own targets only.
function(mut3r_warnings target)
  target_compile_options(${target} PRIVATE -Wall -Wextra -Wno-unused-parameter)
endfunction()

include(GNUInstallDirs)
add_subdirectory(kernels)
add_subdirectory(lib)
if(MUT3R_BUILD_APPS OR MUT3R_BUILD_TESTS)
  add_subdirectory(apps)
endif()
if(MUT3R_BUILD_TESTS)
  enable_testing()
  add_subdirectory(tests)
endif()
if(MUT3R_BUILD_BENCH)
  add_subdirectory(bench)
endif()
