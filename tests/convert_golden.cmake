# Converts the golden checkpoints to GGUF for the tests: f32 (the golden comparisons), f16 and
# q8_0 (the quantization accuracy tests). Every directory of golden/ with a model.pth: the
# shipped models and any other golden model placed beside them.
cmake_minimum_required(VERSION 3.16)  # IN_LIST in script mode
get_filename_component(DATA "${DATA}" ABSOLUTE)
file(GLOB entries LIST_DIRECTORIES true RELATIVE ${DATA}/golden ${DATA}/golden/*)
list(SORT entries)
set(models "")
foreach(m ${entries})
  if(IS_DIRECTORY ${DATA}/golden/${m} AND EXISTS ${DATA}/golden/${m}/model.pth
     AND NOT IS_DIRECTORY ${DATA}/golden/${m}/model.pth)
    list(APPEND models ${m})
  endif()
endforeach()
# The models the tests name must be there (the full shipped list: test_golden's "shipped models
# are found" case).
foreach(m tiny-linear tiny-dpt)
  if(NOT m IN_LIST models)
    message(FATAL_ERROR "golden model ${m} missing: ${DATA}/golden/${m}/model.pth")
  endif()
endforeach()
foreach(m ${models})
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
list(JOIN models ", " shown)
message(STATUS "golden models converted: ${shown}")
