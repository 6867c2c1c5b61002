add_executable(mut3r_edge mut3r_edge.cpp stdin_frames.cpp)
target_link_libraries(mut3r_edge PRIVATE mut3r)
mut3r_warnings(mut3r_edge)

add_executable(mut3r_convert mut3r_convert.cpp)
target_link_libraries(mut3r_convert PRIVATE mut3r_pth)
mut3r_warnings(mut3r_convert)

if(MUT3R_INSTALL)
  install(TARGETS mut3r_edge mut3r_convert RUNTIME DESTINATION ${CMAKE_INSTALL_BINDIR} COMPONENT apps)
endif()
