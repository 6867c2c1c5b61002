// Corrupt model blobs: every way of breaking a GGUF header that a sweep can reach gives an
// error status with a message, or a model that loads and runs a frame; never a crash, and no
// read past the blob's end (it sits against an inaccessible page).
// Also built for aarch64 and armv7 and run under qemu (tools/cross-test.sh), where size_t is
// 32 bits on armv7 and sizes read from the file overflow it.
#include <doctest/doctest.h>

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <string>
#include <vector>

#include "gguf.h"
#include "mut3r/mut3r.h"
#include "mut3r/mut3r_c.h"
#include "test_util.h"

using mut3r::Status;

namespace {

// Where the tensor table starts (the end of the key-value section: the first tensor's name,
// after its length) and where the tensor data starts and ends, in a valid GGUF blob.
void layout(const std::vector<uint8_t>& b, size_t* table, size_t* begin, size_t* end) {
  mut3r::GgufFile f;
  std::string err;
  REQUIRE_MESSAGE(f.open_memory(b.data(), b.size(), &err) == Status::ok, err);
  REQUIRE(!f.tensors().empty());
  // The first tensor's entry starts with its name as GGUF writes a string: a u64 length
  // (little-endian), then the bytes.
  const std::string& first = f.tensors().front().name;
  std::vector<uint8_t> entry(8);
  for (int i = 0; i < 8; i++) entry[size_t(i)] = uint8_t(uint64_t(first.size()) >> (8 * i));
  entry.insert(entry.end(), first.begin(), first.end());
  const auto at = std::search(b.begin() + 24, b.end(), entry.begin(), entry.end());
  REQUIRE(at != b.end());
  *table = size_t(at - b.begin());
  *begin = b.size();
  *end = 0;
  for (const mut3r::GgufTensor& t : f.tensors()) {
    const size_t off = size_t(static_cast<const uint8_t*>(t.data) - b.data());
    *begin = std::min(*begin, off);
    *end = std::max(*end, off + t.nbytes);
  }
  REQUIRE(*begin < *end);
}

struct Outcome {
  int loaded = 0, ran = 0, rejected = 0;
};

// Loads the blob; a model that loads gets a stream and one frame (a 2 x 2 patch input, one
// thread) if `run`. Anything but a clean outcome fails the test (or crashes it).
void load_and_run(const uint8_t* blob, size_t size, Outcome* o, bool run = true) {
  mut3r::Model m;
  std::string err;
  const Status s = m.load_memory(blob, size, &err);
  if (s != Status::ok) {
    CHECK((s == Status::format_error || s == Status::model_mismatch || s == Status::unsupported));
    CHECK(!err.empty());
    o->rejected++;
    return;
  }
  o->loaded++;
  if (!run) return;
  mut3r::StreamOptions opt;
  opt.width = opt.height = 2 * m.config().patch_size;
  opt.threads = 1;
  mut3r::Stream st;
  if (st.create(m, opt, &err) != Status::ok) {
    CHECK(!err.empty());
    return;
  }
  std::vector<float> img(size_t(3) * opt.width * opt.height, 0.25f);
  mut3r::FrameOutputs out;
  if (st.step(img.data(), &out, &err) == Status::ok) o->ran++;
}

void sweep_header(const std::string& name) {
  CAPTURE(name);
  const std::vector<uint8_t> b = test::read_bytes(std::string(MUT3R_TEST_OUT) + "/" + name + ".gguf");
  REQUIRE(b.size() > 4096);
  size_t table = 0, data_begin = 0, data_end = 0;
  layout(b, &table, &data_begin, &data_end);
  REQUIRE(table < data_begin);

  // Every byte of the fixed header and the key-value section (counts, string lengths, types,
  // the config values) and of the first tensor's entry, then every 23rd byte of the rest of
  // the tensor table (names, ranks, dims, types, offsets), each set to ~b, b + 1 and 0. Most
  // of the changes that still load are in text (the constructor string, names): one in 16 of
  // those runs a frame; every one in the tensor table does (e.g. f32 data read as f16).
  Outcome o;
  test::GuardedBlob guarded(b.size());
  uint8_t* c = guarded.place(b.data(), b.size());
  const size_t every_byte = table + 64;
  for (size_t i = 0; i < data_begin; i += i < every_byte ? 1 : 23) {
    CAPTURE(i);
    for (const uint8_t v : {uint8_t(~b[i]), uint8_t(b[i] + 1), uint8_t(0)}) {
      if (v == b[i]) continue;
      c[i] = v;
      load_and_run(c, b.size(), &o, i >= table || o.loaded % 16 == 0);
      c[i] = b[i];
    }
  }
  MESSAGE(name << ": " << o.rejected << " rejected, " << o.loaded << " loaded, " << o.ran << " ran");
  CHECK(o.rejected > 3 * o.loaded);  // most header bytes matter
  CHECK(o.ran > 0);                  // the changes that keep a valid model run

  // Cut short anywhere before the end of the last tensor's data: never loads.
  Outcome t;
  for (size_t n = 0; n < data_end; n += n < 256 ? 1 : n < data_begin ? 61 : 65537)
    load_and_run(guarded.place(b.data(), n), n, &t, false);
  for (size_t k = 1; k <= 64; k++) load_and_run(guarded.place(b.data(), data_end - k), data_end - k, &t, false);
  CHECK(t.loaded == 0);
  CHECK(t.rejected > 300);
}

}  // namespace

TEST_CASE("GGUF blobs with a changed header byte: an error with a message, or a model that runs") {
  sweep_header("tiny-linear");
  sweep_header("tiny-dpt-q8_0");
}

// A frame with a NaN or infinity would poison the recurrent state (and so every later frame):
// step() refuses it before anything runs, and the stream goes on as if it had not been given.
TEST_CASE("a frame with a NaN or infinity: refused with its position, the stream unchanged") {
  mut3r::Model m;
  std::string err;
  REQUIRE_MESSAGE(m.load(test::out_dir() + "/tiny-dpt.gguf", &err) == Status::ok, err);
  const std::string dir = test::golden("tiny-dpt");
  const mut3r::NpyArray img0 = test::load_npy(dir + "/inputs/img_000.npy");
  const mut3r::NpyArray img1 = test::load_npy(dir + "/inputs/img_001.npy");
  mut3r::StreamOptions opt;
  opt.height = int(img0.shape[2]);
  opt.width = int(img0.shape[3]);
  opt.gate.enabled = false;
  mut3r::Stream st;
  REQUIRE_MESSAGE(st.create(m, opt, &err) == Status::ok, err);
  const size_t plane = size_t(opt.width) * size_t(opt.height);
  struct Bad {
    size_t at;
    float v;
    std::string message;
  };
  const float inf = INFINITY;
  const Bad bads[] = {
      {0, NAN, "(NaN) at channel 0, row 0, column 0"},
      {plane + 2 * size_t(opt.width) + 3, inf, "(infinity) at channel 1, row 2, column 3"},
      {3 * plane - 1, -inf, "(infinity) at channel 2, row " + std::to_string(opt.height - 1) +
                                ", column " + std::to_string(opt.width - 1) + ";"},
      {1500, -NAN, "(NaN) at channel 0"},
  };
  mut3r::FrameOutputs out;
  for (int round = 0; round < 2; round++) {  // before frame 0, and between frames 0 and 1
    const mut3r::NpyArray& good = round == 0 ? img0 : img1;
    for (const Bad& b : bads) {
      CAPTURE(b.at);
      std::vector<float> img = good.data;
      img[b.at] = b.v;
      err.clear();
      CHECK(st.step(img.data(), &out, &err) == Status::invalid_argument);
      CHECK_MESSAGE(err.find(b.message) != std::string::npos, err);
      CHECK(st.frames_done() == round);
    }
    // The good frame: the golden outputs of frame `round`, as if the bad ones had not been.
    REQUIRE_MESSAGE(st.step(good.data.data(), &out, &err) == Status::ok, err);
    CHECK(out.frame_index == round);
    const std::string T = test::frame_tag(round);
    test::check_abs("camera_pose", out.camera_pose, test::load_npy(dir + "/out/" + T + "_camera_pose.npy").data, 7, 1e-4);
    test::check_rel("pts3d_in_self_view", out.pts3d_in_self_view,
                    test::load_npy(dir + "/out/" + T + "_pts3d_in_self_view.npy").data, 3 * plane, 2e-4);
  }
  // Large finite values are the caller's business: run, not refused.
  std::vector<float> big = img1.data;
  big[7] = 3.0e38f;
  CHECK(st.step(big.data(), &out, &err) == Status::ok);
}

TEST_CASE("C API: a frame with a NaN is MUT3R_INVALID_ARGUMENT, the stream unchanged") {
  mut3r_model* m = nullptr;
  REQUIRE(mut3r_model_load((test::out_dir() + "/tiny-dpt.gguf").c_str(), &m) == MUT3R_OK);
  mut3r::NpyArray img = test::load_npy(test::golden("tiny-dpt") + "/inputs/img_000.npy");
  mut3r_stream_options opt;
  mut3r_stream_options_init(&opt);
  opt.height = int(img.shape[2]);
  opt.width = int(img.shape[3]);
  mut3r_stream* s = nullptr;
  REQUIRE(mut3r_stream_create(m, &opt, &s) == MUT3R_OK);
  img.data[100] = NAN;
  mut3r_frame fr;
  CHECK(mut3r_stream_step(s, img.data.data(), &fr) == MUT3R_INVALID_ARGUMENT);
  CHECK(std::string(mut3r_last_error()).find("non-finite value (NaN)") != std::string::npos);
  int frames = -1;
  CHECK(mut3r_stream_frames_done(s, &frames) == MUT3R_OK);
  CHECK(frames == 0);
  img.data[100] = 0.0f;
  CHECK(mut3r_stream_step(s, img.data.data(), &fr) == MUT3R_OK);
  mut3r_stream_free(s);
  mut3r_model_free(m);
}
