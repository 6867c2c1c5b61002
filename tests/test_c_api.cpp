// The C API from C: tests/consumer/golden_run.c, strict C99, runs the golden DPT model through
// mut3r_c.h alone (its own .npy reader, a caller-owned arena); mut3r_c.h itself is compiled as
// C89 (consumer/c89_header.c). The same C file is the installed-package test's application.
#include <doctest/doctest.h>

#include <string>

#include "consumer/golden_run.h"
#include "mut3r/mut3r_c.h"
#include "test_util.h"

extern "C" int mut3r_c89_header_status(void);

TEST_CASE("C API from a C program: the golden DPT model's outputs, in a caller's arena") {
  golden_run_result r;
  const std::string model = test::out_dir() + "/tiny-dpt.gguf", dir = test::golden("tiny-dpt");
  const int rc = golden_run(model.c_str(), dir.c_str(), 80, 48, 6, &r);
  INFO(r.error);
  REQUIRE(rc == MUT3R_OK);
  CHECK(std::string(r.error).empty());
  CHECK(r.frames == 6);
  CHECK(r.pose_dev <= GOLDEN_POSE_ABS_TOL);
  CHECK(r.c2w_dev <= GOLDEN_POSE_ABS_TOL);
  CHECK(r.pts_dev <= GOLDEN_MAP_REL_TOL);
  CHECK(r.conf_dev <= GOLDEN_MAP_REL_TOL);
  CHECK(r.arena_used > 0);
  CHECK(r.arena_used <= r.arena_planned);
  CHECK(golden_run_within_tolerance(&r));
}

TEST_CASE("C API from a C program: failures come back as status codes with a message") {
  golden_run_result r;
  const std::string dir = test::golden("tiny-dpt");
  CHECK(golden_run((test::out_dir() + "/no_such_model.gguf").c_str(), dir.c_str(), 80, 48, 1, &r) ==
        MUT3R_IO_ERROR);
  CHECK(std::string(r.error).find("mut3r_model_load") == 0);
  CHECK_FALSE(golden_run_within_tolerance(&r));
  const std::string model = test::out_dir() + "/tiny-dpt.gguf";
  // 81 is no multiple of the patch size: refused when the arena is planned.
  CHECK(golden_run(model.c_str(), dir.c_str(), 81, 48, 1, &r) == MUT3R_INVALID_ARGUMENT);
  CHECK(std::string(r.error).find("mut3r_stream_plan_arena_bytes") == 0);
  // A golden input of another size (96 x 48 planned, 80 x 48 on disk) is the reader's error.
  CHECK(golden_run(model.c_str(), dir.c_str(), 96, 48, 1, &r) == MUT3R_FORMAT_ERROR);
  CHECK(std::string(r.error).find("img_000.npy") != std::string::npos);
  CHECK(golden_run(model.c_str(), dir.c_str(), 80, 48, 1, nullptr) == MUT3R_INVALID_ARGUMENT);
}

TEST_CASE("mut3r_c.h compiles as C89") { CHECK(mut3r_c89_header_status() == MUT3R_OK); }
