// The C API from C: tests/consumer/golden_run.c, strict C99, runs the golden DPT model through
// mut3r_c.h alone (its own .npy reader, a caller-owned arena); mut3r_c.h itself is compiled as
// C89 (consumer/c89_header.c). The same C file is the installed-package test's application.
#include <doctest/doctest.h>

#include <cstring>
#include <string>
#include <vector>

#include "mut3r/image.h"
#include "mut3r/io.h"
#include "mut3r/status.h"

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

TEST_CASE("C API from a C program: CUT3R's preprocessing, bit for bit") {
  // The preprocessing cases of the golden data: a source image and what load_images made of it.
  for (const char* name :
       {"down_203x131_s80", "up_61x37_s80", "portrait_131x203_s80", "round_160x133_s80", "s224_203x131"}) {
    CAPTURE(name);
    const std::string dir = test::golden("tiny-dpt") + "/extra/" + name;
    mut3r::ImageU8 src;
    std::string e;
    REQUIRE_MESSAGE(mut3r::load_image(dir + "/source.png", &src, &e) == mut3r::Status::ok, e);
    const mut3r::NpyArray want = test::load_npy(dir + "/img.npy");
    REQUIRE(want.shape.size() == 4);
    const int long_side = std::string(name).compare(0, 4, "s224") == 0 ? 224 : 80;
    std::vector<float> chw(want.data.size() + 1, -7.0f);
    int w = 0, h = 0;
    char err[256];
    REQUIRE(golden_preprocess(src.rgb.data(), src.width, src.height, long_side, chw.data(), chw.size(),
                              &w, &h, err, sizeof err) == MUT3R_OK);
    CHECK(w == want.shape[3]);
    CHECK(h == want.shape[2]);
    CHECK(std::memcmp(chw.data(), want.data.data(), want.data.size() * sizeof(float)) == 0);
    CHECK(chw.back() == -7.0f);  // nothing written past the image
  }
}

TEST_CASE("C API: the preprocessor's bad arguments are status codes") {
  mut3r_preprocessor* pre = reinterpret_cast<mut3r_preprocessor*>(0x1);
  CHECK(mut3r_preprocessor_create(0, 480, 512, &pre) == MUT3R_INVALID_ARGUMENT);
  CHECK(pre == nullptr);
  CHECK(std::string(mut3r_last_error()).size() > 0);
  CHECK(mut3r_preprocessor_create(640, 480, 0, &pre) == MUT3R_INVALID_ARGUMENT);
  CHECK(mut3r_preprocessor_create(100000, 480, 512, &pre) == MUT3R_INVALID_ARGUMENT);
  CHECK(mut3r_preprocessor_create(640, 480, 512, nullptr) == MUT3R_INVALID_ARGUMENT);
  int w = -1, h = -1;
  CHECK(mut3r_preprocessor_output_size(nullptr, &w, &h) == MUT3R_INVALID_ARGUMENT);
  CHECK(w == 0);
  REQUIRE(mut3r_preprocessor_create(640, 480, 512, &pre) == MUT3R_OK);
  CHECK(std::string(mut3r_last_error()).empty());
  CHECK(mut3r_preprocessor_output_size(pre, nullptr, &h) == MUT3R_INVALID_ARGUMENT);
  REQUIRE(mut3r_preprocessor_output_size(pre, &w, &h) == MUT3R_OK);
  CHECK(w == 512);
  CHECK(h == 384);
  std::vector<unsigned char> rgb(640 * 480 * 3, 128);
  std::vector<float> chw(size_t(3) * 512 * 384);
  CHECK(mut3r_preprocessor_run(pre, rgb.data(), 640, 480, chw.data()) == MUT3R_OK);
  CHECK(chw[0] == doctest::Approx(128.0 / 255 * 2 - 1).epsilon(1e-6));
  CHECK(mut3r_preprocessor_run(pre, rgb.data(), 480, 640, chw.data()) == MUT3R_INVALID_ARGUMENT);
  CHECK(std::string(mut3r_last_error()).find("640x480") != std::string::npos);
  CHECK(mut3r_preprocessor_run(pre, nullptr, 640, 480, chw.data()) == MUT3R_INVALID_ARGUMENT);
  CHECK(mut3r_preprocessor_run(pre, rgb.data(), 640, 480, nullptr) == MUT3R_INVALID_ARGUMENT);
  CHECK(mut3r_preprocessor_run(nullptr, rgb.data(), 640, 480, chw.data()) == MUT3R_INVALID_ARGUMENT);
  mut3r_preprocessor_free(pre);
  mut3r_preprocessor_free(nullptr);
}

TEST_CASE("the version: one string in the header, the library, the C API and CMake's project") {
  // CMakeLists.txt parses mut3r/version.h: a malformed line there would leave PROJECT_VERSION
  // empty or stale.
  CHECK(std::string(MUT3R_PROJECT_VERSION) == MUT3R_VERSION_STRING);
  CHECK(std::string(mut3r_version()) == MUT3R_VERSION_STRING);
  CHECK(std::string(mut3r::version()) == MUT3R_VERSION_STRING);
  CHECK(std::to_string(MUT3R_VERSION_MAJOR) + "." + std::to_string(MUT3R_VERSION_MINOR) + "." +
            std::to_string(MUT3R_VERSION_PATCH) ==
        MUT3R_VERSION_STRING);
}

TEST_CASE("mut3r_c.h compiles as C89") { CHECK(mut3r_c89_header_status() == MUT3R_OK); }
