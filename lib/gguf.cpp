// GGUF v3 reader (mmap, zero copy, fully bounds-checked) and writer. See gguf.h.
#include "gguf.h"
#include "error_text.h"

#include <fcntl.h>
#include <sys/stat.h>
#include <unistd.h>

#include <algorithm>
#include <cerrno>
#include <cmath>
#include <cstdio>
#include <cstring>

namespace mut3r {

namespace {

constexpr uint32_t kDefaultAlignment = 32;
constexpr uintptr_t kMemoryAlignment = 4;  // open_memory: the widest element a tensor has (f32)
constexpr size_t kMaxName = 63;  // ggml's GGML_MAX_NAME (64) includes the terminator
constexpr size_t kMaxKey = 65535;
constexpr int kMaxDims = 4;
constexpr int kMaxArrayNesting = 3;

// GGUF value type ids.
enum : uint32_t {
  T_U8 = 0,
  T_I8 = 1,
  T_U16 = 2,
  T_I16 = 3,
  T_U32 = 4,
  T_I32 = 5,
  T_F32 = 6,
  T_BOOL = 7,
  T_STR = 8,
  T_ARR = 9,
  T_U64 = 10,
  T_I64 = 11,
  T_F64 = 12
};

bool valid_type(uint32_t t) { return t == 0 || t == 1 || t == 8; }

// Bounds-checked little-endian reader over the blob.
struct Cursor {
  const uint8_t* p;
  size_t n;
  size_t pos = 0;
  std::string what;  // first failure

  bool bad(const std::string& m) {
    if (what.empty())
      what = m + " (at byte " + std::to_string(pos) + " of " + std::to_string(n) + ")";
    return false;
  }
  size_t left() const { return n - pos; }
  bool need(size_t k, const char* ctx) {
    if (k > left()) return bad(std::string("truncated file while reading ") + ctx);
    return true;
  }
  bool u8(uint8_t* v, const char* ctx) {
    if (!need(1, ctx)) return false;
    *v = p[pos++];
    return true;
  }
  bool u16(uint16_t* v, const char* ctx) {
    if (!need(2, ctx)) return false;
    *v = uint16_t(p[pos] | (p[pos + 1] << 8));
    pos += 2;
    return true;
  }
  bool u32(uint32_t* v, const char* ctx) {
    if (!need(4, ctx)) return false;
    *v = uint32_t(p[pos]) | (uint32_t(p[pos + 1]) << 8) | (uint32_t(p[pos + 2]) << 16) |
         (uint32_t(p[pos + 3]) << 24);
    pos += 4;
    return true;
  }
  bool u64(uint64_t* v, const char* ctx) {
    uint32_t lo, hi;
    if (!need(8, ctx) || !u32(&lo, ctx) || !u32(&hi, ctx)) return false;
    *v = uint64_t(lo) | (uint64_t(hi) << 32);
    return true;
  }
  bool str(std::string* s, size_t max_len, const char* ctx) {
    uint64_t len;
    if (!u64(&len, ctx)) return false;
    if (len > left())
      return bad(std::string("truncated file: ") + ctx + " length " + std::to_string(len) +
                 " exceeds the file");
    if (len > max_len)
      return bad(std::string(ctx) + " is too long (" + std::to_string(len) + " bytes)");
    s->assign(reinterpret_cast<const char*>(p + pos), size_t(len));
    pos += size_t(len);
    return true;
  }
};

size_t scalar_size(uint32_t t) {
  switch (t) {
    case T_U8:
    case T_I8:
    case T_BOOL:
      return 1;
    case T_U16:
    case T_I16:
      return 2;
    case T_U32:
    case T_I32:
    case T_F32:
      return 4;
    case T_U64:
    case T_I64:
    case T_F64:
      return 8;
    default:
      return 0;
  }
}

// Reads one scalar of type t as integer / float. Returns false on truncation.
bool read_scalar(Cursor* c, uint32_t t, int64_t* iv, double* fv, const char* ctx) {
  uint8_t b8;
  uint16_t b16;
  uint32_t b32;
  uint64_t b64;
  switch (t) {
    case T_U8:
      if (!c->u8(&b8, ctx)) return false;
      *iv = b8;
      break;
    case T_I8:
      if (!c->u8(&b8, ctx)) return false;
      *iv = int8_t(b8);
      break;
    case T_BOOL:
      if (!c->u8(&b8, ctx)) return false;
      if (b8 > 1) return c->bad(std::string(ctx) + ": bool value " + std::to_string(b8));
      *iv = b8;
      break;
    case T_U16:
      if (!c->u16(&b16, ctx)) return false;
      *iv = b16;
      break;
    case T_I16:
      if (!c->u16(&b16, ctx)) return false;
      *iv = int16_t(b16);
      break;
    case T_U32:
      if (!c->u32(&b32, ctx)) return false;
      *iv = b32;
      break;
    case T_I32:
      if (!c->u32(&b32, ctx)) return false;
      *iv = int32_t(b32);
      break;
    case T_F32: {
      if (!c->u32(&b32, ctx)) return false;
      float f;
      std::memcpy(&f, &b32, 4);
      *fv = f;
      break;
    }
    case T_U64:
      if (!c->u64(&b64, ctx)) return false;
      *iv = b64 > uint64_t(INT64_MAX) ? INT64_MAX : int64_t(b64);
      break;
    case T_I64:
      if (!c->u64(&b64, ctx)) return false;
      std::memcpy(iv, &b64, 8);
      break;
    case T_F64: {
      if (!c->u64(&b64, ctx)) return false;
      std::memcpy(fv, &b64, 8);
      break;
    }
    default:
      return c->bad(std::string(ctx) + ": unknown value type " + std::to_string(t));
  }
  return true;
}

// Parses (and, where this project has no use for it, skips) one value of type t.
// Returns whether *out holds it.
bool read_value(Cursor* c, uint32_t t, GgufValue* out, bool* stored, int depth, const char* ctx) {
  *stored = false;
  if (t == T_STR) {
    out->kind = GgufValue::str;
    if (!c->str(&out->s, c->n, ctx)) return false;
    *stored = true;
    return true;
  }
  if (t == T_ARR) {
    if (depth >= kMaxArrayNesting) return c->bad(std::string(ctx) + ": arrays nested too deeply");
    uint32_t et;
    uint64_t count;
    if (!c->u32(&et, ctx) || !c->u64(&count, ctx)) return false;
    const size_t min_elem = et == T_STR ? 8 : et == T_ARR ? 12 : scalar_size(et);
    if (min_elem == 0)
      return c->bad(std::string(ctx) + ": unknown array element type " + std::to_string(et));
    if (count > c->left() / min_elem)
      return c->bad(std::string("truncated file: ") + ctx + " array of " + std::to_string(count) +
                    " elements exceeds the file");
    const bool ints =
        et == T_I32 || et == T_U32 || et == T_I16 || et == T_U16 || et == T_I8 || et == T_U8;
    std::vector<int32_t> vals;
    if (ints) vals.reserve(size_t(count));
    bool fits = ints;
    for (uint64_t k = 0; k < count; ++k) {
      if (et == T_STR || et == T_ARR) {
        GgufValue tmp;
        bool st;
        if (!read_value(c, et, &tmp, &st, depth + 1, ctx)) return false;
        continue;
      }
      int64_t iv = 0;
      double fv = 0;
      if (!read_scalar(c, et, &iv, &fv, ctx)) return false;
      if (ints) {
        if (iv < INT32_MIN || iv > INT32_MAX)
          fits = false;
        else
          vals.push_back(int32_t(iv));
      }
    }
    if (fits) {
      out->kind = GgufValue::arr_i32;
      out->ai = std::move(vals);
      *stored = true;
    }
    return true;
  }
  int64_t iv = 0;
  double fv = 0;
  if (!read_scalar(c, t, &iv, &fv, ctx)) return false;
  switch (t) {
    case T_U8:
    case T_U16:
    case T_U32:
      out->kind = GgufValue::u32;
      out->u = uint32_t(iv);
      *stored = true;
      break;
    case T_I8:
    case T_I16:
    case T_I32:
      out->kind = GgufValue::i32;
      out->i = int32_t(iv);
      *stored = true;
      break;
    case T_U64:
      if (iv >= 0 && iv <= int64_t(UINT32_MAX)) {
        out->kind = GgufValue::u32;
        out->u = uint32_t(iv);
        *stored = true;
      }
      break;
    case T_I64:
      if (iv >= INT32_MIN && iv <= INT32_MAX) {
        out->kind = GgufValue::i32;
        out->i = int32_t(iv);
        *stored = true;
      }
      break;
    case T_F32:
    case T_F64:
      out->kind = GgufValue::f32;
      out->f = float(fv);
      *stored = true;
      break;
    case T_BOOL:
      out->kind = GgufValue::boolean;
      out->b = iv != 0;
      *stored = true;
      break;
    default:
      break;
  }
  return true;
}

bool mul_ok(uint64_t a, uint64_t b, uint64_t* r) {
  if (a != 0 && b > (uint64_t(1) << 62) / a) return false;
  *r = a * b;
  return true;
}

}  // namespace

// ---------------------------------------------------------------------------------------------

const char* ggml_type_name(GgmlType t) {
  switch (t) {
    case GgmlType::f32:
      return "f32";
    case GgmlType::f16:
      return "f16";
    case GgmlType::q8_0:
      return "q8_0";
  }
  return "unknown";
}

size_t ggml_row_bytes(GgmlType t, int64_t n) {
  if (n < 0) return 0;
  switch (t) {
    case GgmlType::f32:
      return size_t(n) * 4;
    case GgmlType::f16:
      return size_t(n) * 2;
    case GgmlType::q8_0:
      return n % 32 ? 0 : size_t(n / 32) * 34;
  }
  return 0;
}

void GgmlTypeTally::add(GgmlType t, size_t nbytes) {
  const int i = t == GgmlType::f32 ? 0 : t == GgmlType::f16 ? 1 : 2;
  n[i]++;
  bytes[i] += nbytes;
}

std::string GgmlTypeTally::str() const {
  static const GgmlType types[3] = {GgmlType::f32, GgmlType::f16, GgmlType::q8_0};
  std::string s;
  for (int i = 0; i < 3; i++)
    if (n[i])
      s += std::string(s.empty() ? "" : ", ") + std::to_string(n[i]) + " " + ggml_type_name(types[i]) +
           " (" + std::to_string(bytes[i]) + " bytes)";
  return s;
}

int64_t GgufTensor::numel() const {
  int64_t n = 1;
  for (int64_t d : shape) n *= d;
  return n;
}

GgufFile::~GgufFile() = default;

Status GgufFile::open(const std::string& path, std::string* err, bool read) {
  map_.close();
  base_ = nullptr;
  size_ = 0;
  kv_.clear();
  tensors_.clear();
  index_.clear();
  const Status ms = map_.open(path, "GGUF file", err,
                              read ? MappedFile::Access::read : MappedFile::Access::map_all);
  if (ms != Status::ok) return ms;
  base_ = map_.data();
  size_ = map_.size();
  std::string e;
  const Status s = parse(&e);
  if (s != Status::ok) {
    set_err(err, path + ": " + e);
    map_.close();
    base_ = nullptr;
    size_ = 0;
    kv_.clear();
    tensors_.clear();
    index_.clear();
  }
  return s;
}

Status GgufFile::open_memory(const void* data, size_t size, std::string* err) {
  map_.close();
  kv_.clear();
  tensors_.clear();
  index_.clear();
  if (!data && size) {
    set_err(err, "null GGUF buffer");
    return Status::invalid_argument;
  }
  base_ = static_cast<const uint8_t*>(data);
  size_ = size;
  Status s = parse(err);
  // The tensors are read in place as floats, halves and Q8_0 blocks, at offsets that are
  // multiples of the file's alignment from the start: the start must be aligned for them.
  if (s == Status::ok && reinterpret_cast<uintptr_t>(data) % kMemoryAlignment != 0) {
    set_err(err, "GGUF buffer at an address that is not a multiple of " + std::to_string(kMemoryAlignment) +
                     " bytes: its tensors would be read misaligned (place the blob at an aligned "
                     "address; 64 bytes is best)");
    s = Status::invalid_argument;
  }
  if (s != Status::ok) {
    base_ = nullptr;
    size_ = 0;
    kv_.clear();
    tensors_.clear();
    index_.clear();
  }
  return s;
}

Status GgufFile::parse(std::string* err) {
  Cursor c{base_, size_, 0, std::string()};
  auto fail = [&](const std::string& m) {
    set_err(err, m.empty() ? c.what : m);
    return Status::format_error;
  };
  if (size_ < 4 || std::memcmp(base_, "GGUF", 4) != 0) return fail("not a GGUF file (bad magic)");
  c.pos = 4;
  uint32_t version;
  uint64_t n_tensors, n_kv;
  if (!c.u32(&version, "the version")) return fail("");
  if (version != 2 && version != 3)
    return fail("unsupported GGUF version " + std::to_string(version) + " (expected 3)");
  if (!c.u64(&n_tensors, "the tensor count") || !c.u64(&n_kv, "the metadata count"))
    return fail("");
  // Each metadata entry takes >= 13 bytes and each tensor info >= 24: bound the counts by the
  // file size before reserving anything.
  if (n_kv > c.left() / 13)
    return fail("metadata count " + std::to_string(n_kv) +
                " exceeds the file (truncated or corrupt)");
  if (n_tensors > c.left() / 24)
    return fail("tensor count " + std::to_string(n_tensors) +
                " exceeds the file (truncated or corrupt)");

  for (uint64_t k = 0; k < n_kv; ++k) {
    std::string key;
    uint32_t type;
    if (!c.str(&key, kMaxKey, "a metadata key") || !c.u32(&type, "a metadata type"))
      return fail("");
    GgufValue v;
    bool stored;
    const std::string ctx = "metadata '" + key + "'";
    if (!read_value(&c, type, &v, &stored, 0, ctx.c_str())) return fail("");
    if (kv_.count(key)) return fail("duplicate metadata key '" + key + "'");
    if (stored) kv_.emplace(key, std::move(v));
  }

  uint32_t alignment = kDefaultAlignment;
  if (const GgufValue* a = value("general.alignment")) {
    if (a->kind != GgufValue::u32) return fail("general.alignment is not a uint32");
    alignment = a->u;
    if (alignment < 8 || alignment > (1u << 16) || (alignment & (alignment - 1)))
      return fail("invalid general.alignment " + std::to_string(alignment) +
                  " (must be a power of two >= 8)");
  }

  struct Info {
    uint64_t offset, nbytes;
    size_t idx;
  };
  std::vector<Info> infos;
  tensors_.reserve(size_t(n_tensors));
  for (uint64_t k = 0; k < n_tensors; ++k) {
    GgufTensor t;
    uint32_t nd, type;
    uint64_t offset;
    if (!c.str(&t.name, 1 << 16, "a tensor name")) return fail("");
    if (t.name.empty() || t.name.size() > kMaxName)
      return fail("tensor name '" + t.name.substr(0, 80) + "' is empty or longer than 63 bytes");
    if (!c.u32(&nd, "a tensor rank")) return fail("");
    if (nd < 1 || nd > uint32_t(kMaxDims))
      return fail("tensor '" + t.name + "' has " + std::to_string(nd) +
                  " dimensions (1..4 supported)");
    std::vector<uint64_t> ne(nd);
    uint64_t numel = 1;
    for (uint32_t d = 0; d < nd; ++d) {
      if (!c.u64(&ne[d], "tensor dimensions")) return fail("");
      if (ne[d] == 0 || !mul_ok(numel, ne[d], &numel))
        return fail("tensor '" + t.name + "' has an invalid dimension " + std::to_string(ne[d]));
    }
    if (!c.u32(&type, "a tensor type") || !c.u64(&offset, "a tensor offset")) return fail("");
    if (!valid_type(type))
      return fail("tensor '" + t.name + "' has unsupported ggml type " + std::to_string(type));
    t.type = GgmlType(type);
    const size_t row = ggml_row_bytes(t.type, int64_t(ne[0]));
    if (row == 0)
      return fail("tensor '" + t.name + "': row of " + std::to_string(ne[0]) +
                  " elements is invalid for " + ggml_type_name(t.type));
    uint64_t nbytes;
    if (!mul_ok(row, numel / ne[0], &nbytes)) return fail("tensor '" + t.name + "' is too large");
    if (offset % alignment)
      return fail("tensor '" + t.name + "' offset " + std::to_string(offset) +
                  " is not aligned to " + std::to_string(alignment));
    for (uint32_t d = nd; d-- > 0;) t.shape.push_back(int64_t(ne[d]));
    t.nbytes = size_t(nbytes);
    if (index_.count(t.name)) return fail("duplicate tensor '" + t.name + "'");
    index_.emplace(t.name, tensors_.size());
    infos.push_back(Info{offset, nbytes, tensors_.size()});
    tensors_.push_back(std::move(t));
  }
  const uint64_t data_start = (uint64_t(c.pos) + alignment - 1) / alignment * alignment;
  if (!tensors_.empty() && data_start > size_)
    return fail("truncated file: no tensor data section");
  const uint64_t data_size = data_start <= size_ ? size_ - data_start : 0;
  for (const Info& in : infos) {
    const GgufTensor& t = tensors_[in.idx];
    if (in.offset > data_size || in.nbytes > data_size - in.offset)
      return fail("tensor '" + t.name + "' (offset " + std::to_string(in.offset) + ", " +
                  std::to_string(in.nbytes) +
                  " bytes) extends past the end of the file (data section holds " +
                  std::to_string(data_size) + " bytes): truncated or corrupt");
    tensors_[in.idx].data = base_ + data_start + in.offset;
  }
  std::sort(infos.begin(), infos.end(),
            [](const Info& a, const Info& b) { return a.offset < b.offset; });
  for (size_t k = 1; k < infos.size(); ++k)
    if (infos[k - 1].offset + infos[k - 1].nbytes > infos[k].offset)
      return fail("tensors '" + tensors_[infos[k - 1].idx].name + "' and '" +
                  tensors_[infos[k].idx].name + "' overlap");
  return Status::ok;
}

const GgufTensor* GgufFile::tensor(const std::string& name) const {
  const auto it = index_.find(name);
  return it == index_.end() ? nullptr : &tensors_[it->second];
}

const GgufValue* GgufFile::value(const std::string& key) const {
  const auto it = kv_.find(key);
  return it == kv_.end() ? nullptr : &it->second;
}

// ---------------------------------------------------------------------------------------------

void GgufWriter::set(const std::string& key, const GgufValue& v) {
  for (auto& kv : kv_)
    if (kv.first == key) {
      kv.second = v;
      return;
    }
  kv_.emplace_back(key, v);
}
// One value of each kind (the setters below are its shorthands).
namespace {
template <class F>
GgufValue make_value(GgufValue::Kind kind, F fill) {
  GgufValue x;
  x.kind = kind;
  fill(&x);
  return x;
}
}  // namespace

void GgufWriter::set_u32(const std::string& key, uint32_t v) {
  set(key, make_value(GgufValue::u32, [&](GgufValue* x) { x->u = v; }));
}
void GgufWriter::set_i32(const std::string& key, int32_t v) {
  set(key, make_value(GgufValue::i32, [&](GgufValue* x) { x->i = v; }));
}
void GgufWriter::set_f32(const std::string& key, float v) {
  set(key, make_value(GgufValue::f32, [&](GgufValue* x) { x->f = v; }));
}
void GgufWriter::set_bool(const std::string& key, bool v) {
  set(key, make_value(GgufValue::boolean, [&](GgufValue* x) { x->b = v; }));
}
void GgufWriter::set_str(const std::string& key, const std::string& v) {
  set(key, make_value(GgufValue::str, [&](GgufValue* x) { x->s = v; }));
}
void GgufWriter::set_arr_i32(const std::string& key, const std::vector<int32_t>& v) {
  set(key, make_value(GgufValue::arr_i32, [&](GgufValue* x) { x->ai = v; }));
}

void GgufWriter::add_tensor(const std::string& name, GgmlType type,
                            const std::vector<int64_t>& shape, const void* data, size_t nbytes) {
  tensors_.push_back(T{name, type, shape, data, nbytes});
}

namespace {

struct Out {
  std::FILE* f;
  bool ok = true;
  uint64_t written = 0;
  void bytes(const void* p, size_t n) {
    if (ok && n && std::fwrite(p, 1, n, f) != n) ok = false;
    written += n;
  }
  void u32(uint32_t v) {
    const uint8_t b[4] = {uint8_t(v), uint8_t(v >> 8), uint8_t(v >> 16), uint8_t(v >> 24)};
    bytes(b, 4);
  }
  void u64(uint64_t v) {
    u32(uint32_t(v));
    u32(uint32_t(v >> 32));
  }
  void str(const std::string& s) {
    u64(s.size());
    bytes(s.data(), s.size());
  }
  void pad(uint64_t align) {
    static const uint8_t zeros[64] = {};
    while (ok && written % align)
      bytes(zeros, size_t(std::min<uint64_t>(64, align - written % align)));
  }
};

}  // namespace

Status GgufWriter::write(const std::string& path, std::string* err) const {
  // Validate everything before touching the file system.
  uint32_t alignment = kDefaultAlignment;
  bool have_alignment = false;
  for (const auto& kv : kv_) {
    if (kv.first.empty() || kv.first.size() > kMaxKey) {
      set_err(err, "invalid metadata key '" + kv.first.substr(0, 80) + "'");
      return Status::invalid_argument;
    }
    if (kv.first == "general.alignment") {
      if (kv.second.kind != GgufValue::u32 || kv.second.u != kDefaultAlignment) {
        set_err(err, "general.alignment must be uint32 32 (the writer's alignment)");
        return Status::invalid_argument;
      }
      have_alignment = true;
    }
  }
  std::map<std::string, int> names;
  for (const T& t : tensors_) {
    if (t.name.empty() || t.name.size() > kMaxName) {
      set_err(err, "tensor name '" + t.name + "' is empty or longer than 63 bytes");
      return Status::invalid_argument;
    }
    if (!names.emplace(t.name, 0).second) {
      set_err(err, "duplicate tensor '" + t.name + "'");
      return Status::invalid_argument;
    }
    if (t.shape.empty() || t.shape.size() > size_t(kMaxDims)) {
      set_err(err, "tensor '" + t.name + "' has " + std::to_string(t.shape.size()) +
                       " dimensions (1..4 supported)");
      return Status::invalid_argument;
    }
    uint64_t numel = 1;
    for (int64_t d : t.shape)
      if (d <= 0 || !mul_ok(numel, uint64_t(d), &numel)) {
        set_err(err, "tensor '" + t.name + "' has an invalid shape " + shape_str(t.shape));
        return Status::invalid_argument;
      }
    const size_t row = ggml_row_bytes(t.type, t.shape.back());
    if (!valid_type(uint32_t(t.type)) || row == 0 ||
        uint64_t(row) * (numel / uint64_t(t.shape.back())) != t.nbytes) {
      set_err(err, "tensor '" + t.name + "': " + std::to_string(t.nbytes) + " bytes do not match " +
                       ggml_type_name(t.type) + " " + shape_str(t.shape));
      return Status::invalid_argument;
    }
    if (!t.data && t.nbytes) {
      set_err(err, "tensor '" + t.name + "' has no data");
      return Status::invalid_argument;
    }
  }

  const std::string tmp = path + ".tmp";
  std::FILE* f = std::fopen(tmp.c_str(), "wb");
  if (!f) {
    set_err(err, "cannot create '" + tmp + "': " + std::strerror(errno));
    return Status::io_error;
  }
  Out o{f};
  o.bytes("GGUF", 4);
  o.u32(3);
  o.u64(tensors_.size());
  o.u64(kv_.size() + (have_alignment ? 0 : 1));
  if (!have_alignment) {
    o.str("general.alignment");
    o.u32(T_U32);
    o.u32(kDefaultAlignment);
  }
  for (const auto& kv : kv_) {
    o.str(kv.first);
    const GgufValue& v = kv.second;
    switch (v.kind) {
      case GgufValue::u32:
        o.u32(T_U32);
        o.u32(v.u);
        break;
      case GgufValue::i32:
        o.u32(T_I32);
        o.u32(uint32_t(v.i));
        break;
      case GgufValue::f32: {
        uint32_t b;
        std::memcpy(&b, &v.f, 4);
        o.u32(T_F32);
        o.u32(b);
        break;
      }
      case GgufValue::boolean: {
        o.u32(T_BOOL);
        const uint8_t b = v.b ? 1 : 0;
        o.bytes(&b, 1);
        break;
      }
      case GgufValue::str:
        o.u32(T_STR);
        o.str(v.s);
        break;
      case GgufValue::arr_i32:
        o.u32(T_ARR);
        o.u32(T_I32);
        o.u64(v.ai.size());
        for (int32_t x : v.ai) o.u32(uint32_t(x));
        break;
    }
  }
  uint64_t offset = 0;
  for (const T& t : tensors_) {
    o.str(t.name);
    o.u32(uint32_t(t.shape.size()));
    for (size_t d = t.shape.size(); d-- > 0;) o.u64(uint64_t(t.shape[d]));
    o.u32(uint32_t(t.type));
    o.u64(offset);
    offset += (t.nbytes + alignment - 1) / alignment * alignment;
  }
  o.pad(alignment);
  for (const T& t : tensors_) {
    o.bytes(t.data, t.nbytes);
    o.pad(alignment);
  }
  bool ok = o.ok && std::fflush(f) == 0;
  if (ok) ok = fsync(fileno(f)) == 0;
  const int saved = errno;
  ok = (std::fclose(f) == 0) && ok;
  if (!ok) {
    std::remove(tmp.c_str());
    set_err(err, "cannot write '" + tmp + "': " + std::strerror(saved ? saved : EIO));
    return Status::io_error;
  }
  if (std::rename(tmp.c_str(), path.c_str()) != 0) {
    const int e = errno;
    std::remove(tmp.c_str());
    set_err(err, "cannot rename '" + tmp + "' to '" + path + "': " + std::strerror(e));
    return Status::io_error;
  }
  return Status::ok;
}

// ---------------------------------------------------------------------------------------------

namespace {
const char* kDepthMode = "exp,-inf,inf";
const char* kConfMode = "exp,1,inf";
const char* kPoseMode = "exp,-inf,inf";
}  // namespace

void config_to_gguf(const ModelConfig& c, GgufWriter* w) {
  w->set_str("general.architecture", "cut3r");
  w->set_str("general.name", std::string("cut3r-") +
                                 (c.head_type == HeadType::dpt ? "dpt" : "linear") + "-" +
                                 std::to_string(c.train_size));
  auto u = [&](const char* k, int v) { w->set_u32(std::string("cut3r.") + k, uint32_t(v)); };
  u("patch_size", c.patch_size);
  u("enc_embed_dim", c.enc_dim);
  u("enc_depth", c.enc_depth);
  u("enc_num_heads", c.enc_heads);
  u("dec_embed_dim", c.dec_dim);
  u("dec_depth", c.dec_depth);
  u("dec_num_heads", c.dec_heads);
  u("state_dec_num_heads", c.state_heads);
  u("state_size", c.state_size);
  u("state_pos_width", c.state_pos_width);
  u("local_mem_size", c.mem_size);
  u("mem_dim", c.mem_dim);
  u("mem_num_heads", c.mem_heads);
  u("mem_depth", c.mem_depth);
  u("mlp_ratio", c.mlp_ratio);
  w->set_f32("cut3r.rope_base", c.rope_base);
  w->set_f32("cut3r.rope_f0", c.rope_f0);
  w->set_f32("cut3r.layer_norm_eps", c.ln_eps);
  w->set_str("cut3r.head_type", c.head_type == HeadType::dpt ? "dpt" : "linear");
  u("final_transform_blocks", c.final_transform_blocks);
  u("final_transform_num_heads", c.final_transform_heads);
  u("pose_mlp_hidden", c.pose_mlp_hidden);
  if (c.head_type == HeadType::linear) {
    u("linear_hidden", c.linear_hidden);
  } else {
    u("dpt.feature_dim", c.dpt_feature_dim);
    u("dpt.last_dim", c.dpt_last_dim);
    w->set_arr_i32("cut3r.dpt.layer_dims", {c.dpt_layer_dims[0], c.dpt_layer_dims[1],
                                            c.dpt_layer_dims[2], c.dpt_layer_dims[3]});
  }
  u("train_size", c.train_size);
  w->set_str("cut3r.depth_mode", kDepthMode);
  w->set_str("cut3r.conf_mode", kConfMode);
  w->set_str("cut3r.pose_mode", kPoseMode);
  w->set_str("cut3r.weight_type", "f32");  // the converter sets the policy it applied
  w->set_str("cut3r.constructor", c.constructor);
}

Status config_from_gguf(const GgufFile& f, ModelConfig* out, std::string* err) {
  const GgufValue* arch = f.value("general.architecture");
  if (!arch || arch->kind != GgufValue::str) {
    set_err(err, "GGUF metadata key 'general.architecture' is missing");
    return Status::format_error;
  }
  if (arch->s != "cut3r") {
    set_err(err, "GGUF architecture is '" + arch->s + "', expected 'cut3r'");
    return Status::model_mismatch;
  }
  ModelConfig c;
  std::string e;
  auto get_int = [&](const char* key, int* v) {
    const std::string k = std::string("cut3r.") + key;
    const GgufValue* x = f.value(k);
    if (!x) {
      if (e.empty()) e = "GGUF metadata key '" + k + "' is missing";
      return;
    }
    if (x->kind == GgufValue::u32 && x->u <= uint32_t(INT32_MAX))
      *v = int(x->u);
    else if (x->kind == GgufValue::i32)
      *v = x->i;
    else if (e.empty())
      e = "GGUF metadata key '" + k + "' is not an integer";
  };
  auto get_f32 = [&](const char* key, float* v) {
    const std::string k = std::string("cut3r.") + key;
    const GgufValue* x = f.value(k);
    if (!x) {
      if (e.empty()) e = "GGUF metadata key '" + k + "' is missing";
      return;
    }
    if (x->kind == GgufValue::f32)
      *v = x->f;
    else if (e.empty())
      e = "GGUF metadata key '" + k + "' is not a float";
  };
  auto get_str = [&](const char* key, std::string* v) {
    const std::string k = std::string("cut3r.") + key;
    const GgufValue* x = f.value(k);
    if (!x) {
      if (e.empty()) e = "GGUF metadata key '" + k + "' is missing";
      return;
    }
    if (x->kind == GgufValue::str)
      *v = x->s;
    else if (e.empty())
      e = "GGUF metadata key '" + k + "' is not a string";
  };
  get_int("patch_size", &c.patch_size);
  get_int("enc_embed_dim", &c.enc_dim);
  get_int("enc_depth", &c.enc_depth);
  get_int("enc_num_heads", &c.enc_heads);
  get_int("dec_embed_dim", &c.dec_dim);
  get_int("dec_depth", &c.dec_depth);
  get_int("dec_num_heads", &c.dec_heads);
  get_int("state_dec_num_heads", &c.state_heads);
  get_int("state_size", &c.state_size);
  get_int("state_pos_width", &c.state_pos_width);
  get_int("local_mem_size", &c.mem_size);
  get_int("mem_dim", &c.mem_dim);
  get_int("mem_num_heads", &c.mem_heads);
  get_int("mem_depth", &c.mem_depth);
  get_int("mlp_ratio", &c.mlp_ratio);
  get_f32("rope_base", &c.rope_base);
  get_f32("rope_f0", &c.rope_f0);
  get_f32("layer_norm_eps", &c.ln_eps);
  std::string head, depth_mode, conf_mode, pose_mode, weight_type;
  get_str("head_type", &head);
  get_int("final_transform_blocks", &c.final_transform_blocks);
  get_int("final_transform_num_heads", &c.final_transform_heads);
  get_int("pose_mlp_hidden", &c.pose_mlp_hidden);
  get_int("train_size", &c.train_size);
  get_str("depth_mode", &depth_mode);
  get_str("conf_mode", &conf_mode);
  get_str("pose_mode", &pose_mode);
  get_str("weight_type", &weight_type);
  get_str("constructor", &c.constructor);
  if (e.empty()) {
    if (head == "linear") {
      c.head_type = HeadType::linear;
      get_int("linear_hidden", &c.linear_hidden);
    } else if (head == "dpt") {
      c.head_type = HeadType::dpt;
      get_int("dpt.feature_dim", &c.dpt_feature_dim);
      get_int("dpt.last_dim", &c.dpt_last_dim);
      const GgufValue* ld = f.value("cut3r.dpt.layer_dims");
      if (!ld) {
        if (e.empty()) e = "GGUF metadata key 'cut3r.dpt.layer_dims' is missing";
      } else if (ld->kind != GgufValue::arr_i32 || ld->ai.size() != 4) {
        if (e.empty()) e = "GGUF metadata key 'cut3r.dpt.layer_dims' is not an array of 4 integers";
      } else {
        for (int i = 0; i < 4; ++i) c.dpt_layer_dims[i] = ld->ai[size_t(i)];
      }
    } else {
      set_err(err, "unsupported cut3r.head_type '" + head + "'");
      return Status::unsupported;
    }
  }
  if (!e.empty()) {
    set_err(err, e);
    return Status::format_error;
  }
  if (depth_mode != kDepthMode || conf_mode != kConfMode || pose_mode != kPoseMode) {
    set_err(err, "unsupported output modes (depth '" + depth_mode + "', conf '" + conf_mode +
                     "', pose '" + pose_mode + "')");
    return Status::unsupported;
  }
  // Informational (each tensor carries its own type), but a file of a newer policy is refused.
  if (weight_type != "f32" && weight_type != "f16" && weight_type != "q8_0") {
    set_err(err, "unsupported cut3r.weight_type '" + weight_type + "' (this build reads f32, f16, q8_0)");
    return Status::unsupported;
  }
  if (!validate_config(c, &e)) {
    set_err(err, "invalid GGUF model config: " + e);
    return Status::format_error;
  }
  *out = c;
  return Status::ok;
}

std::vector<int64_t> stored_shape(const TensorSpec& spec, GgmlType type) {
  const std::vector<int64_t>& s = spec.shape;
  if (spec.use == TensorUse::conv && type == GgmlType::q8_0 && s.size() == 4)
    return {s[0], s[2], s[3], s[1]};
  return s;
}

Status validate_tensors(const GgufFile& f, const ModelConfig& cfg, std::string* err) {
  const std::vector<TensorSpec> want = expected_tensors(cfg);
  std::map<std::string, const TensorSpec*> by_name;
  for (const TensorSpec& s : want) by_name[s.name] = &s;
  for (const GgufTensor& t : f.tensors()) {
    const auto it = by_name.find(t.name);
    if (it == by_name.end()) {
      set_err(err,
              "unexpected tensor '" + t.name + "' " + shape_str(t.shape) + " in the GGUF file");
      return Status::model_mismatch;
    }
    const std::vector<int64_t> want_shape = stored_shape(*it->second, t.type);
    if (t.shape != want_shape) {
      set_err(err, "tensor '" + t.name + "' has shape " + shape_str(t.shape) + ", expected " +
                       shape_str(want_shape) +
                       (want_shape != it->second->shape ? " (Q8_0 convolution weights are tap-major)" : ""));
      return Status::model_mismatch;
    }
    if (t.type != GgmlType::f32 && it->second->use == TensorUse::param) {
      set_err(err, "tensor '" + t.name + "' has type " + ggml_type_name(t.type) +
                       "; norms, biases, tokens and transposed-conv weights must be f32");
      return Status::model_mismatch;
    }
  }
  for (const TensorSpec& s : want)
    if (!f.tensor(s.name)) {
      set_err(err, "missing tensor '" + s.name + "' (expected shape " + shape_str(s.shape) + ")");
      return Status::model_mismatch;
    }
  return Status::ok;
}

}  // namespace mut3r
