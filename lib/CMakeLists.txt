# The engine library: weights (GGUF), config, arena, model forward, streaming session, APIs.
add_library(mut3r STATIC
  status.cpp
  huge_pages.cpp
  mapped_file.cpp
  gguf.cpp
  model_config.cpp
  weights.cpp
  model.cpp
  stream.cpp
  c_api.cpp
  compare.cpp
  image.cpp
  io_npy.cpp
  io_formats.cpp
)
# Public headers: lib/mut3r/*.h, included as "mut3r/...". In the build tree the internal ones
# beside them are visible too (apps, tests); an installed tree has only the public ones.
target_include_directories(mut3r PUBLIC $<BUILD_INTERFACE:${CMAKE_CURRENT_SOURCE_DIR}>
                                        $<INSTALL_INTERFACE:${CMAKE_INSTALL_INCLUDEDIR}>
                           PRIVATE ${STB_INCLUDE_DIR})
target_link_libraries(mut3r PUBLIC mut3r_kernels)
mut3r_warnings(mut3r)
add_library(mut3r::mut3r ALIAS mut3r)  # the name an installed package gives it

# Checkpoint (.pth) reading for the converter only: the engine never links it.
add_library(mut3r_pth STATIC pth_reader.cpp convert.cpp)
target_include_directories(mut3r_pth PUBLIC ${CMAKE_CURRENT_SOURCE_DIR})
target_link_libraries(mut3r_pth PUBLIC mut3r)
mut3r_warnings(mut3r_pth)

# Installed (component "lib"; the apps are component "apps"): the two static libraries
# (libmut3r.a needs libmut3r_kernels.a), the public headers, a CMake package
# (find_package(mut3r) -> mut3r::mut3r) and a pkg-config file.
if(MUT3R_INSTALL)
  include(CMakePackageConfigHelpers)
  set_target_properties(mut3r_kernels PROPERTIES EXPORT_NAME kernels)
  install(TARGETS mut3r mut3r_kernels EXPORT mut3rTargets
          ARCHIVE DESTINATION ${CMAKE_INSTALL_LIBDIR} COMPONENT lib)
  install(DIRECTORY mut3r/ DESTINATION ${CMAKE_INSTALL_INCLUDEDIR}/mut3r COMPONENT lib
          FILES_MATCHING PATTERN "*.h")
  set(_cmake_dir ${CMAKE_INSTALL_LIBDIR}/cmake/mut3r)
  install(EXPORT mut3rTargets NAMESPACE mut3r:: DESTINATION ${_cmake_dir} COMPONENT lib)
  configure_package_config_file(mut3rConfig.cmake.in ${CMAKE_CURRENT_BINARY_DIR}/mut3rConfig.cmake
                                INSTALL_DESTINATION ${_cmake_dir})
  write_basic_package_version_file(${CMAKE_CURRENT_BINARY_DIR}/mut3rConfigVersion.cmake
                                   COMPATIBILITY SameMinorVersion)
  install(FILES ${CMAKE_CURRENT_BINARY_DIR}/mut3rConfig.cmake
                ${CMAKE_CURRENT_BINARY_DIR}/mut3rConfigVersion.cmake DESTINATION ${_cmake_dir}
          COMPONENT lib)
  # pkg-config: paths relative to the file itself (relocatable, any --prefix at install time);
  # the link line a C program needs for these C++ static libraries.
  file(RELATIVE_PATH MUT3R_PC_INCLUDEDIR /p/${CMAKE_INSTALL_LIBDIR}/pkgconfig
       /p/${CMAKE_INSTALL_INCLUDEDIR})
  set(MUT3R_PC_LIBS "-lstdc++ -lm")
  if(MUT3R_OPENMP)
    set(MUT3R_PC_LIBS "${OpenMP_CXX_FLAGS} ${MUT3R_PC_LIBS}")
  endif()
  configure_file(mut3r.pc.in ${CMAKE_CURRENT_BINARY_DIR}/mut3r.pc @ONLY)
  install(FILES ${CMAKE_CURRENT_BINARY_DIR}/mut3r.pc DESTINATION ${CMAKE_INSTALL_LIBDIR}/pkgconfig
          COMPONENT lib)
endif()
