// mut3r_edge: runs a CUT3R model over a sequence of frames and writes point clouds, depth,
// confidence and camera trajectories. See docs/cli.md.
#include <dirent.h>
#include <signal.h>
#include <sys/resource.h>
#include <sys/stat.h>
#include <sys/types.h>

#include <algorithm>
#include <cctype>
#include <cerrno>
#include <chrono>
#include <cmath>
#include <cstdint>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <exception>
#include <new>
#include <optional>
#include <string>
#include <vector>

#include "kernels.h"
#include "mut3r/compare.h"
#include "mut3r/image.h"
#include "mut3r/io.h"
#include "mut3r/mut3r.h"
#include "stdin_frames.h"

namespace {

const char* const kProg = "mut3r_edge";

constexpr int kExitOk = 0;
constexpr int kExitError = 1;
constexpr int kExitUsage = 2;

// Thrown inside the program, caught in main(): a one-line message and an exit code.
struct CliError {
  int code;
  std::string msg;
};

[[noreturn]] void usage_error(const std::string& msg) { throw CliError{kExitUsage, msg}; }
[[noreturn]] void run_error(const std::string& msg) { throw CliError{kExitError, msg}; }

void print_usage(FILE* f) {
  fprintf(f,
          "usage: %s -m MODEL.gguf -o OUTDIR [options] FRAME...\n"
          "\n"
          "Runs the CUT3R model MODEL.gguf over the frames in order (one recurrent stream) and\n"
          "writes the reconstruction to OUTDIR (created if missing, with its parents).\n"
          "FRAME is one or more image files (PNG, JPEG, BMP), in the order given, or exactly one\n"
          "folder: its files ending in .jpg .jpeg .png .bmp (any case), sorted by name, or '-':\n"
          "frames from standard input, each run as it arrives, until the end of the stream:\n"
          "binary PNM images one after another (P6 colour or P5 grey, 8 or 16 bits; e.g.\n"
          "ffmpeg ... -f image2pipe -c:v ppm -), or with --raw WxH headerless RGB24 frames\n"
          "(ffmpeg ... -f rawvideo -pix_fmt rgb24 -). SIGINT or SIGTERM (Ctrl-C) stops a run\n"
          "after the frame in progress with every output of the frames done complete; the\n"
          "exit status is then 128 + the signal's number. A second signal ends it at once.\n"
          "\n"
          "options:\n"
          "  -m, --model FILE    model weights (GGUF, from mut3r_convert); required\n"
          "  -o, --out DIR       output folder; required\n"
          "  --size WxH          fixed network input size in pixels, multiples of the model's\n"
          "                      patch size (16 in the released ones). Frames are preprocessed at\n"
          "                      long side max(W,H) (or --long-side) and must come out at\n"
          "                      exactly WxH.\n"
          "                      Default: the size the first frame preprocesses to.\n"
          "  --raw WxH           frames on standard input ('-') are headerless RGB24 of WxH\n"
          "                      pixels (3 * W * H bytes each), not PNM images\n"
          "  --long-side N       long side for CUT3R's preprocessing (resize + centre crop);\n"
          "                      224 selects CUT3R's square mode. Default: max(W,H) of --size,\n"
          "                      else the model's training size. All frames must preprocess to\n"
          "                      the size of the first.\n"
          "  --threads N         compute threads (0 = default)\n"
          "  --isa NAME          kernel variant: generic, avx2, avx512, neon, neon-dotprod, or\n"
          "                      best (default; also set by the MUT3R_ISA environment variable)\n"
          "  --attention P       precision of the attention products: auto (default: bf16\n"
          "                      where q, k, v come from Q8_0 weights and the CPU has a bf16\n"
          "                      dot product, else f32), f32, or bf16 (everywhere; without\n"
          "                      the instruction: same values, no faster)\n"
          "  --weights HOW       map (default): the model file mapped read-only; read: read\n"
          "                      into memory (2 MiB pages where the kernel gives them), which\n"
          "                      can be faster where 4 KiB page misses are costly\n"
          "  --conf-thr X        keep a pixel in points.ply if conf_self > X (default 1.5)\n"
          "  --npy               also write every model output of frame t as\n"
          "                      OUTDIR/<ttt>_<key>.npy (float32, CUT3R's shapes)\n"
          "  --outputs LIST      what to compute and write, a comma-separated subset of\n"
          "                      self, world, rgb, pose, motion (default: all); see below.\n"
          "                      world and rgb have only .npy files: they need --npy\n"
          "  --no-gate           plain CUT3R: no MUT3R motion gating (default: gated)\n"
          "  --gate-mode M       two-pass (default: an ungated probe pass, then the gated pass)\n"
          "                      or streaming (one pass; frame t uses frame t-1's score)\n"
          "  --beta X            gate strength, >= 0 (default 1; 0 = no effect)\n"
          "  --tau X             temperature of the motion score (default 1)\n"
          "  --gate-layers A:B   gated decoder blocks [A, B) (default 0:depth/2)\n"
          "  --gates LIST        gates to apply, any of self,state,img (default: all three)\n"
          "  --compare REF.gguf  also run the reference model REF on the same frames (same\n"
          "                      size, threads and gating) and print, per output, how far\n"
          "                      MODEL's outputs are from REF's: max|d|/max|ref| and\n"
          "                      sum|d|/sum|ref|, depth AbsRel and delta<1.25, pose deviation.\n"
          "                      E.g. a q8_0 conversion against the f32 one on your footage.\n"
          "                      REF runs with f32 attention products: --compare with\n"
          "                      REF = MODEL and --attention bf16 shows what bf16 costs.\n"
          "  -q, --quiet         print nothing but errors\n"
          "  -h, --help          show this help and exit\n"
          "  --version           show the version and the kernel variants, and exit\n"
          "\n"
          "outputs in OUTDIR (the --outputs name that writes each in brackets):\n"
          "  points.ply          world point cloud of all frames (binary PLY, xyz float + rgb):\n"
          "                      the self-view points placed by the poses [self]\n"
          "  depth/<t>.png       16-bit depth in millimetres (0 = none), t = 000000, 000001, ...\n"
          "                      [self]\n"
          "  depth/<t>.npy       float32 [H,W] depth in metres (z in the frame's camera) [self]\n"
          "  conf/<t>.npy        float32 [H,W] confidence conf_self (>= 1) [self]\n"
          "  motion/<t>.npy      float32 [H/16,W/16] MUT3R motion score g that gated frame t\n"
          "                      (0 = static; all zeros for an ungated frame); not with\n"
          "                      --no-gate [motion]\n"
          "  motion/<t>.png      the same as a colour heat map at input resolution (nearest\n"
          "                      upsampling; fixed scale 0 black .. 0.5 red .. 1 light yellow)\n"
          "                      [motion]\n"
          "  trajectory.txt      camera-to-world poses, TUM format: t tx ty tz qx qy qz qw\n"
          "                      [pose]\n"
          "  <ttt>_<key>.npy     with --npy: pts3d_in_self_view [1,H,W,3], conf_self [1,H,W]\n"
          "                      [self]; pts3d_in_other_view [1,H,W,3], conf [1,H,W] [world];\n"
          "                      rgb [1,H,W,3] [rgb]; camera_pose [1,7], camera_c2w [1,4,4]\n"
          "                      [pose]; motion [N] (zeros if the frame was not gated) [motion]\n"
          "\n"
          "The engine computes only what is written: the world-frame and colour branches of\n"
          "the heads run only for their .npy files (--npy, and in --outputs or by default).\n"
          "The pose and the recurrent state are computed on every frame, so the selection\n"
          "never changes the values written.\n"
          "\n"
          "exit status: 0 success, 1 error (model, frames, outputs), 2 bad command line.\n",
          kProg);
}

// ---- parsing of option values ---------------------------------------------------------------

bool parse_int(const std::string& s, long lo, long hi, int* out) {
  if (s.empty()) return false;
  errno = 0;
  char* end = nullptr;
  long v = strtol(s.c_str(), &end, 10);
  if (errno != 0 || end == s.c_str() || *end != '\0' || v < lo || v > hi) return false;
  *out = int(v);
  return true;
}

bool parse_float(const std::string& s, float* out) {
  if (s.empty()) return false;
  errno = 0;
  char* end = nullptr;
  double v = strtod(s.c_str(), &end);
  if (errno != 0 || end == s.c_str() || *end != '\0' || !std::isfinite(v) ||
      std::fabs(v) > 3.0e38)
    return false;
  *out = float(v);
  return true;
}

// "WxH" (or "WXH") with positive integers.
bool parse_size(const std::string& s, int* w, int* h) {
  size_t x = s.find_first_of("xX");
  if (x == std::string::npos) return false;
  return parse_int(s.substr(0, x), 1, 1 << 16, w) && parse_int(s.substr(x + 1), 1, 1 << 16, h);
}

// --outputs: what the run writes (and so what the engine computes).
struct OutputSelection {
  bool self = true, world = true, rgb = true, pose = true, motion = true;
  bool given = false;  // --outputs was on the command line
};

// "self,world,rgb,pose,motion" or any non-empty subset.
OutputSelection parse_outputs(const std::string& v) {
  OutputSelection o;
  o.self = o.world = o.rgb = o.pose = o.motion = false;
  o.given = true;
  size_t start = 0;
  while (true) {
    const size_t comma = v.find(',', start);
    const std::string name =
        v.substr(start, comma == std::string::npos ? std::string::npos : comma - start);
    const unsigned flag = mut3r::output_flag(name);  // the maps; "pose" is the CLI's own
    if (flag == mut3r::output_self)
      o.self = true;
    else if (flag == mut3r::output_world)
      o.world = true;
    else if (flag == mut3r::output_rgb)
      o.rgb = true;
    else if (flag == mut3r::output_motion)
      o.motion = true;
    else if (name == "pose")
      o.pose = true;
    else
      usage_error("bad --outputs '" + v + "': " +
                  (name.empty() ? std::string("empty name") : "unknown output '" + name + "'") +
                  " (expected a comma-separated list of self, world, rgb, pose, motion)");
    if (comma == std::string::npos) break;
    start = comma + 1;
  }
  return o;
}

struct Options {
  std::string model;
  std::string outdir;
  bool has_size = false;
  int size_w = 0, size_h = 0;
  int raw_w = 0, raw_h = 0;  // --raw: headerless RGB24 frames on standard input
  bool has_long_side = false;
  int long_side = 0;
  int threads = 0;
  std::string isa;
  mut3r::WeightStorage weights = mut3r::WeightStorage::map;
  mut3r::AttentionPrecision attention = mut3r::AttentionPrecision::automatic;
  float conf_thr = 1.5f;
  bool npy = false;
  OutputSelection outputs;
  bool no_gate = false;
  bool gate_opts = false;  // any --gate-* given
  mut3r::GateOptions gate;
  std::string compare;  // reference model, or empty
  bool quiet = false;
  bool help = false;
  bool version = false;
  std::vector<std::string> inputs;
};

Options parse_args(int argc, char** argv) {
  Options o;
  bool options_done = false;
  for (int i = 1; i < argc; i++) {
    std::string a = argv[i];
    if (options_done || a.empty() || a[0] != '-' || a == "-") {
      o.inputs.push_back(a);
      continue;
    }
    if (a == "--") {
      options_done = true;
      continue;
    }
    // Split "--name=value".
    std::string name = a, inline_value;
    bool has_inline = false;
    if (a.compare(0, 2, "--") == 0) {
      size_t eq = a.find('=');
      if (eq != std::string::npos) {
        name = a.substr(0, eq);
        inline_value = a.substr(eq + 1);
        has_inline = true;
      }
    }
    auto value = [&]() -> std::string {
      if (has_inline) return inline_value;
      if (i + 1 >= argc) usage_error("option " + name + " needs a value");
      return argv[++i];
    };
    auto no_value = [&]() {
      if (has_inline) usage_error("option " + name + " takes no value");
    };
    if (name == "-h" || name == "--help") {
      no_value();
      o.help = true;
    } else if (name == "--version") {
      no_value();
      o.version = true;
    } else if (name == "-m" || name == "--model") {
      o.model = value();
      if (o.model.empty()) usage_error("option " + name + ": empty model path");
    } else if (name == "-o" || name == "--out" || name == "--output") {
      o.outdir = value();
      if (o.outdir.empty()) usage_error("option " + name + ": empty output folder");
    } else if (name == "--size") {
      std::string v = value();
      if (!parse_size(v, &o.size_w, &o.size_h))
        usage_error("bad --size '" + v + "': expected WxH with positive integers, e.g. 512x384");
      o.has_size = true;
    } else if (name == "--raw") {
      std::string v = value();
      if (!parse_size(v, &o.raw_w, &o.raw_h) || !mut3r::image_size_ok(o.raw_w, o.raw_h))
        usage_error("bad --raw '" + v + "': expected WxH, the size of the RGB24 frames on "
                    "standard input, e.g. 640x480");
    } else if (name == "--long-side") {
      std::string v = value();
      if (!parse_int(v, 1, 1 << 16, &o.long_side))
        usage_error("bad --long-side '" + v + "': expected a positive integer");
      o.has_long_side = true;
    } else if (name == "--weights") {
      const std::string v = value();
      if (v == "map") o.weights = mut3r::WeightStorage::map;
      else if (v == "read") o.weights = mut3r::WeightStorage::read;
      else usage_error("bad --weights '" + v + "': expected map or read");
    } else if (name == "--attention") {
      const std::string v = value();
      if (!mut3r::attention_precision_from_name(v, &o.attention))
        usage_error("bad --attention '" + v + "': expected auto, f32 or bf16");
    } else if (name == "--isa") {
      o.isa = value();
      const char* why = nullptr;
      if (!mut3r::kernels::set_isa(o.isa.c_str(), &why))
        usage_error("bad --isa '" + o.isa + "': " + (why ? why : "unknown variant") +
                    " (this machine runs: " + mut3r::kernels::isa_supported() + ")");
    } else if (name == "--threads") {
      std::string v = value();
      if (!parse_int(v, 0, 4096, &o.threads))
        usage_error("bad --threads '" + v + "': expected an integer >= 0");
    } else if (name == "--conf-thr") {
      std::string v = value();
      if (!parse_float(v, &o.conf_thr)) usage_error("bad --conf-thr '" + v + "': expected a number");
    } else if (name == "--npy") {
      no_value();
      o.npy = true;
    } else if (name == "--outputs") {
      o.outputs = parse_outputs(value());
    } else if (name == "--no-gate") {
      no_value();
      o.no_gate = true;
    } else if (name == "--gate-mode") {
      std::string v = value();
      if (v == "two-pass")
        o.gate.mode = mut3r::GateMode::two_pass;
      else if (v == "streaming")
        o.gate.mode = mut3r::GateMode::streaming;
      else
        usage_error("bad --gate-mode '" + v + "': expected two-pass or streaming");
      o.gate_opts = true;
    } else if (name == "--beta") {
      std::string v = value();
      if (!parse_float(v, &o.gate.beta) || !(o.gate.beta >= 0) || !std::isfinite(o.gate.beta))
        usage_error("bad --beta '" + v + "': expected a number >= 0");
      o.gate_opts = true;
    } else if (name == "--tau") {
      std::string v = value();
      if (!parse_float(v, &o.gate.tau) || !std::isfinite(o.gate.tau))
        usage_error("bad --tau '" + v + "': expected a number");
      o.gate_opts = true;
    } else if (name == "--gates") {
      std::string v = value();
      o.gate.gate_self = o.gate.gate_state = o.gate.gate_img = false;
      size_t start = 0;
      while (start <= v.size()) {
        const size_t comma = v.find(',', start);
        const std::string g = v.substr(start, comma == std::string::npos ? std::string::npos : comma - start);
        if (g == "self")
          o.gate.gate_self = true;
        else if (g == "state")
          o.gate.gate_state = true;
        else if (g == "img")
          o.gate.gate_img = true;
        else
          usage_error("bad --gates '" + v + "': expected a comma-separated subset of self,state,img");
        if (comma == std::string::npos) break;
        start = comma + 1;
      }
      o.gate_opts = true;
    } else if (name == "--gate-layers") {
      std::string v = value();
      size_t c = v.find(':');
      if (c == std::string::npos || !parse_int(v.substr(0, c), 0, 1 << 16, &o.gate.layer_begin) ||
          !parse_int(v.substr(c + 1), 0, 1 << 16, &o.gate.layer_end) ||
          o.gate.layer_begin > o.gate.layer_end)
        usage_error("bad --gate-layers '" + v + "': expected A:B with 0 <= A <= B");
      o.gate_opts = true;
    } else if (name == "--compare") {
      o.compare = value();
      if (o.compare.empty()) usage_error("option --compare: empty model path");
    } else if (name == "-q" || name == "--quiet") {
      no_value();
      o.quiet = true;
    } else {
      usage_error("unknown option '" + a + "' (see --help)");
    }
  }
  if (o.help || o.version) return o;
  if (o.no_gate && o.gate_opts)
    usage_error("--no-gate cannot be combined with --beta, --tau, --gates or --gate-* options");
  // An output asked for by name must write something.
  if (o.outputs.given && !o.npy) {
    if (o.outputs.world)
      usage_error(
          "--outputs world: the world-frame points are written only as .npy files; add --npy");
    if (o.outputs.rgb)
      usage_error("--outputs rgb: the predicted colours are written only as .npy files; add --npy");
    if (o.outputs.motion && o.no_gate)
      usage_error("--outputs motion with --no-gate: ungated frames have no motion files; add --npy "
                  "for the all-zero motion.npy, or drop --no-gate");
  }
  if (o.model.empty()) usage_error("no model given (-m MODEL.gguf; see --help)");
  if (o.outdir.empty()) usage_error("no output folder given (-o OUTDIR; see --help)");
  if (o.inputs.empty()) usage_error("no frames given (FRAME... or a folder; see --help)");
  const bool from_stdin = std::find(o.inputs.begin(), o.inputs.end(), "-") != o.inputs.end();
  if (from_stdin && o.inputs.size() != 1)
    usage_error("'-' (frames from standard input) must be the only FRAME");
  if (o.raw_w > 0 && !from_stdin)
    usage_error("--raw is for frames on standard input: give '-' as the FRAME");
  return o;
}

// ---- files ---------------------------------------------------------------------------------

std::string join(const std::string& dir, const std::string& name) {
  if (dir.empty() || dir.back() == '/') return dir + name;
  return dir + "/" + name;
}

std::string base_name(const std::string& path) {
  size_t end = path.size();
  while (end > 1 && path[end - 1] == '/') end--;
  size_t slash = path.rfind('/', end - 1);
  return slash == std::string::npos ? path.substr(0, end) : path.substr(slash + 1, end - slash - 1);
}

bool is_dir(const std::string& p) {
  struct stat st;
  return stat(p.c_str(), &st) == 0 && S_ISDIR(st.st_mode);
}

bool has_image_ext(const std::string& name) {
  size_t dot = name.rfind('.');
  if (dot == std::string::npos || dot == 0) return false;
  std::string ext = name.substr(dot + 1);
  for (char& c : ext) c = char(tolower((unsigned char)c));
  return ext == "jpg" || ext == "jpeg" || ext == "png" || ext == "bmp";
}

// mkdir -p.
bool make_dirs(const std::string& path, std::string* why) {
  std::string cur;
  size_t i = 0;
  while (i <= path.size()) {
    size_t j = path.find('/', i);
    if (j == std::string::npos) j = path.size();
    cur = path.substr(0, j);
    i = j + 1;
    if (cur.empty() || cur == "." || cur == "..") continue;
    if (mkdir(cur.c_str(), 0777) != 0) {
      int e = errno;
      if (e == EEXIST && is_dir(cur)) continue;
      *why = cur + ": " + (e == EEXIST ? "exists and is not a folder" : strerror(e));
      return false;
    }
  }
  if (!is_dir(path)) {
    *why = path + ": not a folder";
    return false;
  }
  return true;
}

struct Frame {
  std::string path;
  std::string name;  // for messages
};

std::vector<Frame> list_frames(const std::vector<std::string>& inputs) {
  std::vector<Frame> frames;
  if (inputs.size() == 1 && is_dir(inputs[0])) {
    const std::string& dir = inputs[0];
    DIR* d = opendir(dir.c_str());
    if (!d) run_error("cannot read folder " + dir + ": " + strerror(errno));
    std::vector<std::string> names;
    while (dirent* e = readdir(d)) {
      std::string n = e->d_name;
      if (n == "." || n == ".." || !has_image_ext(n)) continue;
      struct stat st;
      if (stat(join(dir, n).c_str(), &st) != 0 || !S_ISREG(st.st_mode)) continue;
      names.push_back(n);
    }
    closedir(d);
    std::sort(names.begin(), names.end());  // byte-wise (char_traits compares as unsigned)
    if (names.empty())
      run_error("no frames in folder " + dir + " (no .jpg .jpeg .png .bmp files)");
    for (const auto& n : names) frames.push_back({join(dir, n), n});
    return frames;
  }
  for (const auto& p : inputs) {
    struct stat st;
    if (stat(p.c_str(), &st) != 0)
      run_error("frame " + p + ": cannot open: " + strerror(errno));
    if (S_ISDIR(st.st_mode))
      run_error("frame " + p + " is a folder: give exactly one folder or only image files");
    if (!S_ISREG(st.st_mode)) run_error("frame " + p + ": not a regular file");
    frames.push_back({p, p});
  }
  return frames;
}

// ---- streaming PLY ---------------------------------------------------------------------------

// Writes points.ply while the frames run: the header's vertex count is patched at the end.
// The header has a fixed length whatever the count (a padding comment absorbs the digits).

// ---- timing --------------------------------------------------------------------------------

using Clock = std::chrono::steady_clock;
double ms_since(Clock::time_point t0, Clock::time_point t1) {
  return std::chrono::duration<double, std::milli>(t1 - t0).count();
}

struct Stat {
  double sum = 0, min = 0, max = 0;
  int n = 0;
  void add(double v) {
    if (n == 0 || v < min) min = v;
    if (n == 0 || v > max) max = v;
    sum += v;
    n++;
  }
  double mean() const { return n ? sum / n : 0.0; }
};

double peak_rss_mib() {
  struct rusage ru;
  if (getrusage(RUSAGE_SELF, &ru) != 0) return 0.0;
#if defined(__APPLE__)
  return double(ru.ru_maxrss) / (1024.0 * 1024.0);  // bytes
#else
  return double(ru.ru_maxrss) / 1024.0;  // KiB
#endif
}

std::string frame_file(const std::string& dir, const char* fmt, int t) {
  char buf[64];
  snprintf(buf, sizeof buf, fmt, t);
  return join(dir, buf);
}

uint8_t to_u8(float v) {  // [-1, 1] -> 0..255
  float c = (v + 1.0f) * 0.5f * 255.0f;
  if (!(c > 0.0f)) return 0;  // also NaN
  if (c >= 255.0f) return 255;
  return uint8_t(std::lround(c));
}

uint16_t depth_mm(float z) {
  if (!std::isfinite(z)) return 0;
  double mm = std::round(double(z) * 1000.0);
  if (mm <= 0.0) return 0;
  if (mm >= 65535.0) return 65535;
  return uint16_t(mm);
}

void write_npy(const std::string& path, const float* data, const std::vector<int64_t>& shape) {
  std::string err;
  if (mut3r::npy_write(path, data, shape, &err) != mut3r::Status::ok) run_error(err);
}

// ---- the run -------------------------------------------------------------------------------

// Set by SIGINT / SIGTERM (to the signal's number): the run stops after the frame in progress,
// with every output of the frames done complete (points.ply's header included).
volatile std::sig_atomic_t g_stop_signal = 0;

void on_stop_signal(int sig) { g_stop_signal = sig; }

void install_stop_handlers() {
  struct sigaction sa;
  std::memset(&sa, 0, sizeof sa);
  sa.sa_handler = on_stop_signal;
  sigemptyset(&sa.sa_mask);
  // SA_RESETHAND: a second signal acts as usual and ends the program at once.
  sa.sa_flags = SA_RESETHAND;
  sigaction(SIGINT, &sa, nullptr);
  sigaction(SIGTERM, &sa, nullptr);
  // The products are files: a reader of the progress lines that goes away (stderr piped into
  // `head`, a log collector restarting) must not end the run with its outputs half written.
  signal(SIGPIPE, SIG_IGN);
}

int run(const Options& o) {
  const bool from_stdin = o.inputs.size() == 1 && o.inputs[0] == "-";
  std::vector<Frame> frames;
  if (!from_stdin) frames = list_frames(o.inputs);
  const int n_frames = from_stdin ? -1 : int(frames.size());  // -1: a stream, count unknown
  std::optional<StdinFrames> stdin_frames;  // its buffer only for a stream
  if (from_stdin) stdin_frames.emplace(0, o.raw_w, o.raw_h, &g_stop_signal);
  install_stop_handlers();

  mut3r::Model model;
  std::string err;
  if (model.load(o.model, o.weights, &err) != mut3r::Status::ok)
    run_error("cannot load model " + o.model + ": " + (err.empty() ? "failed" : err));
  const mut3r::ModelConfig& cfg = model.config();
  const int patch = cfg.patch_size > 0 ? cfg.patch_size : 16;
  mut3r::Model ref_model;
  if (!o.compare.empty()) {
    if (ref_model.load(o.compare, o.weights, &err) != mut3r::Status::ok)
      run_error("cannot load reference model " + o.compare + ": " + (err.empty() ? "failed" : err));
    if (ref_model.config().patch_size != cfg.patch_size ||
        ref_model.config().dec_depth != cfg.dec_depth)
      run_error("--compare: " + o.compare + " is another architecture (patch size " +
                std::to_string(ref_model.config().patch_size) + ", " +
                std::to_string(ref_model.config().dec_depth) + " decoder blocks) than " + o.model);
  }

  if (o.has_size && (o.size_w % patch != 0 || o.size_h % patch != 0))
    usage_error("bad --size " + std::to_string(o.size_w) + "x" + std::to_string(o.size_h) +
                ": width and height must be multiples of the patch size " +
                std::to_string(patch));
  if (!o.no_gate && o.gate.layer_end > cfg.dec_depth)
    usage_error("bad --gate-layers " + std::to_string(o.gate.layer_begin) + ":" +
                std::to_string(o.gate.layer_end) + ": the model has " +
                std::to_string(cfg.dec_depth) + " decoder blocks");
  int long_side = o.has_long_side ? o.long_side
                  : o.has_size    ? std::max(o.size_w, o.size_h)
                                  : cfg.train_size;
  if (long_side <= 0)
    run_error("model " + o.model + " has no training size: give --long-side or --size");

  // Frame t into img (its name, for messages, into frame_name); false when there are no more
  // frames or a stop signal came.
  mut3r::ImageU8 img;
  std::string frame_name;
  auto next_frame = [&](int t) -> bool {
    if (!from_stdin) {
      if (t >= n_frames || g_stop_signal) return false;
      frame_name = frames[size_t(t)].name;
      if (mut3r::load_image(frames[size_t(t)].path, &img, &err) != mut3r::Status::ok)
        run_error("frame " + frame_name + ": " + (err.empty() ? "cannot decode" : err));
      return true;
    }
    frame_name = "stdin:" + std::to_string(t);
    std::string why;
    switch (stdin_frames->next(&img, &why)) {
      case StdinFrames::Result::frame: return true;
      case StdinFrames::Result::end:
      case StdinFrames::Result::stopped: return false;
      case StdinFrames::Result::error: break;
    }
    run_error(why);
  };

  // The first frame fixes the input size (its decoding time counts as its load time).
  const auto first_load_t0 = Clock::now();
  if (!next_frame(0)) {
    if (g_stop_signal) {
      fprintf(stderr, "%s: stopped by signal %d before the first frame\n", kProg, int(g_stop_signal));
      return 128 + int(g_stop_signal);
    }
    run_error("no frames on standard input");
  }
  // Preprocessing plan (tables + scratch allocated here, not per frame) for this source size.
  mut3r::Preprocessor pre;
  if (pre.plan(img.width, img.height, long_side, &err) != mut3r::Status::ok)
    run_error("frame " + frame_name + ": " + err);
  const double first_load_ms = ms_since(first_load_t0, Clock::now());
  const int W = pre.out_width(), H = pre.out_height();
  if (o.has_size && (W != o.size_w || H != o.size_h))
    run_error("frame " + frame_name + " (" + std::to_string(img.width) + "x" +
              std::to_string(img.height) + ") preprocesses to " + std::to_string(W) + "x" +
              std::to_string(H) + " at long side " + std::to_string(long_side) + ", not --size " +
              std::to_string(o.size_w) + "x" + std::to_string(o.size_h));
  if (W <= 0 || H <= 0 || W % patch != 0 || H % patch != 0)
    run_error("frame " + frame_name + " preprocesses to " + std::to_string(W) + "x" +
              std::to_string(H) + " at long side " + std::to_string(long_side) +
              ", not a positive multiple of the patch size " + std::to_string(patch));

  // What is written: the selection, less what has no file in this run (world and rgb only
  // have .npy files; ungated motion is all zeros, written only with --npy).
  const bool gated = !o.no_gate;
  const OutputSelection& sel = o.outputs;
  const bool write_world = sel.world && o.npy, write_rgb = sel.rgb && o.npy;
  const bool motion_files = sel.motion && gated;

  // Output folders and files.
  std::string why;
  const std::string depth_dir = join(o.outdir, "depth"), conf_dir = join(o.outdir, "conf"),
                    motion_dir = join(o.outdir, "motion");
  if (!make_dirs(o.outdir, &why) || (sel.self && !make_dirs(depth_dir, &why)) ||
      (sel.self && !make_dirs(conf_dir, &why)) || (motion_files && !make_dirs(motion_dir, &why)))
    run_error("cannot create output folder: " + why);
  mut3r::PlyWriter ply;  // a run stopped by an error still leaves a valid file
  if (sel.self && ply.open(join(o.outdir, "points.ply"), &why) != mut3r::Status::ok) run_error(why);
  const std::string traj_path = join(o.outdir, "trajectory.txt");
  FILE* traj = nullptr;
  if (sel.pose) {
    traj = fopen(traj_path.c_str(), "w");
    if (!traj) run_error("cannot write " + traj_path + ": " + strerror(errno));
  }
  struct Closer {
    FILE*& f;
    ~Closer() {
      if (f) fclose(f);
    }
  } traj_closer{traj};
  if (traj) fprintf(traj, "# timestamp tx ty tz qx qy qz qw\n");

  // The stream and every per-frame buffer, allocated once.
  mut3r::StreamOptions sopt;
  sopt.width = W;
  sopt.height = H;
  sopt.threads = o.threads;
  sopt.attention = o.attention;
  sopt.gate = o.gate;
  sopt.gate.enabled = gated;
  // --compare compares every selected map, also those only --npy would write.
  const bool compare = !o.compare.empty();
  sopt.outputs = (sel.self ? mut3r::output_self : 0u) |
                 (write_world || (compare && sel.world) ? mut3r::output_world : 0u) |
                 (write_rgb || (compare && sel.rgb) ? mut3r::output_rgb : 0u) |
                 (sel.motion ? mut3r::output_motion : 0u);
  mut3r::Stream stream;
  if (stream.create(model, sopt, &err) != mut3r::Status::ok)
    run_error("cannot create a " + std::to_string(W) + "x" + std::to_string(H) + " stream: " + err);
  mut3r::Stream ref_stream;
  mut3r::OutputComparison comparison;
  mut3r::StreamOptions ref_opt = sopt;  // the reference at full precision, whatever --attention says
  ref_opt.attention = mut3r::AttentionPrecision::f32;
  if (!o.compare.empty() && ref_stream.create(ref_model, ref_opt, &err) != mut3r::Status::ok)
    run_error("cannot create a " + std::to_string(W) + "x" + std::to_string(H) +
              " stream of the reference model: " + err);

  const size_t HW = size_t(W) * size_t(H);
  std::vector<float> chw(3 * HW);
  const size_t self_px = sel.self ? HW : 0;  // buffers of the self-view files
  std::vector<float> depth(self_px);
  std::vector<uint16_t> depth16(self_px);
  std::vector<float> world_xyz(3 * self_px);
  std::vector<uint8_t> world_rgb(3 * self_px);
  const int gw = W / patch, gh = H / patch;
  const size_t n_patches = size_t(gw) * size_t(gh);
  const std::vector<float> no_motion(n_patches, 0.0f);  // frames that were not gated
  std::vector<uint8_t> heat(motion_files ? HW * 3 : 0);  // motion heat map
  const std::vector<int64_t> shape_hw = {H, W}, shape_1hw = {1, H, W}, shape_1hw3 = {1, H, W, 3},
                             shape_pose = {1, 7}, shape_c2w = {1, 4, 4},
                             shape_grid = {gh, gw}, shape_g = {int64_t(n_patches)};

  if (!o.quiet) {
    std::string g = "off";
    if (gated) {
      char b[160];
      const int l1 = o.gate.layer_end < 0 ? cfg.dec_depth / 2 : o.gate.layer_end;
      snprintf(b, sizeof b, "%s, beta %g, tau %g, layers %d:%d",
               o.gate.mode == mut3r::GateMode::streaming ? "streaming" : "two-pass",
               double(o.gate.beta), double(o.gate.tau), o.gate.layer_begin, l1);
      g = b;
    }
    std::string list;
    for (auto item : {std::make_pair(sel.self, "self"), std::make_pair(write_world, "world"),
                      std::make_pair(write_rgb, "rgb"), std::make_pair(sel.pose, "pose"),
                      std::make_pair(sel.motion && (gated || o.npy), "motion")})
      if (item.first) list += std::string(list.empty() ? "" : ",") + item.second;
    const std::string what =
        from_stdin ? std::string("frames from standard input (") + stdin_frames->format() + ")"
                   : std::to_string(n_frames) + (n_frames == 1 ? " frame" : " frames");
    fprintf(stderr, "%s: %s at %dx%d (long side %d), model %s, gating %s, outputs %s\n", kProg,
            what.c_str(), W, H, long_side, o.model.c_str(), g.c_str(),
            list.empty() ? "none" : list.c_str());
  }

  Stat st_total, st_load, st_step, st_write, st_ref;
  int frames_done = 0;
  for (int t = 0;; t++) {
    const auto t0 = Clock::now();  // frames from standard input: their wait counts as load
    if (t > 0 && !next_frame(t)) break;
    // A frame of another source size needs a new plan; its output must keep the size.
    if (img.width != pre.src_width() || img.height != pre.src_height()) {
      if (pre.plan(img.width, img.height, long_side, &err) != mut3r::Status::ok)
        run_error("frame " + frame_name + ": " + err);
    }
    const int w = pre.out_width(), h = pre.out_height();
    if (w != W || h != H)
      run_error("frame " + frame_name + " (" + std::to_string(img.width) + "x" +
                std::to_string(img.height) + ") preprocesses to " + std::to_string(w) + "x" +
                std::to_string(h) + ", but the input size is " + std::to_string(W) + "x" +
                std::to_string(H) + (o.has_size ? " (--size)" : " (from the first frame)") +
                ": all frames need the same aspect ratio");
    if (pre.run(img, chw.data(), &err) != mut3r::Status::ok)
      run_error("frame " + frame_name + ": preprocessing failed: " + err);
    const auto t1 = Clock::now();

    mut3r::FrameOutputs out;
    if (stream.step(chw.data(), &out, &err) != mut3r::Status::ok)
      run_error("frame " + frame_name + ": model step failed: " + err);
    if (out.width != W || out.height != H ||
        (sel.self && (!out.pts3d_in_self_view || !out.conf_self)) ||
        (write_world && (!out.pts3d_in_other_view || !out.conf)) || (write_rgb && !out.rgb))
      run_error("frame " + frame_name + ": the engine did not return the outputs asked for");
    auto t2 = Clock::now();
    double ref_ms = 0;
    if (!o.compare.empty()) {  // the reference's step is timed apart from the frame's
      mut3r::FrameOutputs ref_out;
      if (ref_stream.step(chw.data(), &ref_out, &err) != mut3r::Status::ok)
        run_error("frame " + frame_name + ": reference model step failed: " + err);
      comparison.add(out, ref_out);
      const auto t2r = Clock::now();
      ref_ms = ms_since(t2, t2r);
      st_ref.add(ref_ms);
      t2 = t2r;
    }

    std::string e2;
    const float* P = out.pts3d_in_self_view;
    const float* C = out.conf_self;
    if (sel.self) {
      // World points X_w = R X_self + t (camera-to-world), conf_self > threshold.
      const float* c2w = out.camera_c2w;
      size_t n_pts = 0;
      for (size_t i = 0; i < HW; i++) {
        const float x = P[3 * i], y = P[3 * i + 1], z = P[3 * i + 2];
        depth[i] = z;
        depth16[i] = depth_mm(z);
        if (!(C[i] > o.conf_thr)) continue;
        float* xw = &world_xyz[3 * n_pts];
        for (int r = 0; r < 3; r++)
          xw[r] = c2w[4 * r] * x + c2w[4 * r + 1] * y + c2w[4 * r + 2] * z + c2w[4 * r + 3];
        if (!std::isfinite(xw[0]) || !std::isfinite(xw[1]) || !std::isfinite(xw[2])) continue;
        uint8_t* rgb = &world_rgb[3 * n_pts];
        rgb[0] = to_u8(chw[i]);
        rgb[1] = to_u8(chw[HW + i]);
        rgb[2] = to_u8(chw[2 * HW + i]);
        n_pts++;
      }
      if (ply.append(world_xyz.data(), world_rgb.data(), n_pts, &why) != mut3r::Status::ok)
        run_error(why);
      if (mut3r::png_write_gray16(frame_file(depth_dir, "%06d.png", t), depth16.data(), W, H,
                                  &e2) != mut3r::Status::ok)
        run_error(e2);
      write_npy(frame_file(depth_dir, "%06d.npy", t), depth.data(), shape_hw);
      write_npy(frame_file(conf_dir, "%06d.npy", t), C, shape_hw);
    }
    if (traj) {  // flushed per frame: a stream's trajectory can be followed as it grows
      fprintf(traj, "%s\n", mut3r::tum_line(double(t), out.camera_pose).c_str());
      fflush(traj);
    }
    const float* motion = out.gated && out.motion ? out.motion : no_motion.data();
    if (motion_files) {
      write_npy(frame_file(motion_dir, "%06d.npy", t), motion, shape_grid);
      mut3r::motion_heatmap_rgb8(motion, gw, gh, W / gw, heat.data());
      if (mut3r::png_write_rgb8(frame_file(motion_dir, "%06d.png", t), heat.data(), W, H, &e2) !=
          mut3r::Status::ok)
        run_error(e2);
    }

    if (o.npy) {
      char prefix[32];
      snprintf(prefix, sizeof prefix, "%03d_", t);
      const std::string p = join(o.outdir, prefix);
      if (sel.self) {
        write_npy(p + "pts3d_in_self_view.npy", P, shape_1hw3);
        write_npy(p + "conf_self.npy", C, shape_1hw);
      }
      if (write_world) {
        write_npy(p + "pts3d_in_other_view.npy", out.pts3d_in_other_view, shape_1hw3);
        write_npy(p + "conf.npy", out.conf, shape_1hw);
      }
      if (write_rgb) write_npy(p + "rgb.npy", out.rgb, shape_1hw3);
      if (sel.pose) {
        write_npy(p + "camera_pose.npy", out.camera_pose, shape_pose);
        write_npy(p + "camera_c2w.npy", out.camera_c2w, shape_c2w);
      }
      if (sel.motion) write_npy(p + "motion.npy", motion, shape_g);
    }
    const auto t3 = Clock::now();

    const double extra = t == 0 ? first_load_ms : 0.0;
    const double total = ms_since(t0, t3) + extra - ref_ms;
    st_total.add(total);
    st_load.add(ms_since(t0, t1) + extra);
    st_step.add(ms_since(t1, t2));
    st_write.add(ms_since(t2, t3));
    frames_done = t + 1;
    if (!o.quiet && n_frames >= 0)
      fprintf(stderr, "frame %d/%d %s  %.1f ms\n", t + 1, n_frames, base_name(frame_name).c_str(),
              total);
    else if (!o.quiet)
      fprintf(stderr, "frame %d %s  %.1f ms\n", t + 1, frame_name.c_str(), total);
  }
  if (g_stop_signal && !o.quiet)
    fprintf(stderr, "%s: stopped by signal %d after %d frame%s; their outputs are complete\n",
            kProg, int(g_stop_signal), frames_done, frames_done == 1 ? "" : "s");

  if (sel.self && ply.finish(&why) != mut3r::Status::ok) run_error(why);
  if (traj) {
    bool traj_ok = fflush(traj) == 0 && !ferror(traj);
    traj_ok = fclose(traj) == 0 && traj_ok;
    traj = nullptr;
    if (!traj_ok) run_error("write failed: " + traj_path);
  }

  if (!o.quiet) {
    if (sel.self)
      fprintf(stderr, "%s: %d frames, %llu points (conf_self > %g) -> %s\n", kProg, frames_done,
              (unsigned long long)ply.count(), double(o.conf_thr), o.outdir.c_str());
    else
      fprintf(stderr, "%s: %d frames -> %s\n", kProg, frames_done, o.outdir.c_str());
    fprintf(stderr, "  per frame        mean %8.1f ms  min %8.1f ms  max %8.1f ms\n",
            st_total.mean(), st_total.min, st_total.max);
    fprintf(stderr, "  load+preprocess  mean %8.1f ms  min %8.1f ms  max %8.1f ms\n",
            st_load.mean(), st_load.min, st_load.max);
    fprintf(stderr, "  step             mean %8.1f ms  min %8.1f ms  max %8.1f ms\n",
            st_step.mean(), st_step.min, st_step.max);
    fprintf(stderr, "  write outputs    mean %8.1f ms  min %8.1f ms  max %8.1f ms\n",
            st_write.mean(), st_write.min, st_write.max);
    if (!o.compare.empty())
      fprintf(stderr, "  reference step   mean %8.1f ms  min %8.1f ms  max %8.1f ms\n",
              st_ref.mean(), st_ref.min, st_ref.max);
    fprintf(stderr, "  kernels %s, %d threads, attention products %s\n", mut3r::kernels::isa_name(),
            mut3r::kernels::max_threads(), mut3r::attention_precision_description(o.attention).c_str());
    fprintf(stderr, "  arena %zu bytes (%.1f MiB), weights %zu bytes, peak RSS %.1f MiB\n",
            stream.arena_bytes(), double(stream.arena_bytes()) / (1024.0 * 1024.0),
            model.weight_bytes(), peak_rss_mib());
  }
  if (!o.compare.empty()) {  // the result asked for: on stdout, also with --quiet
    printf("compare: %s against %s, %d frame%s (max rel = max|d|/max|ref|, mean rel = "
           "sum|d|/sum|ref|)\n%s",
           o.model.c_str(), o.compare.c_str(), comparison.frames(), comparison.frames() == 1 ? "" : "s",
           comparison.report().c_str());
    fflush(stdout);
  }
  return g_stop_signal ? 128 + int(g_stop_signal) : kExitOk;
}

// Messages from the library may span lines; the CLI prints one.
std::string one_line(std::string s) {
  for (char& c : s)
    if (c == '\n' || c == '\r') c = ' ';
  while (!s.empty() && s.back() == ' ') s.pop_back();
  return s;
}

}  // namespace

int main(int argc, char** argv) {
  try {
    Options o = parse_args(argc, argv);
    if (o.help) {
      print_usage(stdout);
      return kExitOk;
    }
    if (o.version) {
      printf("%s %s\nkernels: %s (variants in this build for this CPU: %s)\n", kProg, mut3r::version(),
             mut3r::kernels::isa_name(), mut3r::kernels::isa_supported());
      return kExitOk;
    }
    return run(o);
  } catch (const CliError& e) {
    fprintf(stderr, "%s: error: %s\n", kProg, one_line(e.msg).c_str());
    return e.code;
  } catch (const std::bad_alloc&) {
    fprintf(stderr, "%s: error: out of memory\n", kProg);
  } catch (const std::exception& e) {
    fprintf(stderr, "%s: error: %s\n", kProg, e.what());
  } catch (...) {
    fprintf(stderr, "%s: error: unexpected internal error\n", kProg);
  }
  return kExitError;
}
