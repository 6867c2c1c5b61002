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
target_include_directories(mut3r PUBLIC ${CMAKE_CURRENT_SOURCE_DIR}
                           PRIVATE ${STB_INCLUDE_DIR})
target_link_libraries(mut3r PUBLIC mut3r_kernels)
mut3r_warnings(mut3r)

# Checkpoint (.pth) reading for the converter only: the engine never links it.
add_library(mut3r_pth STATIC pth_reader.cpp convert.cpp)
target_include_directories(mut3r_pth PUBLIC ${CMAKE_CURRENT_SOURCE_DIR})
target_link_libraries(mut3r_pth PUBLIC mut3r)
mut3r_warnings(mut3r_pth)
