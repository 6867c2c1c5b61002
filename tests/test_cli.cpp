// mut3r_edge end to end: error handling (exit codes, messages, no crash) and golden runs.
#include <doctest/doctest.h>

#include <dirent.h>
#include <fcntl.h>
#include <signal.h>
#include <spawn.h>
#include <sys/stat.h>
#include <sys/wait.h>
#include <unistd.h>

#include <algorithm>
#include <cmath>
#include <cstdio>
#include <cstring>
#include <fstream>
#include <iterator>
#include <sstream>
#include <string>
#include <vector>

#include "mut3r/image.h"
#include "mut3r/io.h"
#include "mut3r/status.h"

#include "test_stb.h"

extern char** environ;

using mut3r::Status;

namespace {

const std::string kData = MUT3R_TEST_DATA;
const std::string kOut = MUT3R_TEST_OUT;
const std::string kKeys[7] = {"pts3d_in_self_view", "conf_self", "pts3d_in_other_view", "conf",
                              "rgb",                "camera_pose", "camera_c2w"};

bool exists(const std::string& p) {
  struct stat st;
  return stat(p.c_str(), &st) == 0;
}

std::string read_text(const std::string& path) {
  std::ifstream f(path, std::ios::binary);
  return std::string((std::istreambuf_iterator<char>(f)), std::istreambuf_iterator<char>());
}

void remove_tree(const std::string& path) {
  struct stat st;
  if (lstat(path.c_str(), &st) != 0) return;
  if (S_ISDIR(st.st_mode)) {
    if (DIR* d = opendir(path.c_str())) {
      std::vector<std::string> names;
      while (dirent* e = readdir(d)) {
        std::string n = e->d_name;
        if (n != "." && n != "..") names.push_back(n);
      }
      closedir(d);
      for (const auto& n : names) remove_tree(path + "/" + n);
    }
    rmdir(path.c_str());
  } else {
    unlink(path.c_str());
  }
}

// A fresh, empty folder under MUT3R_TEST_OUT/cli.
std::string fresh_dir(const std::string& name) {
  const std::string base = kOut + "/cli";
  mkdir(base.c_str(), 0777);
  const std::string d = base + "/" + name;
  remove_tree(d);
  mkdir(d.c_str(), 0777);
  return d;
}

struct Run {
  bool exited = false;   // terminated normally (not by a signal)
  int code = -1;         // exit status
  int signal = 0;
  std::string out, err;  // stdout, stderr
};

// Starts mut3r_edge with `args` (no shell) and the file actions fa (destroyed here); returns
// posix_spawn's error code, the process id in *pid.
int spawn_edge(const std::vector<std::string>& args, posix_spawn_file_actions_t* fa, pid_t* pid) {
  std::vector<std::string> argv_s = {MUT3R_EDGE_EXE};
  argv_s.insert(argv_s.end(), args.begin(), args.end());
  std::vector<char*> argv;
  for (auto& s : argv_s) argv.push_back(&s[0]);
  argv.push_back(nullptr);
  const int rc = posix_spawn(pid, argv[0], fa, nullptr, argv.data(), environ);
  posix_spawn_file_actions_destroy(fa);
  return rc;
}

// waitpid's status of the process, once it has ended.
int wait_status(pid_t pid) {
  int status = 0;
  while (waitpid(pid, &status, 0) < 0 && errno == EINTR) {
  }
  return status;
}

// Runs mut3r_edge with `args`, capturing stdout and stderr; standard input from the file
// stdin_path if given.
Run run_edge(const std::vector<std::string>& args, const std::string& log_dir,
             const std::string& stdin_path = "") {
  const std::string out_path = log_dir + "/stdout.txt", err_path = log_dir + "/stderr.txt";
  posix_spawn_file_actions_t fa;
  posix_spawn_file_actions_init(&fa);
  posix_spawn_file_actions_addopen(&fa, 1, out_path.c_str(), O_WRONLY | O_CREAT | O_TRUNC, 0644);
  posix_spawn_file_actions_addopen(&fa, 2, err_path.c_str(), O_WRONLY | O_CREAT | O_TRUNC, 0644);
  if (!stdin_path.empty()) posix_spawn_file_actions_addopen(&fa, 0, stdin_path.c_str(), O_RDONLY, 0);
  pid_t pid = 0;
  Run r;
  const int rc = spawn_edge(args, &fa, &pid);
  if (rc != 0) {
    r.err = std::string("posix_spawn failed: ") + strerror(rc);
    return r;
  }
  const int status = wait_status(pid);
  if (WIFEXITED(status)) {
    r.exited = true;
    r.code = WEXITSTATUS(status);
  } else if (WIFSIGNALED(status)) {
    r.signal = WTERMSIG(status);
  }
  r.out = read_text(out_path);
  r.err = read_text(err_path);
  return r;
}

std::string describe(const Run& r) {
  std::ostringstream s;
  s << "exited=" << r.exited << " code=" << r.code << " signal=" << r.signal << "\nstderr: " << r.err
    << "\nstdout: " << r.out.substr(0, 500);
  return s.str();
}

// Every error: a normal exit with the expected code, one "mut3r_edge: error: " line
// containing `word`.
void check_error(const Run& r, int code, const std::string& word) {
  INFO(describe(r));
  CHECK(r.exited);
  CHECK(r.signal == 0);
  CHECK(r.code == code);
  CHECK(r.err.find("mut3r_edge: error: ") != std::string::npos);
  CHECK(r.err.find(word) != std::string::npos);
  // The error is a single line at the end of stderr.
  auto pos = r.err.find("mut3r_edge: error: ");
  if (pos != std::string::npos) {
    auto nl = r.err.find('\n', pos);
    CHECK(nl == r.err.size() - 1);
  }
}

std::string gguf(const std::string& name) { return kOut + "/" + name + ".gguf"; }
std::string golden(const std::string& name) { return kData + "/golden/" + name; }

std::string idx3(int t) {
  char b[16];
  snprintf(b, sizeof b, "%03d", t);
  return b;
}
std::string idx6(int t) {
  char b[16];
  snprintf(b, sizeof b, "%06d", t);
  return b;
}

mut3r::NpyArray load_npy(const std::string& path) {
  mut3r::NpyArray a;
  std::string err;
  REQUIRE_MESSAGE(mut3r::npy_read(path, &a, &err) == Status::ok, err);
  return a;
}

float max_abs(const std::vector<float>& a) {
  float m = 0;
  for (float v : a) m = std::max(m, std::fabs(v));
  return m;
}

float max_diff(const std::vector<float>& a, const std::vector<float>& b) {
  float m = 0;
  for (size_t i = 0; i < a.size() && i < b.size(); i++) {
    float d = std::fabs(a[i] - b[i]);
    if (!(d <= m)) m = d;  // NaN -> NaN, fails the comparison below
  }
  return m;
}

void copy_file(const std::string& from, const std::string& to, size_t limit) {
  std::string s = read_text(from);
  if (s.size() > limit) s.resize(limit);
  std::ofstream f(to, std::ios::binary);
  f.write(s.data(), std::streamsize(s.size()));
}

uint16_t depth_mm(float z) {
  if (!std::isfinite(z)) return 0;
  double mm = std::round(double(z) * 1000.0);
  return mm <= 0 ? 0 : mm >= 65535 ? 65535 : uint16_t(mm);
}

// Compares a full golden run's files with CUT3R's outputs and checks the derived files.
// `ref_dir` is the folder of reference outputs in the model's golden folder ("out" for plain
// CUT3R, "mut3r/<variant>" for gated runs); `gate_args` select the mode.
void check_golden_run(const std::string& model, const std::string& ref_dir,
                      const std::vector<std::string>& gate_args, const std::string& tag) {
  const std::string g = golden(model);
  REQUIRE_MESSAGE(exists(gguf(model)), gguf(model) << " missing: run convert_golden_models");
  const std::string dir = fresh_dir("golden_" + tag);
  const std::string outdir = dir + "/out";
  std::vector<std::string> args = {"-m", gguf(model), "-o", outdir, "--npy"};
  args.insert(args.end(), gate_args.begin(), gate_args.end());
  args.push_back(g + "/frames");
  Run r = run_edge(args, dir);
  const bool gated = std::find(gate_args.begin(), gate_args.end(), "--no-gate") == gate_args.end();
  REQUIRE_MESSAGE(r.exited, describe(r));
  REQUIRE_MESSAGE(r.code == 0, describe(r));
  // Progress and summary on stderr.
  CHECK(r.err.find("frame 1/6 frame_000.png") != std::string::npos);
  CHECK(r.err.find("frame 6/6 frame_005.png") != std::string::npos);
  CHECK(r.err.find("ms") != std::string::npos);
  CHECK(r.err.find("peak RSS") != std::string::npos);
  CHECK(r.err.find("arena") != std::string::npos);

  const int n_frames = 6;
  int H = 0, W = 0;
  std::vector<float> pose_ref[n_frames], pose_own[n_frames];
  size_t expected_points = 0;
  for (int t = 0; t < n_frames; t++) {
    for (const std::string& key : kKeys) {
      CAPTURE(t);
      CAPTURE(key);
      const std::string own_p = outdir + "/" + idx3(t) + "_" + key + ".npy";
      REQUIRE_MESSAGE(exists(own_p), own_p);
      mut3r::NpyArray own = load_npy(own_p);
      mut3r::NpyArray ref = load_npy(g + "/" + ref_dir + "/" + idx3(t) + "_" + key + ".npy");
      REQUIRE(own.shape == ref.shape);
      const float d = max_diff(own.data, ref.data);
      if (key == "camera_pose" || key == "camera_c2w") {
        CHECK(d <= 1e-4f);
      } else {
        CHECK(d <= 2e-4f * max_abs(ref.data));
      }
      if (key == "camera_pose") {
        pose_ref[t] = ref.data;
        pose_own[t] = own.data;
      }
    }
    // The motion score: <ttt>_motion.npy [N] (zeros if not gated), motion/<t>.npy [gh, gw]
    // and the heat map motion/<t>.png, only when gated.
    mut3r::NpyArray own_motion = load_npy(outdir + "/" + idx3(t) + "_motion.npy");
    if (gated) {
      mut3r::NpyArray own_g = own_motion;
      mut3r::NpyArray ref_g = load_npy(g + "/" + ref_dir + "/" + idx3(t) + "_g.npy");
      CHECK(own_g.shape == ref_g.shape);
      CHECK(max_diff(own_g.data, ref_g.data) <= 1e-4f);
      mut3r::NpyArray m = load_npy(outdir + "/motion/" + idx6(t) + ".npy");
      REQUIRE(m.shape.size() == 2);
      CHECK(m.shape[0] * m.shape[1] == int64_t(own_g.data.size()));
      CHECK(m.data == own_g.data);
      int pw = 0, ph = 0, pc = 0;
      unsigned char* png = stbi_load((outdir + "/motion/" + idx6(t) + ".png").c_str(), &pw, &ph, &pc, 3);
      REQUIRE(png != nullptr);
      const mut3r::NpyArray cs = load_npy(outdir + "/" + idx3(t) + "_conf_self.npy");
      REQUIRE(cs.shape.size() == 3);
      const int mh = int(cs.shape[1]), mw = int(cs.shape[2]);
      CHECK(pw == mw);
      CHECK(ph == mh);
      // The heat map follows the score: a patch with a larger g is brighter (R+G+B).
      const int gw = int(m.shape[1]), scale = mw / gw;
      size_t hi = 0, lo = 0;
      for (size_t i = 0; i < m.data.size(); i++) {
        if (m.data[i] > m.data[hi]) hi = i;
        if (m.data[i] < m.data[lo]) lo = i;
      }
      auto bright = [&](size_t i) {
        const size_t y = (i / gw) * scale + scale / 2, x = (i % gw) * scale + scale / 2;
        const unsigned char* px = png + (y * size_t(mw) + x) * 3;
        return int(px[0]) + px[1] + px[2];
      };
      if (m.data[hi] > m.data[lo] + 0.05f) CHECK(bright(hi) > bright(lo));
      stbi_image_free(png);
    } else {
      CHECK(own_motion.data == std::vector<float>(own_motion.data.size(), 0.0f));
      CHECK(!exists(outdir + "/motion"));
    }
    // Derived per-frame files, from the run's own outputs.
    mut3r::NpyArray pts = load_npy(outdir + "/" + idx3(t) + "_pts3d_in_self_view.npy");
    mut3r::NpyArray conf = load_npy(outdir + "/" + idx3(t) + "_conf_self.npy");
    REQUIRE(pts.shape.size() == 4);
    H = int(pts.shape[1]);
    W = int(pts.shape[2]);
    const size_t HW = size_t(H) * size_t(W);

    mut3r::NpyArray depth = load_npy(outdir + "/depth/" + idx6(t) + ".npy");
    CHECK(depth.shape == std::vector<int64_t>{H, W});
    REQUIRE(depth.data.size() == HW);
    bool depth_same = true;
    for (size_t i = 0; i < HW; i++) depth_same &= depth.data[i] == pts.data[3 * i + 2];
    CHECK(depth_same);

    mut3r::NpyArray c = load_npy(outdir + "/conf/" + idx6(t) + ".npy");
    CHECK(c.shape == std::vector<int64_t>{H, W});
    CHECK(c.data == conf.data);

    const std::string png = outdir + "/depth/" + idx6(t) + ".png";
    int pw = 0, ph = 0, pc = 0;
    CHECK(stbi_is_16_bit(png.c_str()) == 1);
    stbi_us* d16 = stbi_load_16(png.c_str(), &pw, &ph, &pc, 0);
    REQUIRE_MESSAGE(d16 != nullptr, png);
    CHECK(pw == W);
    CHECK(ph == H);
    CHECK(pc == 1);
    size_t bad = 0;
    for (size_t i = 0; i < HW; i++) bad += d16[i] != depth_mm(pts.data[3 * i + 2]);
    CHECK(bad == 0);
    stbi_image_free(d16);

    for (size_t i = 0; i < HW; i++) expected_points += conf.data[i] > 1.5f;
  }

  // trajectory.txt: TUM lines t tx ty tz qx qy qz qw, comments allowed.
  {
    std::istringstream is(read_text(outdir + "/trajectory.txt"));
    std::string line;
    int n = 0;
    while (std::getline(is, line)) {
      if (line.empty() || line[0] == '#') continue;
      REQUIRE(n < n_frames);
      std::istringstream ls(line);
      double v[8];
      for (double& x : v) REQUIRE(bool(ls >> x));
      CHECK(v[0] == double(n));
      const int order[7] = {0, 1, 2, 4, 5, 6, 3};
      for (int i = 0; i < 7; i++) {
        CHECK(std::fabs(v[1 + i] - pose_ref[n][size_t(order[i])]) <= 1e-4);
        CHECK(float(v[1 + i]) == pose_own[n][size_t(order[i])]);  // lossless text
      }
      n++;
    }
    CHECK(n == n_frames);
  }

  // points.ply: header, count, byte size; the first point is R X + t of frame 0.
  {
    const std::string ply = read_text(outdir + "/points.ply");
    const std::string end = "end_header\n";
    const size_t he = ply.find(end);
    REQUIRE(he != std::string::npos);
    const std::string header = ply.substr(0, he + end.size());
    CHECK(header.compare(0, 4, "ply\n") == 0);
    CHECK(header.find("format binary_little_endian 1.0\n") != std::string::npos);
    const char* props =
        "property float x\nproperty float y\nproperty float z\n"
        "property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n";
    CHECK(header.find(props) != std::string::npos);
    const size_t ev = header.find("element vertex ");
    REQUIRE(ev != std::string::npos);
    const unsigned long long count = strtoull(header.c_str() + ev + 15, nullptr, 10);
    CHECK(count == expected_points);
    CHECK(ply.size() == header.size() + 15 * count);

    mut3r::NpyArray pts = load_npy(outdir + "/000_pts3d_in_self_view.npy");
    mut3r::NpyArray conf = load_npy(outdir + "/000_conf_self.npy");
    mut3r::NpyArray c2w = load_npy(outdir + "/000_camera_c2w.npy");
    mut3r::NpyArray img = load_npy(g + "/inputs/img_000.npy");  // [1,3,H,W] preprocessed
    size_t first = 0;
    while (first < conf.data.size() && !(conf.data[first] > 1.5f)) first++;
    if (count > 0 && first < conf.data.size()) {
      const uint8_t* v = reinterpret_cast<const uint8_t*>(ply.data() + header.size());
      const float* X = &pts.data[3 * first];
      for (int r = 0; r < 3; r++) {
        float f;
        memcpy(&f, v + 4 * r, 4);  // little-endian host assumed by this check
        const float* R = &c2w.data[size_t(4 * r)];
        const double want = double(R[0]) * X[0] + double(R[1]) * X[1] + double(R[2]) * X[2] + R[3];
        CHECK(std::fabs(f - want) <= 1e-5 * std::max(1.0, std::fabs(want)));
      }
      const size_t HW = conf.data.size();
      for (int ch = 0; ch < 3; ch++) {
        const double want = std::round((double(img.data[size_t(ch) * HW + first]) + 1) / 2 * 255);
        CHECK(std::fabs(double(v[12 + ch]) - want) <= 1.0);
      }
    }
  }
}

}  // namespace

// ---- errors --------------------------------------------------------------------------------

TEST_CASE("cli: help and usage errors") {
  const std::string d = fresh_dir("usage");
  Run r = run_edge({"--help"}, d);
  CHECK(r.exited);
  CHECK(r.code == 0);
  for (const char* opt : {"-m", "-o", "--size", "--long-side", "--threads", "--conf-thr", "--npy",
                          "--no-gate", "--gate-mode", "--beta", "--tau", "--gates", "--gate-layers",
                          "--quiet", "--help", "points.ply", "trajectory.txt", "motion/"})
    CHECK_MESSAGE(r.out.find(opt) != std::string::npos, std::string(opt));

  check_error(run_edge({}, d), 2, "model");
  check_error(run_edge({"-m", "x.gguf", "-o", d + "/o", "--bogus", "f.png"}, d), 2, "--bogus");
  check_error(run_edge({"-m", "x.gguf", "-o", d + "/o", "--bogus", "f.png"}, d), 2, "unknown option");
  check_error(run_edge({"-o", d + "/o", "f.png", "-m"}, d), 2, "needs a value");
  check_error(run_edge({"-m", "x.gguf", "-o", d + "/o", "f.png", "--threads"}, d), 2, "needs a value");
  check_error(run_edge({"-m", "x.gguf", "f.png"}, d), 2, "output");
  check_error(run_edge({"-m", "x.gguf", "-o", d + "/o"}, d), 2, "frames");
  check_error(run_edge({"-m", "x.gguf", "-o", d + "/o", "--size", "banana", "f.png"}, d), 2, "--size");
  check_error(run_edge({"-m", "x.gguf", "-o", d + "/o", "--size", "0x16", "f.png"}, d), 2, "--size");
  check_error(run_edge({"-m", "x.gguf", "-o", d + "/o", "--threads", "-3", "f.png"}, d), 2, "--threads");
  check_error(run_edge({"-m", "x.gguf", "-o", d + "/o", "--conf-thr", "abc", "f.png"}, d), 2,
              "--conf-thr");
  check_error(run_edge({"-m", "x.gguf", "-o", d + "/o", "--npy=yes", "f.png"}, d), 2, "--npy");
  check_error(run_edge({"-m", "x.gguf", "-o", d + "/o", "--no-gate", "--beta", "2", "f.png"}, d),
              2, "--no-gate");
  check_error(run_edge({"-m", "x.gguf", "-o", d + "/o", "--gate-mode", "fast", "f.png"}, d), 2,
              "--gate-mode");
  check_error(run_edge({"-m", "x.gguf", "-o", d + "/o", "--gate-layers", "3:1", "f.png"}, d), 2,
              "--gate-layers");
  check_error(run_edge({"-m", "x.gguf", "-o", d + "/o", "--beta", "-1", "f.png"}, d), 2,
              "--beta");
  check_error(run_edge({"-m", "x.gguf", "-o", d + "/o", "--gates", "self,bogus", "f.png"}, d), 2,
              "--gates");
  check_error(run_edge({"-m", "x.gguf", "-o", d + "/o", "--isa", "bogus", "f.png"}, d), 2, "--isa");
  check_error(run_edge({"-m", "x.gguf", "-o", d + "/o", "--weights", "mmap", "f.png"}, d), 2, "--weights");
  // --outputs: unknown or empty names, and names that would write nothing.
  const Run bad_name = run_edge({"-m", "x.gguf", "-o", d + "/o", "--outputs", "self,bogus", "f.png"}, d);
  check_error(bad_name, 2, "unknown output 'bogus'");
  CHECK(bad_name.err.find("self, world, rgb, pose, motion") != std::string::npos);
  check_error(run_edge({"-m", "x.gguf", "-o", d + "/o", "--outputs", "Self", "f.png"}, d), 2, "'Self'");
  check_error(run_edge({"-m", "x.gguf", "-o", d + "/o", "--attention", "fp16", "f.png"}, d), 2, "'fp16'");
  check_error(run_edge({"-m", "x.gguf", "-o", d + "/o", "--outputs", "", "f.png"}, d), 2, "empty name");
  check_error(run_edge({"-m", "x.gguf", "-o", d + "/o", "--outputs=self,,pose", "f.png"}, d), 2, "empty name");
  check_error(run_edge({"-m", "x.gguf", "-o", d + "/o", "--outputs", "self,world", "f.png"}, d), 2, "--npy");
  check_error(run_edge({"-m", "x.gguf", "-o", d + "/o", "--outputs", "rgb", "f.png"}, d), 2, "--npy");
  check_error(run_edge({"-m", "x.gguf", "-o", d + "/o", "--outputs", "motion", "--no-gate", "f.png"}, d), 2,
              "--no-gate");
  CHECK(r.out.find("--outputs") != std::string::npos);
}

TEST_CASE("cli: missing model file") {
  const std::string d = fresh_dir("missing_model");
  Run r = run_edge({"-m", d + "/nope.gguf", "-o", d + "/o", golden("tiny-dpt") + "/frames"}, d);
  check_error(r, 1, "nope.gguf");
  check_error(r, 1, "model");
}

TEST_CASE("cli: truncated GGUF") {
  REQUIRE_MESSAGE(exists(gguf("tiny-dpt")), "run convert_golden_models first");
  const std::string d = fresh_dir("truncated");
  const std::string half = d + "/half.gguf";
  struct stat st;
  REQUIRE(stat(gguf("tiny-dpt").c_str(), &st) == 0);
  copy_file(gguf("tiny-dpt"), half, size_t(st.st_size) / 2);
  check_error(run_edge({"-m", half, "-o", d + "/o", golden("tiny-dpt") + "/frames"}, d), 1, "model");
  // Not a GGUF at all.
  const std::string text = d + "/text.gguf";
  copy_file(kData + "/golden/tiny-dpt/config.json", text, 1 << 20);
  check_error(run_edge({"-m", text, "-o", d + "/o", golden("tiny-dpt") + "/frames"}, d), 1, "model");
}

TEST_CASE("cli: frame errors") {
  const std::string d = fresh_dir("frames");
  const std::string model = gguf("tiny-dpt");
  const std::string f0 = golden("tiny-dpt") + "/frames/frame_000.png";

  // A frame that does not exist (checked before the model is loaded).
  check_error(run_edge({"-m", model, "-o", d + "/o", f0, d + "/ghost_frame.png"}, d), 1,
              "ghost_frame.png");
  // An empty folder.
  const std::string empty = d + "/empty";
  mkdir(empty.c_str(), 0777);
  {
    std::ofstream f(empty + "/notes.txt");
    f << "not an image";
  }
  check_error(run_edge({"-m", model, "-o", d + "/o", empty}, d), 1, "no frames");
  // A folder among files.
  check_error(run_edge({"-m", model, "-o", d + "/o", f0, empty}, d), 1, "folder");

  REQUIRE_MESSAGE(exists(model), "run convert_golden_models first");
  // Random bytes named .png.
  const std::string junk = d + "/x.png";
  {
    std::ofstream f(junk, std::ios::binary);
    uint32_t s = 12345;
    for (int i = 0; i < 3000; i++) {
      s = s * 1664525u + 1013904223u;
      f.put(char(s >> 24));
    }
  }
  check_error(run_edge({"-m", model, "-o", d + "/o1", junk}, d), 1, "x.png");
  check_error(run_edge({"-m", model, "-o", d + "/o2", f0, junk}, d), 1, "x.png");

  // A frame of another aspect ratio than the first (64x64 vs 80x48), written by our encoder.
  const std::string square = d + "/square.png";
  {
    std::vector<uint8_t> px(64 * 64 * 3);
    for (size_t i = 0; i < px.size(); i++) px[i] = uint8_t(i * 7);
    std::string err;
    REQUIRE(mut3r::png_write_rgb8(square, px.data(), 64, 64, &err) == Status::ok);
  }
  check_error(run_edge({"-m", model, "-o", d + "/o3", f0, square}, d), 1, "square.png");
  {
    // The run stopped at frame 1: points.ply still is a valid file with frame 0's points.
    const std::string ply = read_text(d + "/o3/points.ply");
    const size_t he = ply.find("end_header\n");
    const size_t ev = ply.find("element vertex ");
    REQUIRE(he != std::string::npos);
    REQUIRE(ev != std::string::npos);
    const unsigned long long n = strtoull(ply.c_str() + ev + 15, nullptr, 10);
    CHECK(n > 0);
    CHECK(ply.size() == he + 11 + 15 * n);
    CHECK(exists(d + "/o3/depth/000000.png"));
    CHECK(!exists(d + "/o3/depth/000001.png"));
  }

  // --size that is not a multiple of the patch size.
  check_error(run_edge({"-m", model, "-o", d + "/o4", "--size", "17x3", f0}, d), 2, "16");
  check_error(run_edge({"-m", model, "-o", d + "/o4", "--size", "17x3", f0}, d), 2, "--size");
  // --size that the frames do not preprocess to: names the frame.
  check_error(run_edge({"-m", model, "-o", d + "/o5", "--size", "64x48", f0}, d), 1, "frame_000.png");
  // Gated blocks beyond the model's decoder depth (4).
  check_error(run_edge({"-m", model, "-o", d + "/o6", "--gate-layers", "0:9", f0}, d), 2,
              "--gate-layers");
}

TEST_CASE("cli: unwritable output folder") {
  const std::string d = fresh_dir("unwritable");
  const std::string file = d + "/a_file";
  {
    std::ofstream f(file);
    f << "x";
  }
  REQUIRE_MESSAGE(exists(gguf("tiny-dpt")), "run convert_golden_models first");
  // A folder below a regular file cannot be created (whoever runs the test).
  check_error(run_edge({"-m", gguf("tiny-dpt"), "-o", file + "/out", golden("tiny-dpt") + "/frames"}, d),
              1, "a_file");
}

// ---- golden runs (need the engine) ---------------------------------------------------------

TEST_CASE("cli: golden run tiny-dpt, plain CUT3R") {
  check_golden_run("tiny-dpt", "out", {"--no-gate"}, "tiny-dpt");
}

TEST_CASE("cli: golden run tiny-linear, plain CUT3R") {
  check_golden_run("tiny-linear", "out", {"--no-gate"}, "tiny-linear");
}

TEST_CASE("cli: golden run tiny-dpt, MUT3R gating (default: two-pass)") {
  check_golden_run("tiny-dpt", "mut3r/default", {}, "tiny-dpt-gate-default");
}

TEST_CASE("cli: golden run tiny-dpt, MUT3R gating streaming") {
  check_golden_run("tiny-dpt", "mut3r/streaming", {"--gate-mode", "streaming"},
                   "tiny-dpt-gate-streaming");
}

TEST_CASE("cli: golden run tiny-dpt, MUT3R gating beta 2, layers 0:2") {
  check_golden_run("tiny-dpt", "mut3r/beta2-layers0-2",
                   {"--beta", "2", "--gate-layers", "0:2"}, "tiny-dpt-gate-beta2");
}

TEST_CASE("cli: golden run tiny-dpt, MUT3R self gate only") {
  check_golden_run("tiny-dpt", "mut3r/self-only", {"--gates", "self"}, "tiny-dpt-gate-self");
}

TEST_CASE("cli: folder listing: image extensions in any case, byte-wise name order") {
  REQUIRE_MESSAGE(exists(gguf("tiny-dpt")), "run convert_golden_models first");
  const std::string d = fresh_dir("listing");
  const std::string in = d + "/in";
  mkdir(in.c_str(), 0777);
  const std::string f = golden("tiny-dpt") + "/frames/frame_00";
  // Decoding goes by content, so a PNG named .jpg is fine.
  copy_file(f + "0.png", in + "/b.PNG", 1 << 24);
  copy_file(f + "1.png", in + "/a.jpg", 1 << 24);
  copy_file(f + "2.png", in + "/B.jpeg", 1 << 24);
  copy_file(f + "3.png", in + "/c.Bmp.png", 1 << 24);
  copy_file(f + "4.png", in + "/notes.txt", 1 << 24);
  copy_file(f + "5.png", in + "/png", 1 << 24);
  mkdir((in + "/sub.png").c_str(), 0777);  // a folder is not a frame
  Run r = run_edge({"-m", gguf("tiny-dpt"), "-o", d + "/out", "--no-gate", in}, d);
  REQUIRE_MESSAGE(r.code == 0, describe(r));
  const char* order[4] = {"frame 1/4 B.jpeg", "frame 2/4 a.jpg", "frame 3/4 b.PNG",
                          "frame 4/4 c.Bmp.png"};
  size_t pos = 0;
  for (const char* line : order) {
    size_t p = r.err.find(line, pos);
    CHECK_MESSAGE(p != std::string::npos, line << " in: " << r.err);
    if (p != std::string::npos) pos = p;
  }
  CHECK(exists(d + "/out/depth/000003.png"));
  CHECK(!exists(d + "/out/depth/000004.png"));
}

TEST_CASE("cli: explicit frame list, --size, --quiet, --weights read, nested new output folder") {
  const std::string model = "tiny-dpt";
  REQUIRE_MESSAGE(exists(gguf(model)), "run convert_golden_models first");
  const std::string d = fresh_dir("explicit");
  const std::string outdir = d + "/a/b/c";
  // --weights read: the file read into memory, the same outputs.
  std::vector<std::string> args = {"-m", gguf(model), "-o", outdir, "--size", "80x48", "--quiet", "--no-gate",
                                   "--threads", "1", "--conf-thr=1.0", "--npy", "--weights", "read"};
  for (int t = 0; t < 6; t++) args.push_back(golden(model) + "/frames/frame_" + idx3(t) + ".png");
  Run r = run_edge(args, d);
  REQUIRE_MESSAGE(r.exited, describe(r));
  REQUIRE_MESSAGE(r.code == 0, describe(r));
  CHECK(r.err.empty());
  CHECK(r.out.empty());
  for (int t = 0; t < 6; t++) {
    CHECK(exists(outdir + "/depth/" + idx6(t) + ".png"));
    CHECK(exists(outdir + "/depth/" + idx6(t) + ".npy"));
    CHECK(exists(outdir + "/conf/" + idx6(t) + ".npy"));
    mut3r::NpyArray own = load_npy(outdir + "/" + idx3(t) + "_pts3d_in_other_view.npy");
    mut3r::NpyArray ref = load_npy(golden(model) + "/out/" + idx3(t) + "_pts3d_in_other_view.npy");
    REQUIRE(own.shape == ref.shape);
    CHECK(max_diff(own.data, ref.data) <= 2e-4f * max_abs(ref.data));
  }
  // conf >= 1 everywhere, so a threshold of 1.0 keeps every pixel of every frame.
  const std::string ply = read_text(outdir + "/points.ply");
  const size_t ev = ply.find("element vertex ");
  REQUIRE(ev != std::string::npos);
  CHECK(strtoull(ply.c_str() + ev + 15, nullptr, 10) == 6ull * 80 * 48);
}

TEST_CASE("cli: --attention bf16, f32 and auto: the precision printed, outputs near the original's") {
  // auto on f32 weights is f32 on any CPU (bf16 only after Q8_0 projections).
  const std::string model = "tiny-linear";
  REQUIRE_MESSAGE(exists(gguf(model)), "run convert_golden_models first");
  for (const char* att : {"bf16", "f32", "auto"}) {
    CAPTURE(att);
    const std::string d = fresh_dir(std::string("attention-") + att);
    std::vector<std::string> args = {"-m", gguf(model), "-o", d + "/out", "--no-gate", "--npy",
                                     "--threads", "1", "--attention", att};
    for (int t = 0; t < 2; t++) args.push_back(golden(model) + "/frames/frame_" + idx3(t) + ".png");
    Run r = run_edge(args, d);
    REQUIRE_MESSAGE(r.exited, describe(r));
    REQUIRE_MESSAGE(r.code == 0, describe(r));
    const std::string printed = std::string("attention products ") + att + (std::string(att) == "auto" ? ": " : "");
    CHECK(r.err.find(printed) != std::string::npos);
    for (int t = 0; t < 2; t++) {
      mut3r::NpyArray own = load_npy(d + "/out/" + idx3(t) + "_pts3d_in_self_view.npy");
      mut3r::NpyArray ref = load_npy(golden(model) + "/out/" + idx3(t) + "_pts3d_in_self_view.npy");
      REQUIRE(own.shape == ref.shape);
      const float dev = max_diff(own.data, ref.data) / max_abs(ref.data);
      if (std::string(att) != "bf16") CHECK(dev <= 2e-4f);
      else CHECK((dev > 2e-4f && dev <= 1e-2f));  // bf16's own error (docs/quantization.md)
    }
  }
}

TEST_CASE("cli: --compare against a reference model") {
  const std::string model = "tiny-dpt";
  REQUIRE_MESSAGE(exists(gguf(model)), "run convert_golden_models first");
  const std::string q8 = gguf("tiny-dpt-q8_0");
  REQUIRE(exists(q8));
  const std::string d = fresh_dir("compare");
  auto value_after = [](const std::string& text, const std::string& key) {
    const size_t at = text.find(key);
    REQUIRE_MESSAGE(at != std::string::npos, "no '" << key << "' in: " << text);
    return strtod(text.c_str() + at + key.size(), nullptr);
  };
  // Against itself: every deviation is exactly zero.
  Run r = run_edge({"-m", gguf(model), "--compare", gguf(model), "-o", d + "/self", "-q",
                    golden(model) + "/frames"}, d);
  REQUIRE_MESSAGE((r.exited && r.code == 0), describe(r));
  CHECK(r.out.find("6 frames") != std::string::npos);
  CHECK(value_after(r.out, "pts3d_in_self_view") == 0.0);
  CHECK(value_after(r.out, "AbsRel ") == 0.0);
  CHECK(value_after(r.out, "delta<1.25 ") == 100.0);
  CHECK(value_after(r.out, "translation max ") == 0.0);
  CHECK(value_after(r.out, "motion") == 0.0);

  // q8_0 against f32: small, nonzero, and the same numbers the library computes.
  r = run_edge({"-m", q8, "--compare", gguf(model), "-o", d + "/q8", "-q", golden(model) + "/frames"}, d);
  REQUIRE_MESSAGE((r.exited && r.code == 0), describe(r));
  const double pts = value_after(r.out, "pts3d_in_self_view");
  CHECK(pts > 0.0);
  CHECK(pts < 0.2);
  CHECK(value_after(r.out, "conf ") > 0.0);
  CHECK(value_after(r.out, "translation max ") > 0.0);
  // Maps only --npy writes are compared too.
  CHECK(value_after(r.out, "pts3d_in_other_view") > 0.0);
  CHECK(value_after(r.out, "rgb") > 0.0);
  // The outputs written are MODEL's (the q8_0 ones), not the reference's.
  CHECK(exists(d + "/q8/trajectory.txt"));

  r = run_edge({"-m", q8, "--compare", d + "/missing.gguf", "-o", d + "/x", golden(model) + "/frames"}, d);
  CHECK(r.exited);
  CHECK(r.code == 1);
  CHECK(r.err.find("reference model") != std::string::npos);
}

namespace {

// The files under `dir`, as paths relative to it, sorted.
std::vector<std::string> list_files(const std::string& dir, const std::string& rel = "") {
  std::vector<std::string> out;
  DIR* d = opendir((dir + rel).c_str());
  if (!d) return out;
  while (dirent* e = readdir(d)) {
    const std::string n = e->d_name;
    if (n == "." || n == "..") continue;
    const std::string r = rel + "/" + n;
    struct stat st;
    if (stat((dir + r).c_str(), &st) == 0 && S_ISDIR(st.st_mode)) {
      for (const std::string& f : list_files(dir, r)) out.push_back(f);
    } else {
      out.push_back(r);
    }
  }
  closedir(d);
  std::sort(out.begin(), out.end());
  return out;
}

}  // namespace

TEST_CASE("cli: --outputs writes only what is asked, the same bytes as a run with every output") {
  const std::string model = "tiny-dpt";
  REQUIRE_MESSAGE(exists(gguf(model)), "run convert_golden_models first");
  const std::string d = fresh_dir("outputs");
  const std::string frames = golden(model) + "/frames";
  auto run_with = [&](const std::string& name, std::vector<std::string> extra) {
    const std::string outdir = d + "/" + name;
    std::vector<std::string> args = {"-m", gguf(model), "-o", outdir, "--threads", "1"};
    args.insert(args.end(), extra.begin(), extra.end());
    args.push_back(frames);
    Run r = run_edge(args, d);
    REQUIRE_MESSAGE(r.code == 0, describe(r));
    return outdir;
  };
  const std::string all = run_with("all", {"--npy"});
  const std::vector<std::string> all_files = list_files(all);
  auto expect = [&](const std::string& dir, const std::vector<std::string>& kinds) {
    // Every file of the selected kinds, byte for byte the full run's; no other file.
    std::vector<std::string> want;
    for (const std::string& f : all_files)
      for (const std::string& k : kinds)
        if (f.find(k) != std::string::npos) {
          want.push_back(f);
          break;
        }
    CHECK(list_files(dir) == want);
    for (const std::string& f : want) {
      CAPTURE(f);
      CHECK(read_text(dir + f) == read_text(all + f));
    }
  };
  const std::vector<std::string> self_files = {"/points.ply", "/depth/", "/conf/", "_pts3d_in_self_view.npy",
                                               "_conf_self.npy"};
  const std::vector<std::string> pose_files = {"/trajectory.txt", "_camera_pose.npy", "_camera_c2w.npy"};
  const std::vector<std::string> motion_files = {"/motion/", "_motion.npy"};
  const std::vector<std::string> world_files = {"_pts3d_in_other_view.npy", "_conf.npy"};
  REQUIRE(all_files.size() > 50);
  {
    std::vector<std::string> k = self_files;
    k.insert(k.end(), pose_files.begin(), pose_files.end());
    expect(run_with("self_pose", {"--npy", "--outputs", "self,pose"}), k);
  }
  {
    std::vector<std::string> k = world_files;
    k.push_back("_rgb.npy");
    expect(run_with("world_rgb", {"--npy", "--outputs", "world,rgb"}), k);
  }
  expect(run_with("motion", {"--outputs", "motion"}), {"/motion/"});
  // Without --npy and --outputs: every file but the per-frame .npy outputs ("_<key>.npy").
  std::vector<std::string> k = self_files;
  k.insert(k.end(), pose_files.begin(), pose_files.end());
  k.insert(k.end(), motion_files.begin(), motion_files.end());
  k.erase(std::remove_if(k.begin(), k.end(), [](const std::string& s) { return s[0] == '_'; }), k.end());
  expect(run_with("default", {}), k);
}

namespace {

std::vector<mut3r::ImageU8> golden_frames(const std::string& model) {
  std::vector<mut3r::ImageU8> frames(6);
  for (int t = 0; t < 6; t++) {
    std::string err;
    REQUIRE_MESSAGE(mut3r::load_image(golden(model) + "/frames/frame_" + idx3(t) + ".png", &frames[size_t(t)],
                                      &err) == Status::ok,
                    err);
  }
  return frames;
}

// One binary PNM image of im: P6 (or P5 from the red channel when grey), samples scaled to
// 0..maxval (16-bit big-endian when maxval > 255); `header` replaces the default header.
std::string pnm(const mut3r::ImageU8& im, int maxval = 255, bool grey = false, std::string header = "") {
  if (header.empty())
    header = std::string(grey ? "P5" : "P6") + " " + std::to_string(im.width) + " " +
             std::to_string(im.height) + " " + std::to_string(maxval) + "\n";
  std::string s = header;
  const size_t n = size_t(im.width) * size_t(im.height);
  for (size_t i = 0; i < n; i++)
    for (int c = 0; c < (grey ? 1 : 3); c++) {
      const uint32_t v = (uint32_t(im.rgb[3 * i + size_t(c)]) * uint32_t(maxval) + 127) / 255;
      if (maxval > 255) s += char(v >> 8);
      s += char(v & 255);
    }
  return s;
}

void write_file(const std::string& path, const std::string& bytes) {
  std::ofstream f(path, std::ios::binary);
  f.write(bytes.data(), std::streamsize(bytes.size()));
}

// Every file of run folder `a` has the same bytes in `b`, and no other file is there.
void check_same_outputs(const std::string& a, const std::string& b) {
  const std::vector<std::string> fa = list_files(a);
  CHECK(fa.size() > 20);
  CHECK(fa == list_files(b));
  for (const std::string& f : fa) {
    CAPTURE(f);
    CHECK(read_text(a + f) == read_text(b + f));
  }
}

// points.ply is a complete file: its vertex count matches its size. Returns the count.
unsigned long long ply_points(const std::string& path) {
  const std::string ply = read_text(path);
  const size_t he = ply.find("end_header\n"), ev = ply.find("element vertex ");
  REQUIRE(he != std::string::npos);
  REQUIRE(ev != std::string::npos);
  const unsigned long long n = strtoull(ply.c_str() + ev + 15, nullptr, 10);
  CHECK(ply.size() == he + 11 + 15 * n);
  return n;
}

int count_lines(const std::string& text, char skip_prefix) {
  int n = 0;
  std::istringstream in(text);
  for (std::string line; std::getline(in, line);)
    if (!line.empty() && line[0] != skip_prefix) n++;
  return n;
}

}  // namespace

TEST_CASE("cli: frames from standard input as PNM (8 and 16 bits, grey) or raw RGB24: the files' outputs") {
  const std::string model = gguf("tiny-dpt");
  REQUIRE_MESSAGE(exists(model), "run convert_golden_models first");
  const std::string d = fresh_dir("stdin");
  const std::vector<mut3r::ImageU8> frames = golden_frames("tiny-dpt");
  const std::vector<std::string> common = {"-m", model, "--npy", "--threads", "1"};
  auto args = [&](const std::string& out, std::vector<std::string> more) {
    std::vector<std::string> a = common;
    a.push_back("-o");
    a.push_back(d + "/" + out);
    a.insert(a.end(), more.begin(), more.end());
    return a;
  };
  const Run ref = run_edge(args("files", {golden("tiny-dpt") + "/frames"}), d);
  REQUIRE_MESSAGE(ref.code == 0, describe(ref));

  // PNM: a header with a comment and odd whitespace, a 16-bit frame, whitespace between images.
  std::string stream = pnm(frames[0], 255, false, "P6\n# a comment\n80\t 48\r\n255\n");
  stream += pnm(frames[1], 65535);
  for (int t = 2; t < 6; t++) stream += pnm(frames[size_t(t)]) + (t == 3 ? "\n" : "");
  write_file(d + "/frames.ppm", stream);
  const Run r = run_edge(args("pnm", {"-"}), d, d + "/frames.ppm");
  INFO(describe(r));
  REQUIRE(r.code == 0);
  CHECK(r.err.find("frames from standard input (PNM") != std::string::npos);
  CHECK(r.err.find("frame 6 stdin:5") != std::string::npos);
  check_same_outputs(d + "/files", d + "/pnm");

  std::string raw;
  for (const auto& f : frames) raw.append(reinterpret_cast<const char*>(f.rgb.data()), f.rgb.size());
  write_file(d + "/frames.rgb", raw);
  const Run rr = run_edge(args("raw", {"--raw", "80x48", "-"}), d, d + "/frames.rgb");
  INFO(describe(rr));
  REQUIRE(rr.code == 0);
  CHECK(rr.err.find("raw RGB24") != std::string::npos);
  check_same_outputs(d + "/files", d + "/raw");

  // P5 (grey, 8 and 16 bits) against the same grey frames as PNG files.
  mkdir((d + "/grey").c_str(), 0777);
  std::string grey_stream;
  for (int t = 0; t < 3; t++) {
    mut3r::ImageU8 g = frames[size_t(t)];
    for (size_t i = 0; i < g.rgb.size(); i += 3) g.rgb[i + 1] = g.rgb[i + 2] = g.rgb[i];
    std::string err;
    REQUIRE(mut3r::png_write_rgb8(d + "/grey/frame_" + idx3(t) + ".png", g.rgb.data(), g.width, g.height,
                                  &err) == Status::ok);
    grey_stream += pnm(g, t == 1 ? 1023 : 255, true);
  }
  write_file(d + "/grey.pgm", grey_stream);
  REQUIRE(run_edge(args("grey_files", {d + "/grey"}), d).code == 0);
  const Run rg = run_edge(args("grey_pnm", {"-"}), d, d + "/grey.pgm");
  INFO(describe(rg));
  REQUIRE(rg.code == 0);
  check_same_outputs(d + "/grey_files", d + "/grey_pnm");
}

TEST_CASE("cli: frames from standard input: bad or cut streams end the run with an error") {
  const std::string model = gguf("tiny-dpt");
  REQUIRE_MESSAGE(exists(model), "run convert_golden_models first");
  const std::string d = fresh_dir("stdin_bad");
  const std::vector<mut3r::ImageU8> frames = golden_frames("tiny-dpt");
  auto run_stdin = [&](const std::string& name, const std::string& bytes, std::vector<std::string> more = {}) {
    write_file(d + "/" + name + ".in", bytes);
    std::vector<std::string> a = {"-m", model, "-o", d + "/" + name, "--threads", "1"};
    a.insert(a.end(), more.begin(), more.end());
    a.push_back("-");
    return run_edge(a, d, d + "/" + name + ".in");
  };
  // Cut inside frame 2: frames 0 and 1 are written, points.ply is complete.
  const std::string two = pnm(frames[0]) + pnm(frames[1]);
  check_error(run_stdin("cut", two + pnm(frames[2]).substr(0, 5000)), 1, "frame stdin:2: the stream ended inside the frame");
  CHECK(count_lines(read_text(d + "/cut/trajectory.txt"), '#') == 2);
  CHECK(exists(d + "/cut/depth/000001.png"));
  CHECK(!exists(d + "/cut/depth/000002.png"));
  CHECK(ply_points(d + "/cut/points.ply") > 0);
  check_error(run_stdin("cut_header", two + "P6 80 4"), 1, "frame stdin:2: the stream ended inside a PNM header");
  check_error(run_stdin("empty", ""), 1, "no frames on standard input");
  check_error(run_stdin("png", read_text(golden("tiny-dpt") + "/frames/frame_000.png")), 1, "P6 or P5 expected");
  check_error(run_stdin("ascii", "P3 80 48 255\n1 2 3"), 1, "P6 or P5 expected");
  check_error(run_stdin("maxval0", "P6 80 48 0\n"), 1, "bad PNM header");
  check_error(run_stdin("maxval", "P6 80 48 65536\n"), 1, "bad PNM header");
  check_error(run_stdin("zero", "P6 0 48 255\n"), 1, "bad PNM header");
  check_error(run_stdin("huge", "P6 16385 16 255\n"), 1, "image too large");
  check_error(run_stdin("huge2", "P6 12000 12000 255\n"), 1, "image too large");
  check_error(run_stdin("long", "P6 99999999999 48 255\n"), 1, "number too large");
  check_error(run_stdin("nospace", "P6 80 48 255x"), 1, "whitespace expected");
  check_error(run_stdin("letters", "P6 80 abc 255\n"), 1, "a number expected");
  // A frame of another size later in the stream: the input size is fixed by the first.
  mut3r::ImageU8 square;
  square.width = square.height = 64;
  square.rgb.assign(64 * 64 * 3, 100);
  check_error(run_stdin("size", two + pnm(square)), 1, "stdin:2");
  // Raw RGB24: cut inside the second frame.
  const std::string raw0(reinterpret_cast<const char*>(frames[0].rgb.data()), frames[0].rgb.size());
  check_error(run_stdin("raw_cut", raw0 + raw0.substr(0, 100), {"--raw", "80x48"}), 1, "frame stdin:1: the stream ended");
  CHECK(count_lines(read_text(d + "/raw_cut/trajectory.txt"), '#') == 1);
  check_error(run_stdin("raw_empty", "", {"--raw", "80x48"}), 1, "no frames on standard input");
  // Usage errors.
  check_error(run_edge({"-m", model, "-o", d + "/u", "--raw", "80x48", golden("tiny-dpt") + "/frames"}, d), 2,
              "--raw is for frames on standard input");
  check_error(run_edge({"-m", model, "-o", d + "/u", "-", golden("tiny-dpt") + "/frames"}, d), 2,
              "must be the only FRAME");
  check_error(run_edge({"-m", model, "-o", d + "/u", "--raw", "0x48", "-"}, d), 2, "bad --raw");
  check_error(run_edge({"-m", model, "-o", d + "/u", "--raw", "20000x20000", "-"}, d), 2, "bad --raw");
}

TEST_CASE("cli: SIGINT stops a stream after the frame in progress, its outputs complete") {
  const std::string model = gguf("tiny-dpt");
  REQUIRE_MESSAGE(exists(model), "run convert_golden_models first");
  const std::string d = fresh_dir("stdin_sigint");
  const std::vector<mut3r::ImageU8> frames = golden_frames("tiny-dpt");
  int fds[2];
  REQUIRE(pipe(fds) == 0);
  posix_spawn_file_actions_t fa;
  posix_spawn_file_actions_init(&fa);
  posix_spawn_file_actions_adddup2(&fa, fds[0], 0);
  posix_spawn_file_actions_addclose(&fa, fds[1]);
  posix_spawn_file_actions_addopen(&fa, 2, (d + "/stderr.txt").c_str(), O_WRONLY | O_CREAT | O_TRUNC, 0644);
  pid_t pid = 0;
  REQUIRE(spawn_edge({"-m", model, "-o", d + "/out", "--threads", "2", "-"}, &fa, &pid) == 0);
  close(fds[0]);
  // Two frames, then the stream stays open: the program waits for the third.
  const std::string two = pnm(frames[0]) + pnm(frames[1]);
  REQUIRE(write(fds[1], two.data(), two.size()) == ssize_t(two.size()));
  // trajectory.txt is flushed per frame: wait (at most a minute) for the two poses.
  for (int i = 0; i < 1200 && count_lines(read_text(d + "/out/trajectory.txt"), '#') < 2; i++) usleep(50000);
  REQUIRE(count_lines(read_text(d + "/out/trajectory.txt"), '#') == 2);
  REQUIRE(kill(pid, SIGINT) == 0);
  const int status = wait_status(pid);
  close(fds[1]);
  const std::string err = read_text(d + "/stderr.txt");
  INFO(err);
  REQUIRE(WIFEXITED(status));
  CHECK(WEXITSTATUS(status) == 128 + SIGINT);
  CHECK(err.find("stopped by signal 2 after 2 frames") != std::string::npos);
  CHECK(ply_points(d + "/out/points.ply") > 0);
  CHECK(exists(d + "/out/depth/000001.png"));
  CHECK(!exists(d + "/out/depth/000002.png"));
}

TEST_CASE("cli: a closed stderr (progress piped into a reader that quit) does not stop the run") {
  const std::string model = gguf("tiny-dpt");
  REQUIRE_MESSAGE(exists(model), "run convert_golden_models first");
  const std::string d = fresh_dir("closed_stderr");
  int fds[2];
  REQUIRE(pipe(fds) == 0);
  close(fds[0]);  // nobody reads: every write to stderr raises SIGPIPE
  posix_spawn_file_actions_t fa;
  posix_spawn_file_actions_init(&fa);
  posix_spawn_file_actions_adddup2(&fa, fds[1], 2);
  pid_t pid = 0;
  REQUIRE(spawn_edge({"-m", model, "-o", d + "/out", golden("tiny-dpt") + "/frames"}, &fa, &pid) == 0);
  close(fds[1]);
  const int status = wait_status(pid);
  CHECK(WIFEXITED(status));
  CHECK(WEXITSTATUS(status) == 0);
  CHECK(count_lines(read_text(d + "/out/trajectory.txt"), '#') == 6);
  CHECK(ply_points(d + "/out/points.ply") > 0);
}

TEST_CASE("cli: --version of both programs") {
  const std::string d = fresh_dir("version");
  const Run r = run_edge({"--version"}, d);
  INFO(describe(r));
  CHECK(r.code == 0);
  CHECK(r.out.find(std::string("mut3r_edge ") + MUT3R_VERSION_STRING + "\nkernels: ") == 0);
  CHECK(r.err.empty());
  check_error(run_edge({"--version=1"}, d), 2, "--version");
  // mut3r_convert (run_edge runs mut3r_edge only).
  posix_spawn_file_actions_t fa;
  posix_spawn_file_actions_init(&fa);
  posix_spawn_file_actions_addopen(&fa, 1, (d + "/convert.txt").c_str(), O_WRONLY | O_CREAT | O_TRUNC, 0644);
  std::string exe = MUT3R_CONVERT_EXE, arg = "--version";
  char* argv[] = {&exe[0], &arg[0], nullptr};
  pid_t pid = 0;
  REQUIRE(posix_spawn(&pid, argv[0], &fa, nullptr, argv, environ) == 0);
  posix_spawn_file_actions_destroy(&fa);
  const int status = wait_status(pid);
  CHECK(WIFEXITED(status));
  CHECK(WEXITSTATUS(status) == 0);
  CHECK(read_text(d + "/convert.txt") == std::string("mut3r_convert ") + MUT3R_VERSION_STRING + "\n");
}
