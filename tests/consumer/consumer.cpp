// golden_run_cpp MODEL.gguf GOLDEN_DIR: the C++ API from an installed mut3r, as an application
// uses it: PNG frames decoded and preprocessed by the library, the stream stepped over them,
// each frame's camera pose compared with the golden one. Exit status 0 within the tolerance.
#include <cmath>
#include <cstdio>
#include <string>
#include <vector>

#include "mut3r/image.h"
#include "mut3r/io.h"
#include "mut3r/mut3r.h"

int main(int argc, char** argv) {
  if (argc != 3) {
    std::fprintf(stderr, "usage: %s MODEL.gguf GOLDEN_DIR\n", argv[0]);
    return 2;
  }
  const std::string dir = argv[2];
  std::string err;
  mut3r::Model model;
  if (model.load(argv[1], &err) != mut3r::Status::ok) {
    std::fprintf(stderr, "%s\n", err.c_str());
    return 1;
  }
  std::vector<mut3r::ImageU8> frames;
  for (int t = 0;; t++) {
    char name[64];
    std::snprintf(name, sizeof name, "/frames/frame_%03d.png", t);
    mut3r::ImageU8 img;
    if (mut3r::load_image(dir + name, &img) != mut3r::Status::ok) break;
    frames.push_back(img);
  }
  if (frames.empty()) {
    std::fprintf(stderr, "no frames in %s/frames\n", dir.c_str());
    return 1;
  }
  mut3r::Preprocessor prep;
  if (prep.plan(frames[0].width, frames[0].height, model.config().train_size, &err) != mut3r::Status::ok) {
    std::fprintf(stderr, "%s\n", err.c_str());
    return 1;
  }
  mut3r::StreamOptions opt;
  opt.width = prep.out_width();
  opt.height = prep.out_height();
  opt.gate.enabled = false;  // plain CUT3R: the golden outputs
  opt.outputs = 0;           // the pose alone
  mut3r::Stream stream;
  if (stream.create(model, opt, &err) != mut3r::Status::ok) {
    std::fprintf(stderr, "%s\n", err.c_str());
    return 1;
  }
  std::vector<float> chw(prep.out_floats());
  double worst = 0;
  for (size_t t = 0; t < frames.size(); t++) {
    mut3r::FrameOutputs out;
    if (prep.run(frames[t], chw.data(), &err) != mut3r::Status::ok ||
        stream.step(chw.data(), &out, &err) != mut3r::Status::ok) {
      std::fprintf(stderr, "frame %zu: %s\n", t, err.c_str());
      return 1;
    }
    char name[64];
    std::snprintf(name, sizeof name, "/out/%03zu_camera_pose.npy", t);
    mut3r::NpyArray ref;
    if (mut3r::npy_read(dir + name, &ref, &err) != mut3r::Status::ok || ref.data.size() != 7) {
      std::fprintf(stderr, "%s%s\n", name, err.c_str());
      return 1;
    }
    for (int i = 0; i < 7; i++) {
      const double d = std::fabs(double(out.camera_pose[i]) - ref.data[size_t(i)]);
      if (!(d <= worst)) worst = d;  // NaN sticks
    }
  }
  std::printf("%zu frames %dx%d: camera pose within %.3g of the golden one\n", frames.size(),
              opt.width, opt.height, worst);
  return worst <= 1e-4 ? 0 : 1;
}
