# The installed package, as an application sees it: `cmake --install` of this build into a
# fresh prefix, then tests/consumer built against that prefix alone (find_package(mut3r), and
# once more by hand with pkg-config's flags), its C and C++ programs run on a golden model.
#   cmake -DBUILD=<build dir> -DSRC=<tests/consumer> -DWORK=<scratch dir> -DMODEL=<tiny-dpt.gguf>
#         -DGOLDEN=<golden/tiny-dpt> -DCC=<C compiler> -DCXX=<C++ compiler> -DPKG_CONFIG=<exe>
#         -P install_test.cmake
cmake_minimum_required(VERSION 3.16)

function(run what)
  execute_process(COMMAND ${ARGN} RESULT_VARIABLE rc OUTPUT_VARIABLE out ERROR_VARIABLE err)
  message(STATUS "${what}: ${out}")
  if(NOT rc EQUAL 0)
    message(FATAL_ERROR "${what} failed (${rc}):\n${out}\n${err}")
  endif()
endfunction()

set(PREFIX ${WORK}/prefix)
file(REMOVE_RECURSE ${WORK})
run("install" ${CMAKE_COMMAND} --install ${BUILD} --prefix ${PREFIX})

# What an installed tree holds: the public headers only, the two archives, the package files.
foreach(f include/mut3r/mut3r.h include/mut3r/mut3r_c.h include/mut3r/image.h
          lib/libmut3r.a lib/libmut3r_kernels.a lib/cmake/mut3r/mut3rConfig.cmake
          lib/pkgconfig/mut3r.pc bin/mut3r_edge bin/mut3r_convert)
  if(NOT EXISTS ${PREFIX}/${f})
    message(FATAL_ERROR "not installed: ${f}")
  endif()
endforeach()
file(GLOB_RECURSE headers RELATIVE ${PREFIX}/include ${PREFIX}/include/*)
foreach(h ${headers})
  if(NOT h MATCHES "^mut3r/[a-z0-9_]+\\.h$")
    message(FATAL_ERROR "installed header outside the public API: ${h}")
  endif()
endforeach()

set(args ${MODEL} ${GOLDEN} 80 48 6)
run("configure the consumer" ${CMAKE_COMMAND} -S ${SRC} -B ${WORK}/build -DCMAKE_BUILD_TYPE=Release
    -DCMAKE_PREFIX_PATH=${PREFIX} -DCMAKE_C_COMPILER=${CC} -DCMAKE_CXX_COMPILER=${CXX})
run("build the consumer" ${CMAKE_COMMAND} --build ${WORK}/build)
run("C program (find_package)" ${WORK}/build/golden_run_c ${args})
run("C++ program (find_package)" ${WORK}/build/golden_run_cpp ${MODEL} ${GOLDEN})

# pkg-config: a C program compiled and linked by hand with the flags the .pc file gives.
set(ENV{PKG_CONFIG_PATH} ${PREFIX}/lib/pkgconfig)
execute_process(COMMAND ${PKG_CONFIG} --cflags --libs mut3r RESULT_VARIABLE rc
                OUTPUT_VARIABLE flags OUTPUT_STRIP_TRAILING_WHITESPACE)
if(NOT rc EQUAL 0)
  message(FATAL_ERROR "${PKG_CONFIG} --cflags --libs mut3r failed (${rc})")
endif()
separate_arguments(flags UNIX_COMMAND "${flags}")
run("C program (pkg-config: ${flags})" ${CC} -std=c99 -pedantic-errors -Wall -Wextra -Werror -O2
    ${SRC}/main.c ${SRC}/golden_run.c ${flags} -o ${WORK}/golden_run_pkgconfig)
run("C program (pkg-config)" ${WORK}/golden_run_pkgconfig ${args})
