// mut3r_convert IN.pth OUT.gguf [--type f32]: CUT3R checkpoint to GGUF.
// Exit codes: 0 ok, 1 conversion error, 2 usage error.
#include <cstdio>
#include <cstring>
#include <string>

#include "convert.h"

namespace {

void usage(std::FILE* f) {
  std::fprintf(f,
               "usage: mut3r_convert IN.pth OUT.gguf [--type f32]\n"
               "\n"
               "Converts a CUT3R checkpoint (torch.save zip) to a GGUF file for the mut3r engine.\n"
               "Only the tensors image-only streaming needs are written; the ray-map encoder,\n"
               "the masked tokens and the DPT aliases are checked and skipped.\n"
               "\n"
               "  --type f32   weight type (default f32; f16 and q8_0 are not supported yet)\n"
               "  -h, --help   this text\n"
               "\n"
               "Exit status: 0 success, 1 conversion error, 2 usage error.\n");
}

}  // namespace

int main(int argc, char** argv) {
  std::string in, out;
  mut3r::ConvertOptions opt;
  for (int i = 1; i < argc; ++i) {
    const char* a = argv[i];
    if (!std::strcmp(a, "-h") || !std::strcmp(a, "--help")) {
      usage(stdout);
      return 0;
    }
    if (!std::strcmp(a, "--type") || !std::strncmp(a, "--type=", 7)) {
      const char* v = a[6] == '=' ? a + 7 : (i + 1 < argc ? argv[++i] : nullptr);
      if (!v) {
        std::fprintf(stderr, "mut3r_convert: --type needs a value\n");
        usage(stderr);
        return 2;
      }
      if (!std::strcmp(v, "f32")) {
        opt.type = mut3r::GgmlType::f32;
      } else if (!std::strcmp(v, "f16")) {
        opt.type = mut3r::GgmlType::f16;  // refused by the converter: "not supported yet"
      } else if (!std::strcmp(v, "q8_0")) {
        opt.type = mut3r::GgmlType::q8_0;
      } else {
        std::fprintf(stderr, "mut3r_convert: unknown --type '%s' (expected f32)\n", v);
        usage(stderr);
        return 2;
      }
      continue;
    }
    if (a[0] == '-' && a[1] != '\0') {
      std::fprintf(stderr, "mut3r_convert: unknown option '%s'\n", a);
      usage(stderr);
      return 2;
    }
    if (in.empty())
      in = a;
    else if (out.empty())
      out = a;
    else {
      std::fprintf(stderr, "mut3r_convert: too many arguments\n");
      usage(stderr);
      return 2;
    }
  }
  if (in.empty() || out.empty()) {
    usage(stderr);
    return 2;
  }
  std::string err, log;
  const mut3r::Status s = mut3r::convert_checkpoint(in, out, opt, &err, &log);
  std::fputs(log.c_str(), stdout);
  if (s != mut3r::Status::ok) {
    std::fprintf(stderr, "mut3r_convert: %s: %s\n", mut3r::status_name(s), err.c_str());
    return 1;
  }
  return 0;
}
