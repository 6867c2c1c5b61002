// ModelConfig: derivation from a checkpoint, validation, and the expected tensor table.
//
// Dimensions come from tensor shapes. Head counts (which shapes cannot reveal) and a few modes
// come from the constructor string stored in the checkpoint, e.g.
//   ARCroco3DStereo(ARCroco3DStereoConfig(state_size=768, ..., dec_num_heads=12))
// with CUT3R's defaults for absent arguments: enc_num_heads 12 and dec_num_heads 16 (CrocoConfig),
// state_dec_num_heads 16, local_mem_size 256, state_size 324, state_pe '2d', pos_embed 'cosine'
// (refused: RoPE only), output_mode 'pts3d' (refused: 'pts3d+pose' only), rgb_head / pose_head
// False (refused). The pose retriever (LocalMemory) and the head's final_transform blocks use
// dec_num_heads; the retriever has 2 read and 2 write blocks with mlp ratio 4.
#include "mut3r/model_config.h"
#include "error_text.h"

#include <algorithm>
#include <cctype>
#include <cmath>
#include <cstdlib>
#include <cstring>
#include <map>
#include <set>

namespace mut3r {

namespace {

// Bounds that keep a corrupt config from asking the engine for absurd allocations.
constexpr int64_t kMaxWidth = 1 << 16;
constexpr int64_t kMaxDepth = 1024;
constexpr int64_t kMaxTokens = 1 << 20;

bool fail(std::string* err, const std::string& msg) {
  if (err) *err = msg;
  return false;
}

// ---------------------------------------------------------------------------------------------
// A Python literal / call expression, as far as constructor strings need it.

struct PyLit {
  enum Kind { none, boolean, number, str, tuple, list, ident, call } kind = none;
  bool b = false;
  double num = 0;
  bool is_int = false;
  int64_t ival = 0;
  std::string s;                                      // str value, identifier, or callee name
  std::vector<PyLit> items;                           // tuple/list items, positional call arguments
  std::vector<std::pair<std::string, PyLit>> kwargs;  // call keyword arguments
};

class PyParser {
 public:
  explicit PyParser(const std::string& src) : s_(src) {}

  bool parse(PyLit* out, std::string* err) {
    if (!value(out, 0)) return fail(err, "cannot parse the constructor string: " + err_);
    ws();
    if (pos_ != s_.size())
      return fail(err, "cannot parse the constructor string: trailing text at offset " +
                           std::to_string(pos_));
    return true;
  }

 private:
  void ws() {
    while (pos_ < s_.size() &&
           (s_[pos_] == ' ' || s_[pos_] == '\t' || s_[pos_] == '\n' || s_[pos_] == '\r'))
      ++pos_;
  }
  bool bad(const std::string& m) {
    if (err_.empty()) err_ = m + " at offset " + std::to_string(pos_);
    return false;
  }
  static bool ident_start(char c) {
    return (c >= 'a' && c <= 'z') || (c >= 'A' && c <= 'Z') || c == '_';
  }
  static bool ident_char(char c) { return ident_start(c) || (c >= '0' && c <= '9') || c == '.'; }

  bool value(PyLit* v, int depth) {
    if (depth > 32) return bad("expression nested too deeply");
    ws();
    if (pos_ >= s_.size()) return bad("unexpected end");
    const char c = s_[pos_];
    if (c == '\'' || c == '"') return string(v);
    if (c == '(' || c == '[') return sequence(v, depth);
    if (c == '-' || c == '+' || (c >= '0' && c <= '9') || c == '.') return number(v, depth);
    if (ident_start(c)) {
      const size_t b = pos_;
      while (pos_ < s_.size() && ident_char(s_[pos_])) ++pos_;
      const std::string id = s_.substr(b, pos_ - b);
      ws();
      if (pos_ < s_.size() && s_[pos_] == '(') return call(id, v, depth);
      if (id == "True" || id == "False") {
        v->kind = PyLit::boolean;
        v->b = id == "True";
      } else if (id == "None") {
        v->kind = PyLit::none;
      } else if (id == "inf" || id == "nan") {
        v->kind = PyLit::number;
        v->num = id == "inf" ? HUGE_VAL : std::nan("");
      } else {
        v->kind = PyLit::ident;
        v->s = id;
      }
      return true;
    }
    return bad(std::string("unexpected character '") + c + "'");
  }

  bool string(PyLit* v) {
    const char q = s_[pos_++];
    v->kind = PyLit::str;
    while (pos_ < s_.size() && s_[pos_] != q) {
      char c = s_[pos_++];
      if (c == '\\' && pos_ < s_.size()) {
        c = s_[pos_++];
        if (c == 'n')
          c = '\n';
        else if (c == 't')
          c = '\t';
      }
      v->s += c;
    }
    if (pos_ >= s_.size()) return bad("unterminated string");
    ++pos_;
    return true;
  }

  bool number(PyLit* v, int depth) {
    bool neg = false;
    while (pos_ < s_.size() && (s_[pos_] == '-' || s_[pos_] == '+')) {
      if (s_[pos_] == '-') neg = !neg;
      ++pos_;
      ws();
    }
    if (pos_ < s_.size() && ident_start(s_[pos_])) {
      if (!value(v, depth + 1)) return false;
      if (v->kind != PyLit::number) return bad("sign before a non-number");
      if (neg) v->num = -v->num, v->ival = -v->ival;
      return true;
    }
    const size_t b = pos_;
    bool is_int = true;
    while (pos_ < s_.size()) {
      const char c = s_[pos_];
      if (c >= '0' && c <= '9') {
        ++pos_;
      } else if (c == '.' || c == 'e' || c == 'E' ||
                 ((c == '-' || c == '+') && (s_[pos_ - 1] == 'e' || s_[pos_ - 1] == 'E'))) {
        is_int = false;
        ++pos_;
      } else {
        break;
      }
    }
    if (pos_ == b) return bad("expected a number");
    const std::string t = s_.substr(b, pos_ - b);
    char* end = nullptr;
    v->kind = PyLit::number;
    v->num = std::strtod(t.c_str(), &end);
    if (!end || *end) return bad("bad number '" + t + "'");
    v->is_int = is_int && t.size() <= 15;
    if (v->is_int) v->ival = std::strtoll(t.c_str(), nullptr, 10);
    if (neg) v->num = -v->num, v->ival = -v->ival;
    return true;
  }

  bool sequence(PyLit* v, int depth) {
    const char open = s_[pos_++];
    const char close = open == '(' ? ')' : ']';
    v->kind = open == '(' ? PyLit::tuple : PyLit::list;
    bool comma = false;
    for (;;) {
      ws();
      if (pos_ >= s_.size()) return bad("unterminated tuple or list");
      if (s_[pos_] == close) {
        ++pos_;
        break;
      }
      PyLit item;
      if (!value(&item, depth + 1)) return false;
      v->items.push_back(std::move(item));
      ws();
      if (pos_ < s_.size() && s_[pos_] == ',') {
        ++pos_;
        comma = true;
      } else if (pos_ < s_.size() && s_[pos_] != close) {
        return bad("expected ',' or closing bracket");
      }
    }
    // "(x)" is just x in Python.
    if (open == '(' && v->items.size() == 1 && !comma) {
      PyLit inner = std::move(v->items[0]);
      *v = std::move(inner);
    }
    return true;
  }

  bool call(const std::string& callee, PyLit* v, int depth) {
    ++pos_;  // '('
    v->kind = PyLit::call;
    v->s = callee;
    for (;;) {
      ws();
      if (pos_ >= s_.size()) return bad("unterminated call");
      if (s_[pos_] == ')') {
        ++pos_;
        break;
      }
      // keyword argument?
      size_t save = pos_;
      std::string key;
      if (ident_start(s_[pos_])) {
        while (pos_ < s_.size() && ident_char(s_[pos_])) ++pos_;
        key = s_.substr(save, pos_ - save);
        ws();
        if (pos_ < s_.size() && s_[pos_] == '=' && (pos_ + 1 >= s_.size() || s_[pos_ + 1] != '=')) {
          ++pos_;
        } else {
          key.clear();
          pos_ = save;
        }
      }
      PyLit arg;
      if (!value(&arg, depth + 1)) return false;
      if (!key.empty()) {
        for (const auto& kw : v->kwargs)
          if (kw.first == key) return bad("keyword argument '" + key + "' repeated");
        v->kwargs.emplace_back(key, std::move(arg));
      } else {
        if (!v->kwargs.empty()) return bad("positional argument after keyword arguments");
        v->items.push_back(std::move(arg));
      }
      ws();
      if (pos_ < s_.size() && s_[pos_] == ',')
        ++pos_;
      else if (pos_ < s_.size() && s_[pos_] != ')')
        return bad("expected ',' or ')'");
    }
    // float('inf') and friends.
    if (callee == "float" && v->items.size() == 1 && v->kwargs.empty()) {
      const PyLit a = v->items[0];
      if (a.kind == PyLit::str) {
        std::string t = a.s;
        for (char& ch : t) ch = char(std::tolower(static_cast<unsigned char>(ch)));
        double x;
        if (t == "inf" || t == "+inf" || t == "infinity")
          x = HUGE_VAL;
        else if (t == "-inf" || t == "-infinity")
          x = -HUGE_VAL;
        else if (t == "nan")
          x = std::nan("");
        else
          x = std::strtod(t.c_str(), nullptr);
        *v = PyLit();
        v->kind = PyLit::number;
        v->num = x;
      } else if (a.kind == PyLit::number) {
        *v = a;
        v->is_int = false;
      }
    }
    return true;
  }

  const std::string& s_;
  size_t pos_ = 0;
  std::string err_;
};

std::string lit_str(const PyLit& v) {
  switch (v.kind) {
    case PyLit::none:
      return "None";
    case PyLit::boolean:
      return v.b ? "True" : "False";
    case PyLit::number:
      if (std::isinf(v.num)) return v.num > 0 ? "inf" : "-inf";
      if (v.is_int) return std::to_string(v.ival);
      return std::to_string(v.num);
    case PyLit::str:
      return "'" + v.s + "'";
    case PyLit::ident:
      return v.s;
    case PyLit::tuple:
    case PyLit::list: {
      std::string r = v.kind == PyLit::tuple ? "(" : "[";
      for (size_t i = 0; i < v.items.size(); ++i) r += (i ? ", " : "") + lit_str(v.items[i]);
      return r + (v.kind == PyLit::tuple ? ")" : "]");
    }
    case PyLit::call:
      return v.s + "(...)";
  }
  return "?";
}

// The ARCroco3DStereoConfig keyword arguments, checked for known names.
struct CtorArgs {
  std::map<std::string, PyLit> kw;

  const PyLit* get(const std::string& k) const {
    const auto it = kw.find(k);
    return it == kw.end() ? nullptr : &it->second;
  }
  bool int_arg(const std::string& k, int64_t def, int64_t* out, bool* given,
               std::string* err) const {
    const PyLit* v = get(k);
    if (given) *given = v != nullptr;
    if (!v) {
      *out = def;
      return true;
    }
    if (v->kind != PyLit::number || !v->is_int)
      return fail(err, "constructor argument " + k + "=" + lit_str(*v) + " is not an integer");
    *out = v->ival;
    return true;
  }
  bool str_arg(const std::string& k, const std::string& def, std::string* out,
               std::string* err) const {
    const PyLit* v = get(k);
    if (!v) {
      *out = def;
      return true;
    }
    if (v->kind != PyLit::str)
      return fail(err, "constructor argument " + k + "=" + lit_str(*v) + " is not a string");
    *out = v->s;
    return true;
  }
  bool bool_arg(const std::string& k, bool def, bool* out, std::string* err) const {
    const PyLit* v = get(k);
    if (!v) {
      *out = def;
      return true;
    }
    if (v->kind == PyLit::boolean)
      *out = v->b;
    else if (v->kind == PyLit::number && v->is_int)
      *out = v->ival != 0;
    else
      return fail(err, "constructor argument " + k + "=" + lit_str(*v) + " is not a bool");
    return true;
  }
};

bool parse_constructor(const std::string& ctor, CtorArgs* out, std::string* err) {
  if (ctor.empty())
    return fail(err,
                "the checkpoint has no constructor string (args.model): head counts cannot "
                "be derived from tensor shapes");
  PyLit top;
  if (!PyParser(ctor).parse(&top, err)) return false;
  if (top.kind != PyLit::call || top.s != "ARCroco3DStereo" || top.items.size() != 1 ||
      !top.kwargs.empty() || top.items[0].kind != PyLit::call ||
      top.items[0].s != "ARCroco3DStereoConfig" || !top.items[0].items.empty())
    return fail(err,
                "unsupported constructor string (expected "
                "ARCroco3DStereo(ARCroco3DStereoConfig(key=value, ...))): " +
                    ctor);
  static const std::set<std::string> known = {
      // ARCroco3DStereoConfig
      "output_mode", "head_type", "depth_mode", "conf_mode", "pose_mode", "freeze",
      "landscape_only", "patch_embed_cls", "ray_enc_depth", "state_size", "local_mem_size",
      "state_pe", "state_dec_num_heads", "depth_head", "rgb_head", "pose_conf_head", "pose_head",
      // CrocoConfig
      "img_size", "patch_size", "mask_ratio", "enc_embed_dim", "enc_depth", "enc_num_heads",
      "dec_embed_dim", "dec_depth", "dec_num_heads", "mlp_ratio", "norm_im2_in_dec", "pos_embed"};
  for (const auto& kw : top.items[0].kwargs) {
    if (!known.count(kw.first)) return fail(err, "unknown constructor argument '" + kw.first + "'");
    out->kw[kw.first] = kw.second;
  }
  return true;
}

bool check_mode(const CtorArgs& a, const std::string& key, double lo, double hi, std::string* err) {
  const PyLit* v = a.get(key);
  if (!v) return true;  // CUT3R's default is the supported mode
  const std::string want = std::string("('exp', ") + (std::isinf(lo) ? "-inf" : "1") + ", inf)";
  if (v->kind != PyLit::tuple || v->items.size() != 3 || v->items[0].kind != PyLit::str ||
      v->items[0].s != "exp" || v->items[1].kind != PyLit::number ||
      v->items[2].kind != PyLit::number || v->items[1].num != lo || v->items[2].num != hi)
    return fail(err, "unsupported " + key + "=" + lit_str(*v) + " (only " + want +
                         ", as released, is implemented)");
  return true;
}

// ---------------------------------------------------------------------------------------------
// Shape probing.

class Probe {
 public:
  Probe(const ShapeLookup& f, std::string* err) : f_(f), err_(err) {}

  // Fetches a tensor of the given rank; false (with a message) if absent or of another rank.
  bool get(const std::string& name, size_t rank, std::vector<int64_t>* s) {
    if (!f_(name, s)) return fail(err_, "missing tensor '" + name + "'");
    if (s->size() != rank)
      return fail(err_, "tensor '" + name + "' has shape " + shape_str(*s) + ", expected rank " +
                            std::to_string(rank));
    for (int64_t d : *s)
      if (d <= 0 || d > kMaxTokens * kMaxWidth)
        return fail(err_, "tensor '" + name + "' has an invalid shape " + shape_str(*s));
    return true;
  }
  bool has(const std::string& name) {
    std::vector<int64_t> s;
    return f_(name, &s);
  }
  // Number of consecutive blocks "<prefix>.<i>.<probe>" starting at 0.
  int count(const std::string& prefix, const std::string& probe) {
    int n = 0;
    while (n <= kMaxDepth && has(prefix + "." + std::to_string(n) + "." + probe)) ++n;
    return n;
  }

 private:
  const ShapeLookup& f_;
  std::string* err_;
};

int state_width(int s) {
  int w = int(std::floor(std::sqrt(double(s))));
  while ((int64_t(w) + 1) * (w + 1) <= s) ++w;  // guard against sqrt rounding
  while (int64_t(w) * w > s) --w;
  return w % 2 == 1 ? w + 1 : w;
}

// ---------------------------------------------------------------------------------------------
// Tensor tables.

using Shape = std::vector<int64_t>;

void add(std::vector<TensorSpec>* v, const std::string& name, Shape shape,
         TensorUse use = TensorUse::param) {
  v->push_back(TensorSpec{name, std::move(shape), use});
}

void lin(std::vector<TensorSpec>* v, const std::string& p, int64_t out, int64_t in) {
  add(v, p + ".weight", {out, in}, TensorUse::linear);
  add(v, p + ".bias", {out});
}
void norm(std::vector<TensorSpec>* v, const std::string& p, int64_t c) {
  add(v, p + ".weight", {c});
  add(v, p + ".bias", {c});
}
void conv(std::vector<TensorSpec>* v, const std::string& p, int64_t out, int64_t in, int64_t k,
          bool bias = true) {
  add(v, p + ".weight", {out, in, k, k}, TensorUse::conv);
  if (bias) add(v, p + ".bias", {out});
}
// ConvTranspose2d: weight [in, out, k, k], read as plain f32 by its kernel.
void conv_transpose(std::vector<TensorSpec>* v, const std::string& p, int64_t in, int64_t out,
                    int64_t k) {
  add(v, p + ".weight", {in, out, k, k});
  add(v, p + ".bias", {out});
}

// croco Block: norm1, attn.qkv, attn.proj, norm2, mlp.fc1, mlp.fc2.
void enc_block(std::vector<TensorSpec>* v, const std::string& p, int64_t c, int64_t hidden) {
  norm(v, p + ".norm1", c);
  lin(v, p + ".attn.qkv", 3 * c, c);
  lin(v, p + ".attn.proj", c, c);
  norm(v, p + ".norm2", c);
  lin(v, p + ".mlp.fc1", hidden, c);
  lin(v, p + ".mlp.fc2", c, hidden);
}

// dust3r DecoderBlock (norm_mem=True), in state_dict order.
void dec_block(std::vector<TensorSpec>* v, const std::string& p, int64_t c, int64_t hidden) {
  norm(v, p + ".norm1", c);
  lin(v, p + ".attn.qkv", 3 * c, c);
  lin(v, p + ".attn.proj", c, c);
  lin(v, p + ".cross_attn.projq", c, c);
  lin(v, p + ".cross_attn.projk", c, c);
  lin(v, p + ".cross_attn.projv", c, c);
  lin(v, p + ".cross_attn.proj", c, c);
  norm(v, p + ".norm2", c);
  norm(v, p + ".norm3", c);
  lin(v, p + ".mlp.fc1", hidden, c);
  lin(v, p + ".mlp.fc2", c, hidden);
  norm(v, p + ".norm_y", c);
}

// ConditionModulationBlock: ModLN norm1, attn, ModLN norm2, mlp.
void cm_block(std::vector<TensorSpec>* v, const std::string& p, int64_t c, int64_t hidden) {
  norm(v, p + ".norm1.norm", c);
  lin(v, p + ".norm1.mlp.1", 2 * c, c);
  lin(v, p + ".attn.qkv", 3 * c, c);
  lin(v, p + ".attn.proj", c, c);
  norm(v, p + ".norm2.norm", c);
  lin(v, p + ".norm2.mlp.1", 2 * c, c);
  lin(v, p + ".mlp.fc1", hidden, c);
  lin(v, p + ".mlp.fc2", c, hidden);
}

// One DPT adapter (DPTOutputAdapter_fix), in state_dict order: the tensors inference uses, or
// (only_unused) the ones it skips: the layer_rn aliases and refinenet4.resConfUnit1.
void dpt_adapter(std::vector<TensorSpec>* v, const std::string& p, const ModelConfig& c,
                 int64_t out_ch, bool only_unused) {
  const int64_t f = c.dpt_feature_dim;
  const int64_t L[4] = {c.dpt_layer_dims[0], c.dpt_layer_dims[1], c.dpt_layer_dims[2],
                        c.dpt_layer_dims[3]};
  if (!only_unused)
    for (int i = 0; i < 4; ++i)
      conv(v, p + ".scratch.layer" + std::to_string(i + 1) + "_rn", f, L[i], 3, false);
  if (only_unused)
    for (int i = 0; i < 4; ++i)
      conv(v, p + ".scratch.layer_rn." + std::to_string(i), f, L[i], 3, false);
  for (int r = 1; r <= 4; ++r) {
    const std::string q = p + ".scratch.refinenet" + std::to_string(r);
    if (!only_unused) conv(v, q + ".out_conv", f, f, 1);
    for (int u = 1; u <= 2; ++u) {
      const bool unused = r == 4 && u == 1;
      if (unused != only_unused) continue;
      const std::string rc = q + ".resConfUnit" + std::to_string(u);
      conv(v, rc + ".conv1", f, f, 3);
      conv(v, rc + ".conv2", f, f, 3);
    }
  }
  if (only_unused) return;
  conv(v, p + ".head.0", f / 2, f, 3);
  conv(v, p + ".head.2", c.dpt_last_dim, f / 2, 3);
  conv(v, p + ".head.4", out_ch, c.dpt_last_dim, 1);
  const int64_t tok[4] = {c.enc_dim, c.dec_dim, c.dec_dim, c.dec_dim};
  conv(v, p + ".act_postprocess.0.0", L[0], tok[0], 1);
  conv_transpose(v, p + ".act_postprocess.0.1", L[0], L[0], 4);
  conv(v, p + ".act_postprocess.1.0", L[1], tok[1], 1);
  conv_transpose(v, p + ".act_postprocess.1.1", L[1], L[1], 2);
  conv(v, p + ".act_postprocess.2.0", L[2], tok[2], 1);
  conv(v, p + ".act_postprocess.3.0", L[3], tok[3], 1);
  conv(v, p + ".act_postprocess.3.1", L[3], L[3], 3);
}

bool starts_with(const std::string& s, const char* p) {
  return s.compare(0, std::strlen(p), p) == 0;
}

}  // namespace

// ---------------------------------------------------------------------------------------------

std::string gguf_name_from_torch(const std::string& torch_name) {
  std::string n = torch_name;
  if (starts_with(n, "module.")) n = n.substr(7);
  if (starts_with(n, "patch_embed_ray_map.") || starts_with(n, "enc_blocks_ray_map.") ||
      starts_with(n, "enc_norm_ray_map.") || n == "masked_img_token" || n == "masked_ray_map_token")
    return "";
  if (n.find(".scratch.layer_rn.") != std::string::npos) return "";
  if (n.find(".scratch.refinenet4.resConfUnit1.") != std::string::npos) return "";
  if (starts_with(n, "downstream_head.")) return "head." + n.substr(16);
  return n;
}

std::string torch_name_from_gguf(const std::string& gguf_name) {
  if (starts_with(gguf_name, "head.")) return "downstream_head." + gguf_name.substr(5);
  return gguf_name;
}

bool validate_config(const ModelConfig& c, std::string* err) {
  auto pos = [&](const char* what, int64_t v, int64_t hi) {
    if (v <= 0 || v > hi)
      return fail(err, std::string("config: ") + what + " = " + std::to_string(v) +
                           " is out of range (1.." + std::to_string(hi) + ")");
    return true;
  };
  if (!pos("patch_size", c.patch_size, 256) || !pos("enc_embed_dim", c.enc_dim, kMaxWidth) ||
      !pos("enc_depth", c.enc_depth, kMaxDepth) || !pos("enc_num_heads", c.enc_heads, kMaxWidth) ||
      !pos("dec_embed_dim", c.dec_dim, kMaxWidth) || !pos("dec_depth", c.dec_depth, kMaxDepth) ||
      !pos("dec_num_heads", c.dec_heads, kMaxWidth) ||
      !pos("state_dec_num_heads", c.state_heads, kMaxWidth) ||
      !pos("state_size", c.state_size, kMaxTokens) ||
      !pos("state_pos_width", c.state_pos_width, kMaxTokens) ||
      !pos("local_mem_size", c.mem_size, kMaxTokens) || !pos("mem_dim", c.mem_dim, 2 * kMaxWidth) ||
      !pos("mem_num_heads", c.mem_heads, kMaxWidth) || !pos("mem_depth", c.mem_depth, kMaxDepth) ||
      !pos("mlp_ratio", c.mlp_ratio, 64) ||
      !pos("final_transform_blocks", c.final_transform_blocks, kMaxDepth) ||
      !pos("final_transform_num_heads", c.final_transform_heads, kMaxWidth) ||
      !pos("pose_mlp_hidden", c.pose_mlp_hidden, 16 * kMaxWidth) ||
      !pos("train_size", c.train_size, 1 << 16))
    return false;
  if (!(c.rope_base > 0) || !std::isfinite(c.rope_base) || !(c.rope_f0 > 0) ||
      !std::isfinite(c.rope_f0))
    return fail(err, "config: RoPE base and F0 must be positive");
  if (!(c.ln_eps > 0) || !(c.ln_eps < 1)) return fail(err, "config: bad layer_norm_eps");
  struct H {
    const char* what;
    int dim, heads;
    bool rope;
  } hs[] = {{"encoder", c.enc_dim, c.enc_heads, true},
            {"decoder", c.dec_dim, c.dec_heads, true},
            {"state decoder", c.dec_dim, c.state_heads, true},
            {"final_transform", c.dec_dim, c.final_transform_heads, true},
            {"pose retriever", c.mem_dim, c.mem_heads, false}};
  for (const H& h : hs) {
    if (h.dim % h.heads)
      return fail(err, std::string("config: ") + h.what + " width " + std::to_string(h.dim) +
                           " is not divisible by its " + std::to_string(h.heads) + " heads");
    if (h.rope && (h.dim / h.heads) % 4)
      return fail(err, std::string("config: ") + h.what + " head width " +
                           std::to_string(h.dim / h.heads) + " (" + std::to_string(h.dim) + "/" +
                           std::to_string(h.heads) + ") is not divisible by 4, as 2-D RoPE needs");
  }
  if (c.state_pos_width != state_width(c.state_size))
    return fail(err, "config: state_pos_width " + std::to_string(c.state_pos_width) +
                         " does not match state_size " + std::to_string(c.state_size) +
                         " (expected " + std::to_string(state_width(c.state_size)) + ")");
  if (c.mem_dim != 2 * c.dec_dim)
    return fail(err, "config: mem_dim " + std::to_string(c.mem_dim) + " is not 2 * dec_embed_dim");
  if (c.train_size % c.patch_size)
    return fail(err, "config: train_size " + std::to_string(c.train_size) +
                         " is not a multiple of the patch size");
  if (c.head_type == HeadType::linear) {
    if (!pos("linear_hidden", c.linear_hidden, 16 * kMaxWidth)) return false;
  } else if (c.head_type == HeadType::dpt) {
    if (!pos("dpt.feature_dim", c.dpt_feature_dim, kMaxWidth) ||
        !pos("dpt.last_dim", c.dpt_last_dim, kMaxWidth))
      return false;
    if (c.dpt_feature_dim < 2) return fail(err, "config: dpt.feature_dim must be at least 2");
    for (int i = 0; i < 4; ++i)
      if (!pos("dpt.layer_dims", c.dpt_layer_dims[i], kMaxWidth)) return false;
  } else {
    return fail(err, "config: unknown head type");
  }
  return true;
}

bool derive_config(const ShapeLookup& shapes, const std::string& constructor, ModelConfig* out,
                   std::string* err) {
  CtorArgs a;
  if (!parse_constructor(constructor, &a, err)) return false;
  ModelConfig c;
  c.constructor = constructor;

  // --- modes and flags ---
  std::string s;
  if (!a.str_arg("output_mode", "pts3d", &s, err)) return false;
  if (s != "pts3d+pose")
    return fail(err, "unsupported output_mode='" + s + "' (only 'pts3d+pose' is implemented)");
  if (!a.str_arg("head_type", "linear", &s, err)) return false;
  if (s == "linear")
    c.head_type = HeadType::linear;
  else if (s == "dpt")
    c.head_type = HeadType::dpt;
  else
    return fail(err, "unsupported head_type='" + s + "' (expected 'linear' or 'dpt')");
  if (!check_mode(a, "depth_mode", -HUGE_VAL, HUGE_VAL, err) ||
      !check_mode(a, "conf_mode", 1, HUGE_VAL, err) ||
      !check_mode(a, "pose_mode", -HUGE_VAL, HUGE_VAL, err))
    return false;
  if (!a.str_arg("state_pe", "2d", &s, err)) return false;
  if (s != "2d") return fail(err, "unsupported state_pe='" + s + "' (only '2d' is implemented)");
  bool flag;
  if (!a.bool_arg("rgb_head", false, &flag, err)) return false;
  if (!flag) return fail(err, "unsupported constructor: rgb_head must be True");
  if (!a.bool_arg("pose_head", false, &flag, err)) return false;
  if (!flag) return fail(err, "unsupported constructor: pose_head must be True");
  if (!a.bool_arg("norm_im2_in_dec", true, &flag, err)) return false;
  if (!flag) return fail(err, "unsupported constructor: norm_im2_in_dec must be True");
  if (!a.str_arg("patch_embed_cls", "PatchEmbedDust3R", &s, err)) return false;
  if (s != "PatchEmbedDust3R" && s != "ManyAR_PatchEmbed")
    return fail(err, "unsupported patch_embed_cls='" + s + "'");
  if (!a.str_arg("pos_embed", "cosine", &s, err)) return false;
  {
    char* end = nullptr;
    const double base = starts_with(s, "RoPE") ? std::strtod(s.c_str() + 4, &end) : 0.0;
    if (!starts_with(s, "RoPE") || s.size() == 4 || !end || *end || !(base > 0) ||
        !std::isfinite(base))
      return fail(err, "unsupported pos_embed='" + s + "' (only 'RoPE<base>' is implemented)");
    c.rope_base = float(base);
    c.rope_f0 = 1.0f;
  }
  std::vector<int64_t> img_size;
  {
    const PyLit* v = a.get("img_size");
    if (!v) {
      c.train_size = 224;
    } else if (v->kind == PyLit::number && v->is_int) {
      c.train_size = int(v->ival);
    } else if ((v->kind == PyLit::tuple || v->kind == PyLit::list) && !v->items.empty() &&
               v->items[0].kind == PyLit::number && v->items[0].is_int) {
      c.train_size = int(v->items[0].ival);
      for (const PyLit& it : v->items) {
        if (it.kind != PyLit::number || !it.is_int || it.ival <= 0 || it.ival > (1 << 16))
          return fail(err, "constructor argument img_size=" + lit_str(*v) + " is not valid");
        img_size.push_back(it.ival);
      }
    } else {
      return fail(err, "constructor argument img_size=" + lit_str(*v) + " is not valid");
    }
    if (v && v->kind == PyLit::number && (v->ival <= 0 || v->ival > (1 << 16)))
      return fail(err, "constructor argument img_size=" + lit_str(*v) + " is out of range");
    if (c.train_size <= 0 || c.train_size > (1 << 16))
      return fail(err, "constructor argument img_size is out of range");
  }
  int64_t enc_heads, dec_heads, state_heads;
  if (!a.int_arg("enc_num_heads", 12, &enc_heads, nullptr, err) ||
      !a.int_arg("dec_num_heads", 16, &dec_heads, nullptr, err) ||
      !a.int_arg("state_dec_num_heads", 16, &state_heads, nullptr, err))
    return false;
  for (const auto& h :
       {std::make_pair("enc_num_heads", enc_heads), std::make_pair("dec_num_heads", dec_heads),
        std::make_pair("state_dec_num_heads", state_heads)})
    if (h.second <= 0 || h.second > kMaxWidth)
      return fail(err, std::string("constructor argument ") + h.first + "=" +
                           std::to_string(h.second) + " is out of range");
  c.enc_heads = int(enc_heads);
  c.dec_heads = int(dec_heads);
  c.state_heads = int(state_heads);
  c.mem_heads = int(dec_heads);  // LocalMemory(num_heads=dec_num_heads)
  c.final_transform_heads =
      int(dec_heads);  // ConditionModulationBlock(dec_embed_dim, dec_num_heads)

  // --- shapes ---
  Probe p(shapes, err);
  Shape t;
  if (!p.get("patch_embed.proj.weight", 4, &t)) return false;
  if (t[1] != 3 || t[2] != t[3])
    return fail(err, "tensor 'patch_embed.proj.weight' has shape " + shape_str(t) +
                         ", expected [enc_dim, 3, p, p]");
  c.enc_dim = int(t[0]);
  c.patch_size = int(t[2]);
  for (int64_t v : img_size)
    if (v % c.patch_size)
      return fail(err, "constructor argument img_size has " + std::to_string(v) +
                           ", not a multiple of the patch size " + std::to_string(c.patch_size));
  c.enc_depth = p.count("enc_blocks", "attn.qkv.weight");
  if (c.enc_depth == 0) return fail(err, "missing tensor 'enc_blocks.0.attn.qkv.weight'");
  if (!p.get("enc_blocks.0.mlp.fc1.weight", 2, &t)) return false;
  if (t[0] % c.enc_dim)
    return fail(err, "tensor 'enc_blocks.0.mlp.fc1.weight' " + shape_str(t) +
                         ": hidden width is not a multiple of enc_dim " +
                         std::to_string(c.enc_dim));
  c.mlp_ratio = int(t[0] / c.enc_dim);
  if (!p.get("decoder_embed.weight", 2, &t)) return false;
  if (t[1] != c.enc_dim)
    return fail(err, "tensor 'decoder_embed.weight' has shape " + shape_str(t) +
                         ", expected [dec_dim, " + std::to_string(c.enc_dim) + "]");
  c.dec_dim = int(t[0]);
  c.dec_depth = p.count("dec_blocks", "attn.qkv.weight");
  if (c.dec_depth == 0) return fail(err, "missing tensor 'dec_blocks.0.attn.qkv.weight'");
  const int state_depth = p.count("dec_blocks_state", "attn.qkv.weight");
  if (state_depth != c.dec_depth)
    return fail(
        err, "dec_blocks has " + std::to_string(c.dec_depth) + " blocks but dec_blocks_state has " +
                 std::to_string(state_depth) + " (missing tensor 'dec_blocks_state." +
                 std::to_string(std::min(state_depth, c.dec_depth)) + ".attn.qkv.weight'?)");
  if (!p.get("register_tokens.weight", 2, &t)) return false;
  c.state_size = int(t[0]);
  c.state_pos_width = state_width(c.state_size);
  if (!p.get("pose_retriever.mem", 3, &t)) return false;
  if (t[0] != 1)
    return fail(err, "tensor 'pose_retriever.mem' has shape " + shape_str(t) +
                         ", expected [1, M, 2*dec_dim]");
  c.mem_size = int(t[1]);
  c.mem_dim = int(t[2]);
  c.mem_depth = p.count("pose_retriever.write_blocks", "attn.qkv.weight");
  if (c.mem_depth == 0)
    return fail(err, "missing tensor 'pose_retriever.write_blocks.0.attn.qkv.weight'");
  const int read_depth = p.count("pose_retriever.read_blocks", "attn.qkv.weight");
  if (read_depth != c.mem_depth)
    return fail(err, "pose_retriever has " + std::to_string(c.mem_depth) + " write blocks but " +
                         std::to_string(read_depth) + " read blocks");
  if (!p.get("downstream_head.pose_head.mlp.fc1.weight", 2, &t)) return false;
  c.pose_mlp_hidden = int(t[0]);
  c.final_transform_blocks = p.count("downstream_head.final_transform", "attn.qkv.weight");
  if (c.final_transform_blocks == 0)
    return fail(err, "missing tensor 'downstream_head.final_transform.0.attn.qkv.weight'");

  const bool has_linear = p.has("downstream_head.proj.fc1.weight");
  const bool has_dpt = p.has("downstream_head.dpt_self.scratch.layer1_rn.weight");
  if (c.head_type == HeadType::linear) {
    if (!has_linear)
      return fail(err, std::string("constructor says head_type='linear' but the checkpoint has no "
                                   "tensor 'downstream_head.proj.fc1.weight'") +
                           (has_dpt ? " (it has a DPT head)" : ""));
    if (!p.get("downstream_head.proj.fc1.weight", 2, &t)) return false;
    c.linear_hidden = int(t[0]);
  } else {
    if (!has_dpt)
      return fail(err, std::string("constructor says head_type='dpt' but the checkpoint has no "
                                   "tensor 'downstream_head.dpt_self.scratch.layer1_rn.weight'") +
                           (has_linear ? " (it has a linear head)" : ""));
    if (!p.get("downstream_head.dpt_self.scratch.layer1_rn.weight", 4, &t)) return false;
    c.dpt_feature_dim = int(t[0]);
    for (int i = 0; i < 4; ++i) {
      const std::string n =
          "downstream_head.dpt_self.act_postprocess." + std::to_string(i) + ".0.weight";
      if (!p.get(n, 4, &t)) return false;
      c.dpt_layer_dims[i] = int(t[0]);
    }
    if (!p.get("downstream_head.dpt_self.head.2.weight", 4, &t)) return false;
    c.dpt_last_dim = int(t[0]);
  }

  // --- explicit constructor values must agree with the shapes ---
  struct X {
    const char* key;
    int value;
    const char* from;
  } xs[] = {{"enc_embed_dim", c.enc_dim, "patch_embed.proj.weight"},
            {"patch_size", c.patch_size, "patch_embed.proj.weight"},
            {"enc_depth", c.enc_depth, "enc_blocks.*"},
            {"dec_embed_dim", c.dec_dim, "decoder_embed.weight"},
            {"dec_depth", c.dec_depth, "dec_blocks.*"},
            {"state_size", c.state_size, "register_tokens.weight"},
            {"local_mem_size", c.mem_size, "pose_retriever.mem"},
            {"mlp_ratio", c.mlp_ratio, "enc_blocks.0.mlp.fc1.weight"}};
  for (const X& x : xs) {
    int64_t v;
    bool given;
    const PyLit* lit = a.get(x.key);
    if (lit && x.key == std::string("mlp_ratio") && lit->kind == PyLit::number && !lit->is_int) {
      if (lit->num != double(x.value))
        return fail(err, std::string("constructor says mlp_ratio=") + lit_str(*lit) +
                             " but the tensors give " + std::to_string(x.value));
      continue;
    }
    if (!a.int_arg(x.key, 0, &v, &given, err)) return false;
    if (given && v != x.value)
      return fail(err, std::string("constructor says ") + x.key + "=" + std::to_string(v) +
                           " but " + x.from + " gives " + std::to_string(x.value));
  }

  if (!validate_config(c, err)) return false;
  *out = c;
  return true;
}

std::vector<TensorSpec> expected_tensors(const ModelConfig& c) {
  std::vector<TensorSpec> v;
  const int64_t ce = c.enc_dim, cd = c.dec_dim, p = c.patch_size, r = c.mlp_ratio;
  add(&v, "pose_token", {1, 1, cd});
  add(&v, "patch_embed.proj.weight", {ce, 3, p, p}, TensorUse::linear);
  add(&v, "patch_embed.proj.bias", {ce});
  for (int l = 0; l < c.enc_depth; ++l)
    enc_block(&v, "enc_blocks." + std::to_string(l), ce, r * ce);
  norm(&v, "enc_norm", ce);
  lin(&v, "decoder_embed", cd, ce);
  for (int l = 0; l < c.dec_depth; ++l)
    dec_block(&v, "dec_blocks." + std::to_string(l), cd, r * cd);
  norm(&v, "dec_norm", cd);
  add(&v, "pose_retriever.masked_token", {1, 1, cd});
  add(&v, "pose_retriever.mem", {1, c.mem_size, c.mem_dim});
  lin(&v, "pose_retriever.proj_q", cd, ce);
  // LocalMemory blocks: mlp_ratio 4 whatever the model's (CUT3R passes 4 explicitly).
  for (int b = 0; b < c.mem_depth; ++b)
    dec_block(&v, "pose_retriever.write_blocks." + std::to_string(b), c.mem_dim,
              4 * int64_t(c.mem_dim));
  for (int b = 0; b < c.mem_depth; ++b)
    dec_block(&v, "pose_retriever.read_blocks." + std::to_string(b), c.mem_dim,
              4 * int64_t(c.mem_dim));
  add(&v, "register_tokens.weight", {c.state_size, ce});
  lin(&v, "decoder_embed_state", cd, ce);
  for (int l = 0; l < c.dec_depth; ++l)
    dec_block(&v, "dec_blocks_state." + std::to_string(l), cd, r * cd);
  norm(&v, "dec_norm_state", cd);

  const int64_t pp = p * p;
  auto pose = [&] {
    lin(&v, "head.pose_head.mlp.fc1", c.pose_mlp_hidden, cd);
    lin(&v, "head.pose_head.mlp.fc2", 7, c.pose_mlp_hidden);
  };
  auto final_transform = [&] {
    for (int b = 0; b < c.final_transform_blocks; ++b)
      cm_block(&v, "head.final_transform." + std::to_string(b), cd, 4 * cd);
  };
  if (c.head_type == HeadType::linear) {
    const int64_t h = c.linear_hidden;
    lin(&v, "head.proj.fc1", h, cd);
    lin(&v, "head.proj.fc2", 4 * pp, h);
    lin(&v, "head.rgb_proj.fc1", h, cd);
    lin(&v, "head.rgb_proj.fc2", 3 * pp, h);
    pose();
    final_transform();
    lin(&v, "head.cross_proj.fc1", h, cd);
    lin(&v, "head.cross_proj.fc2", 4 * pp, h);
  } else {
    dpt_adapter(&v, "head.dpt_self", c, 4, false);
    final_transform();
    dpt_adapter(&v, "head.dpt_cross", c, 4, false);
    dpt_adapter(&v, "head.dpt_rgb", c, 3, false);
    pose();
  }
  return v;
}

std::vector<TensorSpec> unused_tensors(const ModelConfig& c, int ray_enc_depth) {
  std::vector<TensorSpec> v;
  const int64_t ce = c.enc_dim, p = c.patch_size;
  add(&v, "masked_img_token", {1, ce});
  add(&v, "masked_ray_map_token", {1, ce});
  add(&v, "patch_embed_ray_map.proj.weight", {ce, 6, p, p});
  add(&v, "patch_embed_ray_map.proj.bias", {ce});
  for (int l = 0; l < ray_enc_depth; ++l)
    enc_block(&v, "enc_blocks_ray_map." + std::to_string(l), ce, 4 * ce);  // Block(C, 16, 4)
  norm(&v, "enc_norm_ray_map", ce);
  if (c.head_type == HeadType::dpt)
    for (const char* a : {"dpt_self", "dpt_cross", "dpt_rgb"})
      dpt_adapter(&v, std::string("downstream_head.") + a, c, 0, true);
  return v;
}

// The two released CUT3R checkpoints (cut3r_224_linear_4, cut3r_512_dpt_4_64).
ModelConfig released_model_config(HeadType head) {
  ModelConfig c;
  c.patch_size = 16;
  c.enc_dim = 1024;
  c.enc_depth = 24;
  c.enc_heads = 16;
  c.dec_dim = 768;
  c.dec_depth = 12;
  c.dec_heads = 12;
  c.state_heads = 16;
  c.state_size = 768;
  c.state_pos_width = 28;
  c.mem_size = 256;
  c.mem_dim = 1536;
  c.mem_heads = 12;
  c.mem_depth = 2;
  c.mlp_ratio = 4;
  c.head_type = head;
  c.final_transform_blocks = 2;
  c.final_transform_heads = 12;
  c.pose_mlp_hidden = 3072;
  if (head == HeadType::linear) {
    c.linear_hidden = 3072;
    c.train_size = 224;
  } else {
    c.dpt_feature_dim = 256;
    c.dpt_last_dim = 128;
    c.dpt_layer_dims[0] = 96;
    c.dpt_layer_dims[1] = 192;
    c.dpt_layer_dims[2] = 384;
    c.dpt_layer_dims[3] = 768;
    c.train_size = 512;
  }
  return c;
}

}  // namespace mut3r
