// mut3r_convert IN.pth OUT.gguf [--type f32|f16|q8_0] [--keep PATTERNS]: CUT3R checkpoint
// to GGUF.
// mut3r_convert --random PRESET OUT.gguf [--seed S] [--type ...] [--keep ...]: a seeded random
// model of a released (or reduced) architecture, for benchmarks and tests.
// Exit codes: 0 ok, 1 conversion error, 2 usage error.
#include <algorithm>
#include <cerrno>
#include <cstdint>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <string>
#include <vector>

#include "convert.h"

namespace {

void usage(std::FILE* f) {
  std::string presets, keep;
  for (const std::string& p : mut3r::random_model_presets()) presets += "                   " + p + "\n";
  for (const std::string& p : mut3r::default_keep_patterns()) keep += (keep.empty() ? "" : ",") + p;
  std::fprintf(f,
               "usage: mut3r_convert IN.pth OUT.gguf [--type f32|f16|q8_0] [--keep PATTERNS]\n"
               "       mut3r_convert --random PRESET OUT.gguf [--seed S] [--type ...] [--keep ...]\n"
               "\n"
               "Converts a CUT3R checkpoint (torch.save zip) to a GGUF file for the mut3r engine.\n"
               "Only the tensors image-only streaming needs are written; the ray-map encoder,\n"
               "the masked tokens and the DPT aliases are checked and skipped.\n"
               "\n"
               "With --random, writes a model of the preset's architecture with weights drawn\n"
               "deterministically from the seed (same preset and seed: identical file), scaled\n"
               "like a trained network's. For benchmarks and tests; its outputs mean nothing.\n"
               "\n"
               "  --random PRESET  one of:\n"
               "%s"
               "  --seed S         random seed, a decimal 64-bit unsigned integer (default 0)\n"
               "  --type T         storage of the weight matrices: f32 (default), f16, or q8_0\n"
               "                   (GGUF blocks of 32 int8 values with an fp16 scale). Norms,\n"
               "                   biases, tokens and positional data stay f32; q8_0 matrices\n"
               "                   whose rows are not a multiple of 32, f16. Convolutions: q8_0\n"
               "                   (tap-major) with q8_0 when their input channels are a\n"
               "                   multiple of 32 (not a 1x1 with fewer than 6 outputs), else f32.\n"
               "  --keep PATTERNS  comma-separated globs of GGUF tensor names kept one step more\n"
               "                   precise (q8_0 -> f16, f16 -> f32; convolutions f32), or at\n"
               "                   the type a pattern names (GLOB=f32 or GLOB=f16). Replaces\n"
               "                   the default list:\n"
               "                   %s\n"
               "                   --keep none keeps nothing back. May be repeated.\n"
               "  -h, --help       this text\n"
               "  --version        the version\n"
               "\n"
               "Exit status: 0 success, 1 conversion error, 2 usage error.\n",
               presets.c_str(), keep.c_str());
}

int usage_error(const std::string& msg) {
  if (!msg.empty()) std::fprintf(stderr, "mut3r_convert: %s\n", msg.c_str());
  usage(stderr);
  return 2;
}

// A decimal uint64 with nothing else around it.
bool parse_u64(const char* s, uint64_t* v) {
  if (!s || !*s) return false;
  for (const char* p = s; *p; ++p)
    if (*p < '0' || *p > '9') return false;
  errno = 0;
  char* end = nullptr;
  const unsigned long long x = std::strtoull(s, &end, 10);
  if (errno == ERANGE || !end || *end) return false;
  *v = uint64_t(x);
  return true;
}

}  // namespace

int main(int argc, char** argv) {
  std::vector<std::string> pos;
  mut3r::ConvertOptions opt;
  bool random = false, have_seed = false;
  std::string preset;
  uint64_t seed = 0;
  for (int i = 1; i < argc; ++i) {
    const char* a = argv[i];
    if (!std::strcmp(a, "-h") || !std::strcmp(a, "--help")) {
      usage(stdout);
      return 0;
    }
    if (!std::strcmp(a, "--version")) {
      std::printf("mut3r_convert %s\n", mut3r::version());
      return 0;
    }
    // --opt VALUE or --opt=VALUE.
    auto value = [&](const char* name, const char** v) {
      const size_t n = std::strlen(name);
      if (std::strncmp(a, name, n) != 0) return false;
      if (a[n] == '=')
        *v = a + n + 1;
      else if (a[n] == '\0')
        *v = i + 1 < argc ? argv[++i] : nullptr;
      else
        return false;
      return true;
    };
    const char* v = nullptr;
    if (value("--type", &v)) {
      if (!v) return usage_error("--type needs a value");
      if (!std::strcmp(v, "f32")) {
        opt.type = mut3r::GgmlType::f32;
      } else if (!std::strcmp(v, "f16")) {
        opt.type = mut3r::GgmlType::f16;
      } else if (!std::strcmp(v, "q8_0")) {
        opt.type = mut3r::GgmlType::q8_0;
      } else {
        return usage_error(std::string("unknown --type '") + v + "' (expected f32, f16 or q8_0)");
      }
      continue;
    }
    if (value("--keep", &v)) {
      if (!v) return usage_error("--keep needs a value (a comma-separated list, or none)");
      opt.keep_given = true;
      if (!std::strcmp(v, "none")) continue;
      std::string list = v;
      size_t start = 0;
      while (start <= list.size()) {
        const size_t comma = std::min(list.find(',', start), list.size());
        opt.keep.push_back(list.substr(start, comma - start));
        start = comma + 1;
      }
      std::string e;
      if (mut3r::check_keep_patterns(opt.keep, &e) != mut3r::Status::ok)
        return usage_error("--keep: " + e);
      continue;
    }
    if (value("--random", &v)) {
      if (!v) return usage_error("--random needs a preset name");
      if (random) return usage_error("--random given twice");
      random = true;
      preset = v;
      continue;
    }
    if (value("--seed", &v)) {
      if (!v) return usage_error("--seed needs a value");
      if (!parse_u64(v, &seed))
        return usage_error(std::string("bad --seed '") + v +
                           "' (expected a decimal 64-bit unsigned integer)");
      have_seed = true;
      continue;
    }
    if (a[0] == '-' && a[1] != '\0') return usage_error(std::string("unknown option '") + a + "'");
    pos.push_back(a);
  }

  std::string err, log;
  mut3r::Status s;
  if (random) {
    if (pos.size() != 1)
      return usage_error(pos.empty() ? "--random needs an output file" : "too many arguments");
    bool known = false;
    for (const std::string& p : mut3r::random_model_presets()) known = known || p == preset;
    if (!known) return usage_error("unknown preset '" + preset + "'");
    s = mut3r::write_random_model(preset, pos[0], seed, opt, &err, &log);
  } else {
    if (have_seed) return usage_error("--seed is only valid with --random");
    if (pos.size() > 2) return usage_error("too many arguments");
    if (pos.size() < 2) return usage_error("");
    s = mut3r::convert_checkpoint(pos[0], pos[1], opt, &err, &log);
  }
  std::fputs(log.c_str(), stdout);
  if (s != mut3r::Status::ok) {
    std::fprintf(stderr, "mut3r_convert: %s: %s\n", mut3r::status_name(s), err.c_str());
    return 1;
  }
  return 0;
}
