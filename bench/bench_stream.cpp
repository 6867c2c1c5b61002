// End-to-end streaming benchmark: preprocessing + one Stream::step per frame, per gating mode.
//
//   bench_stream MODEL.gguf [--size WxH] [--camera WxH] [--frames N] [--threads T]
//                [--warmup W] [--modes ungated,two-pass,streaming] [--interleave] [--per-frame]
//                [--outputs self,world,rgb,motion] [--attention auto|f32|bf16]
//
// Each frame is a synthetic 8-bit RGB camera image (default 640x480: a gradient, a texture and
// a square that moves from frame to frame), preprocessed by mut3r::Preprocessor to the model
// input size and run through the stream. Per mode it prints ms/frame (mean / min) for the
// preprocessing and each stage of FrameOutputs::timing, the achieved GFLOP/s (2 * analytic MACs
// / step time, frame_macs.h), the CPU utilisation (process CPU time / wall time / threads: it
// shows when something else had the cores; with more than one thread and OpenMP's default
// spin-waiting that costs far more than the cores taken, and a note says so), arena, weight and
// peak RSS bytes, then the gating cost ratios.
// Slow results are only printed: the exit status is non-zero for errors alone.
#include <sys/resource.h>

#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstdint>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <ctime>
#include <fstream>
#include <memory>
#include <string>
#include <thread>
#include <vector>

#include "frame_macs.h"
#include "gguf.h"
#include "kernels.h"
#include "kernels_internal.h"
#include "mut3r/image.h"
#include "mut3r/mut3r.h"

namespace {

using clk = std::chrono::steady_clock;

double ms_since(clk::time_point t0) {
  return std::chrono::duration<double, std::milli>(clk::now() - t0).count();
}

void usage(std::FILE* f) {
  std::fprintf(f,
               "usage: bench_stream MODEL.gguf [--size WxH] [--camera WxH] [--frames N]\n"
               "                    [--threads T] [--warmup W] [--modes LIST] [--interleave]\n"
               "                    [--per-frame] [--outputs LIST] [--weights map|read]\n"
               "                    [--attention auto|f32|bf16]\n"
               "\n"
               "  --size WxH     model input (default: the camera image preprocessed at the\n"
               "                 model's training size: 224x224 or 512x384)\n"
               "  --camera WxH   synthetic 8-bit RGB source image (default 640x480)\n"
               "  --frames N     timed frames per mode (default 5)\n"
               "  --warmup W     untimed frames first (default 1)\n"
               "  --threads T    kernel threads (default 0: OpenMP default)\n"
               "  --modes LIST   comma-separated: ungated, two-pass, streaming (default all)\n"
               "  --interleave   all modes' streams at once, taking turns frame by frame (the\n"
               "                 default runs one mode after the other, one stream at a time)\n"
               "  --per-frame    also print every frame's times as it runs\n"
               "  --outputs LIST the maps the streams compute: comma-separated self, world,\n"
               "                 rgb, motion (default all; pose and state always run)\n"
               "  --weights HOW  map (default): the file mapped; read: read into memory\n"
               "                 (mut3r::WeightStorage)\n"
               "  --attention P  precision of the attention products (default auto:\n"
               "                 mut3r::AttentionPrecision)\n");
}

bool parse_size(const char* s, int* w, int* h) {
  char x = 0;
  char tail = 0;
  return s && std::sscanf(s, "%d%c%d%c", w, &x, h, &tail) == 3 && (x == 'x' || x == 'X') &&
         *w > 0 && *h > 0;
}

bool parse_int(const char* s, int lo, int* v) {
  if (!s || !*s) return false;
  char* end = nullptr;
  const long x = std::strtol(s, &end, 10);
  if (!end || *end || x < lo || x > 1000000) return false;
  *v = int(x);
  return true;
}

const char* env_or_unset(const char* name) {
  const char* v = std::getenv(name);
  return v && *v ? v : "(unset)";
}

std::string cpu_model() {
  std::ifstream f("/proc/cpuinfo");
  std::string line;
  while (std::getline(f, line)) {
    const size_t c = line.find(':');
    if (c == std::string::npos) continue;
    std::string key = line.substr(0, c);
    while (!key.empty() && (key.back() == ' ' || key.back() == '\t')) key.pop_back();
    if (key == "model name" || key == "Model" || key == "Hardware") {
      std::string v = line.substr(c + 1);
      while (!v.empty() && v.front() == ' ') v.erase(v.begin());
      return v;
    }
  }
  return "unknown";
}

std::string load_average() {
  std::ifstream f("/proc/loadavg");
  std::string a, b, c;
  if (!(f >> a >> b >> c)) return "unknown";
  return a + " " + b + " " + c;
}

long peak_rss_kib() {
  rusage u{};
  getrusage(RUSAGE_SELF, &u);
  return u.ru_maxrss;  // KiB on Linux
}

// A camera-like frame: horizontal / vertical gradients, a fine texture, and a bright square
// that moves 8 pixels right and 4 down per frame (something for the motion gate to see).
void synth_frame(int w, int h, int t, std::vector<uint8_t>* rgb) {
  rgb->resize(size_t(3) * w * h);
  const int side = std::max(8, std::min(w, h) / 5);
  const int sx = (8 * t) % std::max(1, w - side), sy = (4 * t) % std::max(1, h - side);
  for (int y = 0; y < h; ++y)
    for (int x = 0; x < w; ++x) {
      uint8_t* p = rgb->data() + 3 * (size_t(y) * w + x);
      const int tex = ((x * 7 + y * 13) ^ (x * y)) & 31;
      int r = 255 * x / w, g = 255 * y / h, b = 128 + tex - 16;
      if (x >= sx && x < sx + side && y >= sy && y < sy + side) r = 250, g = 240, b = 40;
      p[0] = uint8_t(std::min(255, r + tex / 2));
      p[1] = uint8_t(std::min(255, g + tex / 4));
      p[2] = uint8_t(std::max(0, std::min(255, b)));
    }
}

struct Acc {
  double sum = 0, min = 1e300;
  int n = 0;
  void add(double v) {
    sum += v;
    min = std::min(min, v);
    ++n;
  }
  double mean() const { return n ? sum / n : 0.0; }
  double best() const { return n ? min : 0.0; }
};

struct ModeResult {
  std::string name;
  Acc pre, enc, retr, probe, dec, heads, step, total;
  double cpu_ms = 0;  // process CPU time during the timed steps, all threads
  double macs = 0;  // summed over the timed frames
  size_t arena = 0;
  long rss_kib = 0;
  int gated = 0;
};

struct Mode {
  const char* name;
  bool enabled;
  mut3r::GateMode mode;
};

const Mode kModes[] = {{"ungated", false, mut3r::GateMode::two_pass},
                       {"two-pass", true, mut3r::GateMode::two_pass},
                       {"streaming", true, mut3r::GateMode::streaming}};

void check_macs() {
  struct C {
    const char* what;
    mut3r::HeadType head;
    int H, W;
    double doc_g;
  } cs[] = {{"224 linear, 224x224", mut3r::HeadType::linear, 224, 224, 213.6},
            {"512 DPT, 512x384", mut3r::HeadType::dpt, 384, 512, 792.3},
            {"512 DPT, 512x288", mut3r::HeadType::dpt, 288, 512, 615.8}};
  std::printf("MAC formulas vs the architecture reference (section 11.2, frame t >= 1):\n");
  for (const C& c : cs) {
    const double g = double(bench::frame_macs(mut3r::released_model_config(c.head), c.H, c.W, false)) * 1e-9;
    const bool ok = std::fabs(g - c.doc_g) <= 0.05 + 1e-9;
    std::printf("  %-22s %8.2f GMAC (doc %.1f) %s\n", c.what, g, c.doc_g, ok ? "ok" : "MISMATCH");
  }
}

}  // namespace

int main(int argc, char** argv) {
  std::string model_path;
  int W = 0, H = 0, cam_w = 640, cam_h = 480, frames = 5, warmup = 1, threads = 0;
  bool per_frame = false, interleave = false;
  mut3r::WeightStorage storage = mut3r::WeightStorage::map;
  unsigned outputs = mut3r::output_all;
  mut3r::AttentionPrecision attention = mut3r::AttentionPrecision::automatic;
  std::vector<const Mode*> modes;
  for (int i = 1; i < argc; ++i) {
    const char* a = argv[i];
    auto val = [&]() -> const char* { return i + 1 < argc ? argv[++i] : nullptr; };
    if (!std::strcmp(a, "-h") || !std::strcmp(a, "--help")) {
      usage(stdout);
      return 0;
    } else if (!std::strcmp(a, "--size")) {
      if (!parse_size(val(), &W, &H)) return usage(stderr), 2;
    } else if (!std::strcmp(a, "--camera")) {
      if (!parse_size(val(), &cam_w, &cam_h)) return usage(stderr), 2;
    } else if (!std::strcmp(a, "--frames")) {
      if (!parse_int(val(), 1, &frames)) return usage(stderr), 2;
    } else if (!std::strcmp(a, "--warmup")) {
      if (!parse_int(val(), 0, &warmup)) return usage(stderr), 2;
    } else if (!std::strcmp(a, "--threads")) {
      if (!parse_int(val(), 0, &threads)) return usage(stderr), 2;
    } else if (!std::strcmp(a, "--per-frame")) {
      per_frame = true;
    } else if (!std::strcmp(a, "--weights")) {
      const char* v = val();
      if (v && !std::strcmp(v, "map")) storage = mut3r::WeightStorage::map;
      else if (v && !std::strcmp(v, "read")) storage = mut3r::WeightStorage::read;
      else return usage(stderr), 2;
    } else if (!std::strcmp(a, "--attention")) {
      const char* v = val();
      if (!v || !mut3r::attention_precision_from_name(v, &attention)) return usage(stderr), 2;
    } else if (!std::strcmp(a, "--interleave")) {
      interleave = true;
    } else if (!std::strcmp(a, "--outputs")) {
      const char* v = val();
      if (!v) return usage(stderr), 2;
      const std::string list = v;
      outputs = 0;
      for (size_t b = 0; b <= list.size();) {
        const size_t e = std::min(list.find(',', b), list.size());
        const std::string o = list.substr(b, e - b);
        const unsigned flag = mut3r::output_flag(o);
        if (!flag) {
          std::fprintf(stderr, "bench_stream: unknown output '%s' (self, world, rgb, motion)\n", o.c_str());
          return 2;
        }
        outputs |= flag;
        b = e + 1;
      }
    } else if (!std::strcmp(a, "--modes")) {
      const char* v = val();
      if (!v) return usage(stderr), 2;
      std::string list = v;
      size_t b = 0;
      while (b <= list.size()) {
        const size_t e = std::min(list.find(',', b), list.size());
        const std::string m = list.substr(b, e - b);
        const Mode* found = nullptr;
        for (const Mode& k : kModes)
          if (m == k.name) found = &k;
        if (!found) {
          std::fprintf(stderr, "bench_stream: unknown mode '%s'\n", m.c_str());
          return 2;
        }
        if (std::find(modes.begin(), modes.end(), found) == modes.end()) modes.push_back(found);
        b = e + 1;
      }
    } else if (a[0] == '-') {
      std::fprintf(stderr, "bench_stream: unknown option '%s'\n", a);
      usage(stderr);
      return 2;
    } else if (model_path.empty()) {
      model_path = a;
    } else {
      usage(stderr);
      return 2;
    }
  }
  if (model_path.empty()) {
    usage(stderr);
    return 2;
  }
  if (modes.empty())
    for (const Mode& k : kModes) modes.push_back(&k);

  std::printf("machine: %s, %u logical cores\n", cpu_model().c_str(),
              std::thread::hardware_concurrency());
  if (threads > 0) mut3r::kernels::set_threads(threads);
  std::printf("threads: %d (requested %d; 0 = OpenMP default)\n", mut3r::kernels::max_threads(),
              threads);
  const std::string isa = mut3r::kernels::isa_name();
  std::printf("kernels: %s%s\n", isa.c_str(),
              isa == "generic" ? " (the portable scalar reference, kernels/*_generic.cpp)" : "");
  std::printf("attention products: %s\n", mut3r::attention_precision_description(attention).c_str());
  std::printf("OpenMP waiting: OMP_WAIT_POLICY=%s GOMP_SPINCOUNT=%s\n", env_or_unset("OMP_WAIT_POLICY"),
              env_or_unset("GOMP_SPINCOUNT"));
  std::printf("load average at start: %s\n", load_average().c_str());
  // This machine's fp32 peak, measured now and again at the end (the better one counts): the
  // register-resident FMA loop of the kernel variant in use.
  const mut3r::kernels::IsaTable& isa_table = mut3r::kernels::active_isa();
  isa_table.peak_f32_gflops(mut3r::kernels::max_threads());
  double peak = isa_table.peak_f32_gflops(mut3r::kernels::max_threads());
  check_macs();

  mut3r::Model model;
  std::string err;
  const auto tl = clk::now();
  if (model.load(model_path, storage, &err) != mut3r::Status::ok) {
    std::fprintf(stderr, "bench_stream: %s\n", err.c_str());
    return 1;
  }
  const double load_ms = ms_since(tl);
  const mut3r::ModelConfig& cfg = model.config();
  std::string weight_types;  // tensors and bytes per storage type
  {
    mut3r::GgufFile f;
    if (f.open(model_path, &err) == mut3r::Status::ok) {
      mut3r::GgmlTypeTally tally;
      for (const mut3r::GgufTensor& t : f.tensors()) tally.add(t.type, t.nbytes);
      weight_types = tally.str();
      const mut3r::GgufValue* wt = f.value("cut3r.weight_type");
      if (wt) weight_types = "--type " + wt->s + ": " + weight_types;
    }
  }

  // Model input: the camera image through CUT3R's preprocessing.
  const int long_side = W > 0 ? (W == 224 && H == 224 ? 224 : std::max(W, H)) : cfg.train_size;
  int pw = 0, ph = 0;
  mut3r::preprocess_size(cam_w, cam_h, long_side, &pw, &ph);
  if (W > 0 && (pw != W || ph != H)) {
    std::fprintf(stderr,
                 "bench_stream: a %dx%d camera image preprocesses to %dx%d at long side %d, not "
                 "%dx%d; pass a --camera of the same aspect\n",
                 cam_w, cam_h, pw, ph, long_side, W, H);
    return 2;
  }
  W = pw;
  H = ph;
  mut3r::Preprocessor pre;
  if (pre.plan(cam_w, cam_h, long_side, &err) != mut3r::Status::ok) {
    std::fprintf(stderr, "bench_stream: %s\n", err.c_str());
    return 1;
  }
  std::printf("model: %s (%s, train size %d), loaded in %.0f ms\n", model_path.c_str(),
              cfg.head_type == mut3r::HeadType::dpt ? "dpt" : "linear", cfg.train_size, load_ms);
  std::printf("  encoder %dx%d (%d heads), decoder %dx%d (%d / %d heads), state %d, memory %dx%d\n",
              cfg.enc_dim, cfg.enc_depth, cfg.enc_heads, cfg.dec_dim, cfg.dec_depth, cfg.dec_heads,
              cfg.state_heads, cfg.state_size, cfg.mem_size, cfg.mem_dim);
  std::printf("  weights: %s\n", weight_types.c_str());
  std::printf("input: %dx%d camera RGB8 -> %dx%d model input (long side %d, %s); %d warmup + %d "
              "timed frames per mode, %s\n",
              cam_w, cam_h, W, H, long_side,
              pre.filter() == mut3r::ResampleFilter::lanczos ? "lanczos" : "bicubic", warmup,
              frames, interleave ? "modes interleaved frame by frame" : "one mode after the other");
  std::printf("outputs:%s%s%s%s + pose (GMAC, GFLOP/s and %%peak count all outputs: 0 otherwise)\n",
              outputs & mut3r::output_self ? " self" : "", outputs & mut3r::output_world ? " world" : "",
              outputs & mut3r::output_rgb ? " rgb" : "", outputs & mut3r::output_motion ? " motion" : "");
  {
    const bench::FrameMacs m = bench::frame_mac_breakdown(cfg, H, W, false);
    std::printf("GMAC/frame (t >= 1, ungated): patch %.3f, encoder %.2f, dec_embed %.3f, image "
                "stream %.2f, state stream %.2f, retriever %.2f, final_transform %.2f, heads "
                "%.2f; total %.2f (two-pass +%.2f)\n",
                m.patch_embed * 1e-9, m.encoder * 1e-9, m.decoder_embed * 1e-9,
                m.image_stream * 1e-9, m.state_stream * 1e-9, m.retriever * 1e-9,
                m.final_transform * 1e-9, m.heads * 1e-9, m.total() * 1e-9,
                bench::frame_macs(cfg, H, W, true) * 1e-9 - m.total() * 1e-9);
  }

  // The frames, made before timing (only the preprocessing of them is timed).
  std::vector<std::vector<uint8_t>> cams(size_t(warmup + frames));
  for (int t = 0; t < warmup + frames; ++t) synth_frame(cam_w, cam_h, t, &cams[size_t(t)]);
  std::vector<float> chw(pre.out_floats());

  // One stream per mode. Sequential (default): each mode runs all its frames before the next
  // stream is created. Interleaved: all streams live at once and take turns frame by frame, so
  // slow drifts in what else the machine runs hit every mode alike.
  std::vector<ModeResult> results(modes.size());
  std::vector<std::unique_ptr<mut3r::Stream>> streams(modes.size());
  auto create = [&](size_t m) {
    const Mode* md = modes[m];
    results[m].name = md->name;
    mut3r::StreamOptions opt;
    opt.width = W;
    opt.height = H;
    opt.threads = threads;
    opt.gate.enabled = md->enabled;
    opt.gate.mode = md->mode;
    opt.outputs = outputs;
    opt.attention = attention;
    streams[m].reset(new mut3r::Stream);
    if (streams[m]->create(model, opt, &err) != mut3r::Status::ok) {
      std::fprintf(stderr, "bench_stream: %s: %s\n", md->name, err.c_str());
      return false;
    }
    results[m].arena = streams[m]->arena_bytes();
    return true;
  };
  auto frame = [&](size_t m, int t) {
    const Mode* md = modes[m];
    ModeResult& r = results[m];
    const auto t0 = clk::now();
    if (pre.run(cams[size_t(t)].data(), cam_w, cam_h, chw.data(), &err) != mut3r::Status::ok) {
      std::fprintf(stderr, "bench_stream: %s\n", err.c_str());
      return false;
    }
    const double pre_ms = ms_since(t0);
    const auto t1 = clk::now();
    const std::clock_t c1 = std::clock();
    mut3r::FrameOutputs out;
    if (streams[m]->step(chw.data(), &out, &err) != mut3r::Status::ok) {
      std::fprintf(stderr, "bench_stream: %s: frame %d: %s\n", md->name, t, err.c_str());
      return false;
    }
    const double step_ms = ms_since(t1);
    const double cpu_ms = 1000.0 * double(std::clock() - c1) / CLOCKS_PER_SEC;
    if (per_frame)
      std::printf("  %-10s frame %d%s: preproc %.1f, step %.1f ms (encoder %.1f, retriever %.1f, "
                  "probe %.1f, decoder %.1f, heads %.1f)\n",
                  md->name, t, t < warmup ? " (warmup)" : "", pre_ms, step_ms,
                  out.timing.encoder_ms, out.timing.retriever_ms, out.timing.probe_ms,
                  out.timing.decoder_ms, out.timing.heads_ms);
    if (t < warmup) return true;
    r.pre.add(pre_ms);
    r.enc.add(out.timing.encoder_ms);
    r.retr.add(out.timing.retriever_ms);
    r.probe.add(out.timing.probe_ms);
    r.dec.add(out.timing.decoder_ms);
    r.heads.add(out.timing.heads_ms);
    r.step.add(step_ms);
    r.cpu_ms += cpu_ms;
    r.total.add(pre_ms + step_ms);
    r.gated += out.gated ? 1 : 0;
    r.macs += double(bench::frame_macs(
        cfg, H, W, md->enabled && md->mode == mut3r::GateMode::two_pass, t == 0));
    return true;
  };
  if (interleave) {
    for (size_t m = 0; m < modes.size(); ++m)
      if (!create(m)) return 1;
    for (int t = 0; t < warmup + frames; ++t)
      for (size_t m = 0; m < modes.size(); ++m)
        if (!frame(m, t)) return 1;
    for (size_t m = 0; m < modes.size(); ++m) results[m].rss_kib = peak_rss_kib();
  } else {
    for (size_t m = 0; m < modes.size(); ++m) {
      if (!create(m)) return 1;
      for (int t = 0; t < warmup + frames; ++t)
        if (!frame(m, t)) return 1;
      results[m].rss_kib = peak_rss_kib();
      streams[m].reset();
    }
  }

  const int nthreads = mut3r::kernels::max_threads();
  peak = std::max(peak, isa_table.peak_f32_gflops(nthreads));
  std::printf("\nmeasured fp32 peak: %.1f GFLOP/s (%s FMA loop, %d threads; best of start and end)\n",
              peak, isa_table.name, nthreads);
  std::printf("\nms/frame, mean / min over %d frames; total = preprocessing + Stream::step wall "
              "time; GFLOP/s = 2 x analytic MACs / step time (mean), %%peak of the fp32 peak above; cpu = process CPU time / "
              "(step wall time x %d threads), below ~95%% when other processes took the cores "
              "(contention for caches or a shared physical core does not show)\n",
              frames, nthreads);
  std::printf("%-10s %17s %17s %17s %17s %17s %17s %19s %8s %6s %5s %6s %9s %10s %12s\n", "mode",
              "preproc", "encoder", "retriever", "probe", "decoder", "heads", "total", "GFLOP/s",
              "%peak", "cpu", "gated", "arena MiB", "weight MiB", "peak RSS MiB");
  auto cell = [](const Acc& a) {
    char b[48];
    if (a.mean() >= 1000.0)
      std::snprintf(b, sizeof b, "%.0f / %.0f", a.mean(), a.best());
    else
      std::snprintf(b, sizeof b, "%.1f / %.1f", a.mean(), a.best());
    return std::string(b);
  };
  for (const ModeResult& r : results) {
    // The MAC formulas count every head: with fewer outputs there is no honest GFLOP/s.
    const double gflops = r.step.sum > 0 && outputs == mut3r::output_all
                              ? 2.0 * r.macs / (r.step.sum * 1e-3) * 1e-9 : 0.0;
    const double cpu = r.step.sum > 0 ? 100.0 * r.cpu_ms / (r.step.sum * nthreads) : 0.0;
    char gated[16];
    std::snprintf(gated, sizeof gated, "%d/%d", r.gated, r.total.n);
    std::printf("%-10s %17s %17s %17s %17s %17s %17s %19s %8.2f %5.1f%% %4.0f%% %6s %9.1f %10.1f %12.1f\n",
                r.name.c_str(), cell(r.pre).c_str(), cell(r.enc).c_str(), cell(r.retr).c_str(),
                cell(r.probe).c_str(), cell(r.dec).c_str(), cell(r.heads).c_str(),
                cell(r.total).c_str(), gflops, 100.0 * gflops / peak, cpu, gated, double(r.arena) / 1048576.0,
                double(model.weight_bytes()) / 1048576.0, double(r.rss_kib) / 1024.0);
  }

  // Idle team threads spin at the kernels' barriers (libgomp's default): when another process
  // holds one of the cores, the running thread spins until its partner gets the core back,
  // every op. Frames then take many times the one-thread time.
  double min_cpu = 100.0;
  for (const ModeResult& r : results)
    if (r.step.sum > 0) min_cpu = std::min(min_cpu, 100.0 * r.cpu_ms / (r.step.sum * nthreads));
  if (nthreads > 1 && min_cpu < 90.0 && !std::getenv("OMP_WAIT_POLICY"))
    std::printf("\nnote: cpu below 90%%: other processes had the cores while OpenMP threads "
                "spin-waited at the kernels' barriers. On a shared machine run with "
                "OMP_WAIT_POLICY=passive (or fewer --threads).\n");

  const ModeResult* ung = nullptr;
  const ModeResult* two = nullptr;
  const ModeResult* str = nullptr;
  for (const ModeResult& r : results) {
    if (r.name == "ungated") ung = &r;
    if (r.name == "two-pass") two = &r;
    if (r.name == "streaming") str = &r;
  }
  std::printf("\ngating cost (from mean / from min times):\n");
  if (ung && two) {
    std::printf("  two-pass / ungated total                     %.3f / %.3f\n",
                two->total.mean() / ung->total.mean(), two->total.best() / ung->total.best());
    std::printf("  (two-pass - ungated) / ungated decoder time  %.3f / %.3f  (about 1 if the "
                "probe costs one decoder pass)\n",
                (two->total.mean() - ung->total.mean()) / ung->dec.mean(),
                (two->total.best() - ung->total.best()) / ung->dec.best());
    std::printf("  two-pass probe / two-pass decoder time       %.3f / %.3f\n",
                two->probe.mean() / two->dec.mean(), two->probe.best() / two->dec.best());
  }
  if (ung && str)
    std::printf("  streaming / ungated total                    %.3f / %.3f\n",
                str->total.mean() / ung->total.mean(), str->total.best() / ung->total.best());
  if (!(ung && (two || str))) std::printf("  (needs ungated and a gated mode)\n");
  std::printf("load average at end: %s\n", load_average().c_str());
  return 0;
}
