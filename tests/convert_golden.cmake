# Converts the shipped golden checkpoints to GGUF for the tests.
foreach(m tiny-linear tiny-dpt)
  execute_process(COMMAND ${CONVERT} ${DATA}/golden/${m}/model.pth ${OUT}/${m}.gguf
                  RESULT_VARIABLE rc)
  if(NOT rc EQUAL 0)
    message(FATAL_ERROR "mut3r_convert failed on ${m} (${rc})")
  endif()
endforeach()
