# Converts the shipped golden checkpoints to GGUF for the tests: f32 (the golden comparisons),
# f16 and q8_0 (the quantization accuracy tests).
foreach(m tiny-linear tiny-dpt)
  foreach(t f32 f16 q8_0)
    if(t STREQUAL "f32")
      set(out ${OUT}/${m}.gguf)
    else()
      set(out ${OUT}/${m}-${t}.gguf)
    endif()
    execute_process(COMMAND ${CONVERT} ${DATA}/golden/${m}/model.pth ${out} --type ${t}
                    RESULT_VARIABLE rc OUTPUT_QUIET)
    if(NOT rc EQUAL 0)
      message(FATAL_ERROR "mut3r_convert --type ${t} failed on ${m} (${rc})")
    endif()
  endforeach()
endforeach()
