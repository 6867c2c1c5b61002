// Checkpoint reading, config derivation, GGUF I/O and the mut3r_convert tool.
#include <doctest/doctest.h>
#include <sys/wait.h>
#include <unistd.h>

#include <algorithm>
#include <cctype>
#include <cmath>
#include <cstdio>
#include <cstring>
#include <fstream>
#include <functional>
#include <map>
#include <memory>
#include <set>
#include <string>
#include <vector>

#include "convert.h"
#include "gguf.h"
#include "test_json.h"
#include "test_util.h"
#include "mut3r/io.h"
#include "mut3r/model_config.h"
#include "pth_reader.h"

using namespace mut3r;
using test::check_same_config;
using test::Json;
using test::load_json;

namespace {

const std::string kData = MUT3R_TEST_DATA;
const std::string kOut = MUT3R_TEST_OUT;
const char* const kModels[] = {"tiny-linear", "tiny-dpt"};

std::string golden(const std::string& m, const std::string& f) {
  return kData + "/golden/" + m + "/" + f;
}

using test::read_bytes;

void write_all(const std::string& path, const std::vector<uint8_t>& b) {
  std::ofstream f(path, std::ios::binary | std::ios::trunc);
  f.write(reinterpret_cast<const char*>(b.data()), std::streamsize(b.size()));
  REQUIRE(f.good());
}

using test::exists;

bool contains(const std::string& s, const std::string& sub) {
  return s.find(sub) != std::string::npos;
}

std::vector<int64_t> shape_of(const Json& a) {
  std::vector<int64_t> r;
  for (const Json& d : a.arr) r.push_back(d.i());
  return r;
}

// --- writers for synthetic archives ---
struct ZipWriter {
  std::vector<uint8_t> out;
  struct Entry {
    std::string name;
    uint32_t offset, size;
    uint16_t method;
  };
  std::vector<Entry> cd;
  void u16(std::vector<uint8_t>* v, uint32_t x) {
    v->push_back(uint8_t(x));
    v->push_back(uint8_t(x >> 8));
  }
  void u32(std::vector<uint8_t>* v, uint32_t x) {
    u16(v, x & 0xffff);
    u16(v, x >> 16);
  }
  void add(const std::string& name, const std::vector<uint8_t>& data, uint16_t method = 0) {
    cd.push_back(Entry{name, uint32_t(out.size()), uint32_t(data.size()), method});
    u32(&out, 0x04034b50);
    u16(&out, 20);
    u16(&out, 0);
    u16(&out, method);
    u32(&out, 0);  // time, date
    u32(&out, 0);  // crc (not checked by the reader)
    u32(&out, uint32_t(data.size()));
    u32(&out, uint32_t(data.size()));
    u16(&out, uint32_t(name.size()));
    u16(&out, 0);
    out.insert(out.end(), name.begin(), name.end());
    out.insert(out.end(), data.begin(), data.end());
  }
  // zip64: sizes and offsets of the central directory go to zip64 extra fields.
  std::vector<uint8_t> finish(bool zip64 = false) {
    const uint32_t cd_off = uint32_t(out.size());
    for (const Entry& e : cd) {
      u32(&out, 0x02014b50);
      u16(&out, 45);
      u16(&out, 45);
      u16(&out, 0);
      u16(&out, e.method);
      u32(&out, 0);
      u32(&out, 0);
      u32(&out, zip64 ? 0xFFFFFFFFu : e.size);
      u32(&out, zip64 ? 0xFFFFFFFFu : e.size);
      u16(&out, uint32_t(e.name.size()));
      u16(&out, zip64 ? 28 : 0);
      u16(&out, 0);
      u16(&out, 0);
      u16(&out, 0);
      u32(&out, 0);
      u32(&out, zip64 ? 0xFFFFFFFFu : e.offset);
      out.insert(out.end(), e.name.begin(), e.name.end());
      if (zip64) {
        u16(&out, 1);
        u16(&out, 24);
        for (uint32_t v : {e.size, e.size, e.offset}) {
          u32(&out, v);
          u32(&out, 0);
        }
      }
    }
    const uint32_t cd_size = uint32_t(out.size()) - cd_off;
    u32(&out, 0x06054b50);
    u16(&out, 0);
    u16(&out, 0);
    u16(&out, uint32_t(cd.size()));
    u16(&out, uint32_t(cd.size()));
    u32(&out, cd_size);
    u32(&out, cd_off);
    u16(&out, 0);
    return out;
  }
};

struct Pickle {
  std::vector<uint8_t> b;
  Pickle& op(uint8_t c) {
    b.push_back(c);
    return *this;
  }
  Pickle& raw(const std::string& s) {
    b.insert(b.end(), s.begin(), s.end());
    return *this;
  }
  Pickle& proto() { return op(0x80).op(2); }
  Pickle& str(const std::string& s) {
    op('X');
    for (int k = 0; k < 4; ++k) op(uint8_t(s.size() >> (8 * k)));
    return raw(s);
  }
  Pickle& i(int32_t v) {
    op('J');
    for (int k = 0; k < 4; ++k) op(uint8_t(uint32_t(v) >> (8 * k)));
    return *this;
  }
  Pickle& glob(const std::string& m, const std::string& n) {
    return op('c').raw(m + "\n" + n + "\n");
  }
  Pickle& mark() { return op('('); }
  Pickle& tuple() { return op('t'); }
  Pickle& put(uint8_t k) { return op('q').op(k); }
  Pickle& get(uint8_t k) { return op('h').op(k); }
  Pickle& reduce() { return op('R'); }
  Pickle& ordered_dict() { return glob("collections", "OrderedDict").op(')').reduce(); }
  // _rebuild_tensor_v2(<storage on the stack built by `storage`>, offset, size, stride, False, {})
  Pickle& tensor(const std::function<void(Pickle&)>& storage, int offset,
                 const std::vector<int>& size, const std::vector<int>& stride) {
    glob("torch._utils", "_rebuild_tensor_v2").mark();
    storage(*this);
    i(offset).mark();
    for (int s : size) i(s);
    tuple().mark();
    for (int s : stride) i(s);
    tuple().op(0x89).ordered_dict().tuple().reduce();
    return *this;
  }
  static std::function<void(Pickle&)> persid(const std::string& type, const std::string& key,
                                             int numel) {
    return [=](Pickle& p) {
      p.mark().str("storage").glob("torch", type).str(key).str("cpu").i(numel).tuple().op('Q');
    };
  }
};

std::vector<uint8_t> floats(const std::vector<float>& v) {
  std::vector<uint8_t> b(v.size() * 4);
  std::memcpy(b.data(), v.data(), b.size());
  return b;
}

// A checkpoint exercising what the golden files do not: "archive/" prefix, "module." keys,
// a strided view with an offset, f16 / f64 storages, an aliased storage fetched from the memo,
// _rebuild_parameter, and protocol-4 opcodes.
std::vector<uint8_t> synthetic_pth(const std::string& ctor, bool zip64 = false) {
  Pickle p;
  p.proto().op('}').mark();
  p.str("model").ordered_dict().mark();
  // a: storage 0 (12 floats), offset 2, size (2, 3), stride (1, 2): a[i][j] = 2 + i + 2 j.
  p.str("module.a")
      .tensor(
          [](Pickle& q) {
            Pickle::persid("FloatStorage", "0", 12)(q);
            q.put(7);
          },
          2, {2, 3}, {1, 2});
  // b: f16 storage.
  p.str("module.b").tensor(Pickle::persid("HalfStorage", "1", 4), 0, {4}, {1});
  // c: the whole of storage 0 again, taken from the memo (an alias).
  p.str("module.c").tensor([](Pickle& q) { q.get(7); }, 0, {3, 4}, {4, 1});
  // d: a parameter around an f64 tensor.
  p.str("module.d").glob("torch._utils", "_rebuild_parameter").mark();
  p.tensor(Pickle::persid("DoubleStorage", "2", 1), 0, {1}, {1});
  p.op(0x88).ordered_dict().tuple().reduce();
  // e: bf16, via SHORT_BINUNICODE key and STACK_GLOBAL.
  p.op(0x8c).op(8).raw("module.e");
  p.glob("torch._utils", "_rebuild_tensor_v2").mark();
  p.mark()
      .str("storage")
      .op(0x8c)
      .op(5)
      .raw("torch")
      .op(0x8c)
      .op(15)
      .raw("BFloat16Storage")
      .op(0x93);
  p.str("3").str("cpu").i(2).tuple().op('Q');
  p.i(0).i(2).op(0x85).i(1).op(0x85).op(0x89).op('}').tuple().reduce();
  p.op('u');
  p.str("args").glob("argparse", "Namespace").op(')').op(0x81);
  p.op('}').mark().str("model").str(ctor).str("seed").i(0).op('u').op('b');
  p.str("epoch").i(3);
  p.op('u').op('.');

  ZipWriter z;
  z.add("archive/data.pkl", p.b);
  z.add("archive/byteorder", {'l', 'i', 't', 't', 'l', 'e'});
  z.add("archive/data/0", floats({0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11}));
  z.add("archive/data/1", {0x00, 0x3c, 0x00, 0xc0, 0x00, 0x38, 0xff, 0x7b});  // 1 -2 0.5 65504
  const double d = 1.5;
  std::vector<uint8_t> db(8);
  std::memcpy(db.data(), &d, 8);
  z.add("archive/data/2", db);
  z.add("archive/data/3", {0x80, 0x3f, 0x40, 0xc0});  // bf16 1.0, -3.0
  z.add("archive/version", {'3', '\n'});
  return z.finish(zip64);
}

// A zip holding `pkl` as model/data.pkl plus one 16-float storage "0".
std::vector<uint8_t> zip_with_pickle(const std::vector<uint8_t>& pkl) {
  ZipWriter z;
  z.add("model/data.pkl", pkl);
  z.add("model/data/0", floats(std::vector<float>(16, 1.0f)));
  z.add("model/version", {'3'});
  return z.finish();
}

Status open_bytes(const std::vector<uint8_t>& b, PthCheckpoint* ck, std::string* err) {
  return ck->open_memory(b.data(), b.size(), err);
}

int run(const std::string& cmd) {
  const int rc = std::system((cmd + " >/dev/null 2>&1").c_str());
  return WIFEXITED(rc) ? WEXITSTATUS(rc) : -1;
}

// The config of the released 512 DPT / 224 linear checkpoints (stated by hand in the library).
ModelConfig released(HeadType head) { return released_model_config(head); }


std::vector<CheckpointTensorInfo> infos_of(const PthCheckpoint& ck) {
  std::vector<CheckpointTensorInfo> v;
  for (const PthTensor& t : ck.tensors) v.push_back({t.name, t.shape});
  return v;
}

// Copies a GGUF file's metadata and tensors into a writer (tensor data stays in `f`).
void copy_into(const GgufFile& f, GgufWriter* w, const std::string& skip = "") {
  for (const auto& kv : f.values())
    if (kv.first != "general.alignment") w->set(kv.first, kv.second);
  for (const GgufTensor& t : f.tensors())
    if (t.name != skip) w->add_tensor(t.name, t.type, t.shape, t.data, t.nbytes);
}

}  // namespace

// =============================================================================================
// .pth reading

TEST_CASE("golden checkpoints parse: constructor, tensors, shapes, aliases") {
  for (const char* m : kModels) {
    const std::string model = m;
    CAPTURE(model);
    PthCheckpoint ck;
    std::string err;
    REQUIRE_MESSAGE(ck.open(golden(m, "model.pth"), &err) == Status::ok, err);
    const Json cfg = load_json(golden(m, "config.json"));
    CHECK(ck.constructor() == cfg["constructor"].str);
    CHECK(ck.args_type() == cfg["checkpoint"]["args_class"].str);
    CHECK(ck.prefix() == "model/");
    CHECK(ck.has_epoch());
    CHECK(ck.epoch() == 0);
    CHECK(ck.stripped_module_prefixes() == 0);

    const Json tj = load_json(golden(m, "tensors.json"));
    REQUIRE(ck.tensors.size() == tj.arr.size());
    CHECK(int64_t(ck.tensors.size()) == cfg["checkpoint"]["num_tensors"].i());
    std::set<int> storages;
    size_t aliases = 0;
    for (size_t k = 0; k < tj.arr.size(); ++k) {
      const PthTensor& t = ck.tensors[k];
      CAPTURE(t.name);
      CHECK(t.name == tj[k][0].str);
      CHECK(t.shape == shape_of(tj[k][1]));
      CHECK(t.contiguous());
      CHECK(ck.f32_bytes(t) != nullptr);
      storages.insert(t.storage);
      if (tj[k].arr.size() == 3) {
        ++aliases;
        const PthTensor* other = ck.find(tj[k][2].str);
        REQUIRE(other);
        CHECK(other->storage == t.storage);
        std::vector<float> a, b;
        REQUIRE(ck.to_f32(t, &a, &err) == Status::ok);
        REQUIRE(ck.to_f32(*other, &b, &err) == Status::ok);
        CHECK(a == b);
      }
    }
    CHECK(int64_t(storages.size()) == cfg["checkpoint"]["num_unique_storages"].i());
    CHECK(aliases == (std::string(m) == "tiny-dpt" ? 12u : 0u));
  }
}

TEST_CASE("golden checkpoint values: pose_retriever.mem and the initial state") {
  for (const char* m : kModels) {
    const std::string model = m;
    CAPTURE(model);
    PthCheckpoint ck;
    std::string err;
    REQUIRE(ck.open(golden(m, "model.pth"), &err) == Status::ok);
    NpyArray mem;
    REQUIRE(npy_read(golden(m, "inter/init_mem.npy"), &mem, &err) == Status::ok);
    const PthTensor* t = ck.find("pose_retriever.mem");
    REQUIRE(t);
    CHECK(t->shape == mem.shape);
    std::vector<float> v;
    REQUIRE(ck.to_f32(*t, &v, &err) == Status::ok);
    CHECK(v == mem.data);  // bitwise

    // init_state = decoder_embed_state(register_tokens.weight)
    NpyArray st;
    REQUIRE(npy_read(golden(m, "inter/init_state.npy"), &st, &err) == Status::ok);
    std::vector<float> r, w, b;
    REQUIRE(ck.to_f32(*ck.find("register_tokens.weight"), &r, &err) == Status::ok);
    REQUIRE(ck.to_f32(*ck.find("decoder_embed_state.weight"), &w, &err) == Status::ok);
    REQUIRE(ck.to_f32(*ck.find("decoder_embed_state.bias"), &b, &err) == Status::ok);
    const int64_t S = ck.find("register_tokens.weight")->shape[0];
    const int64_t Ce = ck.find("register_tokens.weight")->shape[1];
    const int64_t Cd = int64_t(b.size());
    REQUIRE(int64_t(st.data.size()) == S * Cd);
    double worst = 0;
    for (int64_t s = 0; s < S; ++s)
      for (int64_t o = 0; o < Cd; ++o) {
        double acc = b[size_t(o)];
        for (int64_t i = 0; i < Ce; ++i)
          acc += double(w[size_t(o * Ce + i)]) * r[size_t(s * Ce + i)];
        worst = std::max(worst, std::fabs(acc - st.data[size_t(s * Cd + o)]));
      }
    CHECK(worst < 1e-5);
  }
}

TEST_CASE("synthetic checkpoint: prefix, module., strides, offsets, f16/bf16/f64, memo alias") {
  const std::vector<uint8_t> bytes = synthetic_pth("X(Y())");
  PthCheckpoint ck;
  std::string err;
  REQUIRE_MESSAGE(open_bytes(bytes, &ck, &err) == Status::ok, err);
  CHECK(ck.prefix() == "archive/");
  CHECK(ck.constructor() == "X(Y())");
  CHECK(ck.args_type() == "argparse.Namespace");
  CHECK(ck.epoch() == 3);
  CHECK(ck.stripped_module_prefixes() == 5);
  REQUIRE(ck.tensors.size() == 5);

  const PthTensor* a = ck.find("a");
  REQUIRE(a);
  CHECK(a->shape == std::vector<int64_t>{2, 3});
  CHECK(!a->contiguous());
  CHECK(ck.f32_bytes(*a) == nullptr);
  std::vector<float> v;
  REQUIRE(ck.to_f32(*a, &v, &err) == Status::ok);
  CHECK(v == std::vector<float>{2, 4, 6, 3, 5, 7});

  std::vector<float> h;
  REQUIRE(ck.to_f32(*ck.find("b"), &h, &err) == Status::ok);
  CHECK(h == std::vector<float>{1.0f, -2.0f, 0.5f, 65504.0f});

  const PthTensor* c = ck.find("c");
  REQUIRE(c);
  CHECK(c->storage == a->storage);
  CHECK(c->contiguous());
  REQUIRE(ck.f32_bytes(*c) != nullptr);
  REQUIRE(ck.to_f32(*c, &v, &err) == Status::ok);
  CHECK(v[11] == 11.0f);

  REQUIRE(ck.to_f32(*ck.find("d"), &v, &err) == Status::ok);
  CHECK(v == std::vector<float>{1.5f});
  REQUIRE(ck.to_f32(*ck.find("e"), &v, &err) == Status::ok);
  CHECK(v == std::vector<float>{1.0f, -3.0f});

  // The same archive with zip64 extra fields in its central directory.
  {
    const std::vector<uint8_t> z64 = synthetic_pth("X(Y())", true);
    PthCheckpoint ck64;
    REQUIRE_MESSAGE(open_bytes(z64, &ck64, &err) == Status::ok, err);
    REQUIRE(ck64.tensors.size() == 5);
    std::vector<float> w;
    REQUIRE(ck64.to_f32(*ck64.find("a"), &w, &err) == Status::ok);
    CHECK(w == std::vector<float>{2, 4, 6, 3, 5, 7});
    std::vector<uint8_t> cut(z64.begin(), z64.end());
    cut[cut.size() - 22 - 7] ^= 0x40;  // the last entry's zip64 offset, +16 KiB: past the end
    PthCheckpoint bad64;
    CHECK(open_bytes(cut, &bad64, &err) != Status::ok);
  }

  // An edited view is re-checked against its storage before any read.
  PthTensor bad = *c;
  bad.shape = {4, 4};
  bad.stride = {4, 1};
  CHECK(ck.to_f32(bad, &v, &err) != Status::ok);
  CHECK(contains(err, "storage"));
  CHECK(ck.f32_bytes(bad) == nullptr);

  // Every truncation and every single-byte corruption fails cleanly or parses, and never reads
  // past the end (the bytes end at an inaccessible page).
  test::GuardedBlob guarded(bytes.size());
  for (size_t n = 0; n < bytes.size(); ++n) {
    PthCheckpoint x;
    CHECK(x.open_memory(guarded.place(bytes.data(), n, 1), n, &err) != Status::ok);
  }
  for (size_t k = 0; k < bytes.size(); ++k) {
    for (uint8_t val : {uint8_t(0x00), uint8_t(0xff), uint8_t(bytes[k] ^ 0x01)}) {
      uint8_t* bad_bytes = guarded.place(bytes.data(), bytes.size(), 1);
      bad_bytes[k] = val;
      PthCheckpoint x;
      std::string e2;
      if (x.open_memory(bad_bytes, bytes.size(), &e2) == Status::ok) {
        for (const PthTensor& t : x.tensors) {
          std::vector<float> out;
          (void)x.to_f32(t, &out, &e2);
        }
      } else {
        CHECK(!e2.empty());
      }
    }
  }
}

TEST_CASE("pth errors: missing, truncated, bad zip, bad pickle") {
  std::string err;
  {
    PthCheckpoint ck;
    CHECK(ck.open(kOut + "/convert-does-not-exist.pth", &err) == Status::io_error);
    CHECK(contains(err, "does-not-exist.pth"));
  }
  const std::vector<uint8_t> good = read_bytes(golden("tiny-linear", "model.pth"));
  {  // first half of the file
    const std::string half = kOut + "/convert-truncated.pth";
    write_all(half, std::vector<uint8_t>(good.begin(), good.begin() + long(good.size() / 2)));
    PthCheckpoint ck;
    CHECK(ck.open(half, &err) == Status::format_error);
    CHECK(contains(err, "truncated"));
  }
  {  // wrong magic everywhere: the end-of-directory signature is gone
    std::vector<uint8_t> b = good;
    for (size_t k = b.size() - 21; k-- > b.size() - 120;)
      if (b[k] == 'P' && b[k + 1] == 'K' && b[k + 2] == 5 && b[k + 3] == 6) b[k] = 'X';
    PthCheckpoint ck;
    CHECK(open_bytes(b, &ck, &err) == Status::format_error);
    CHECK(contains(err, "zip"));
    const std::vector<uint8_t> text = {'h', 'e', 'l', 'l', 'o', ' ', 'w', 'o', 'r', 'l', 'd', '!',
                                       ' ', 'n', 'o', 't', ' ', 'a', ' ', 'z', 'i', 'p', '.', '.'};
    CHECK(open_bytes(text, &ck, &err) == Status::format_error);
    CHECK(contains(err, "not a zip"));
    std::vector<uint8_t> c = good;  // the first local header's magic
    c[0] = 'X';
    CHECK(open_bytes(c, &ck, &err) == Status::format_error);
    CHECK(contains(err, "local header"));
  }
  std::vector<ZipEntry> entries;
  REQUIRE(zip_read_directory(good.data(), good.size(), &entries, &err) == Status::ok);
  const ZipEntry* pkl = nullptr;
  for (const ZipEntry& e : entries)
    if (e.name == "model/data.pkl") pkl = &e;
  REQUIRE(pkl);
  {  // a corrupted opcode right after PROTO
    std::vector<uint8_t> b = good;
    b[pkl->data_offset + 2] = 0xff;
    PthCheckpoint ck;
    CHECK(open_bytes(b, &ck, &err) != Status::ok);
    CHECK(contains(err, "data.pkl"));
    CHECK(contains(err, "opcode"));
  }
  {  // the length of the first string blown up
    std::vector<uint8_t> b = good;
    REQUIRE(b[pkl->data_offset + 6] == 'X');
    b[pkl->data_offset + 10] = 0x7f;
    PthCheckpoint ck;
    CHECK(open_bytes(b, &ck, &err) == Status::format_error);
    CHECK(contains(err, "truncated pickle"));
  }
  {  // a compressed entry
    ZipWriter z;
    z.add("model/data.pkl", {0x80, 2, '}', '.'}, 8);
    const std::vector<uint8_t> b = z.finish();
    PthCheckpoint ck;
    CHECK(open_bytes(b, &ck, &err) == Status::unsupported);
    CHECK(contains(err, "model/data.pkl"));
    CHECK(contains(err, "compressed"));
  }
  {  // no data.pkl
    ZipWriter z;
    z.add("model/other", {1, 2, 3});
    const std::vector<uint8_t> b = z.finish();
    PthCheckpoint ck;
    CHECK(open_bytes(b, &ck, &err) == Status::format_error);
    CHECK(contains(err, "data.pkl"));
  }
}

TEST_CASE("pickle VM errors") {
  struct Case {
    const char* what;
    std::vector<uint8_t> pkl;
    const char* message;
  };
  auto P = [](const Pickle& p) { return p.b; };
  const std::function<void(Pickle&)> st16 = Pickle::persid("FloatStorage", "0", 16);
  std::vector<Case> cases = {
      {"underflow", {0x80, 2, 's', '.'}, "underflow"},
      {"memo miss", {0x80, 2, 'h', 99, '.'}, "memo key 99"},
      {"no stop", {0x80, 2, '}'}, "truncated"},
      {"unknown opcode", {0x80, 2, 'I', '1', '\n', '.'}, "opcode"},
      {"top level list", {0x80, 2, ']', '.'}, "top level"},
      {"no model", P(Pickle().proto().op('}').str("epoch").i(1).op('s').op('.')), "'model'"},
      {"not a tensor",
       P(Pickle().proto().op('}').str("model").op('}').str("w").i(1).op('s').op('s').op('.')),
       "not a tensor"},
      {"storage missing",
       P(Pickle()
             .proto()
             .op('}')
             .str("model")
             .op('}')
             .str("w")
             .tensor(Pickle::persid("FloatStorage", "9", 4), 0, {4}, {1})
             .op('s')
             .op('s')
             .op('.')),
       "model/data/9"},
      {"storage too big",
       P(Pickle()
             .proto()
             .op('}')
             .str("model")
             .op('}')
             .str("w")
             .tensor(Pickle::persid("FloatStorage", "0", 17), 0, {17}, {1})
             .op('s')
             .op('s')
             .op('.')),
       "record holds only"},
      {"offset out of range",
       P(Pickle()
             .proto()
             .op('}')
             .str("model")
             .op('}')
             .str("w")
             .tensor(st16, 10, {8}, {1})
             .op('s')
             .op('s')
             .op('.')),
       "reaches element"},
      {"huge size",
       P(Pickle()
             .proto()
             .op('}')
             .str("model")
             .op('}')
             .str("w")
             .tensor(st16, 0, {1 << 30, 1 << 30}, {1, 1})
             .op('s')
             .op('s')
             .op('.')),
       "storage"},
      {"unknown storage type",
       P(Pickle()
             .proto()
             .op('}')
             .str("model")
             .op('}')
             .str("w")
             .tensor(Pickle::persid("QuantumStorage", "0", 4), 0, {4}, {1})
             .op('s')
             .op('s')
             .op('.')),
       "storage type"},
      {"bad persistent id", P(Pickle().proto().str("x").op('Q').op('.')), "persistent id"},
      {"duplicate tensor",
       P(Pickle()
             .proto()
             .op('}')
             .str("model")
             .op('}')
             .mark()
             .str("module.w")
             .tensor(st16, 0, {4}, {1})
             .str("w")
             .tensor(st16, 0, {4}, {1})
             .op('u')
             .op('s')
             .op('.')),
       "twice"},
  };
  {  // 200000 nested lists: no recursion anywhere (the result is refused: not a dict)
    std::vector<uint8_t> deep = {0x80, 2};
    deep.insert(deep.end(), 200000, ']');
    deep.insert(deep.end(), 199999, 'a');
    deep.push_back('.');
    cases.push_back({"deep nesting", deep, "top level"});
  }
  {  // copies of one big tuple: the container budget stops it
    Pickle p;
    p.proto().glob("builtins", "list").put(0).mark().mark();
    for (int k = 0; k < 1000; ++k) p.op('N');
    p.tuple().op(0x85).put(1);
    for (int k = 0; k < 20000; ++k) p.get(0).get(1).reduce().op('0');
    p.op('.');
    cases.push_back({"copy bomb", p.b, "too large"});
  }
  {  // a chain of 100000 objects built by calling the previous one, named in the message
    Pickle p;
    p.proto().op('}').str("model").glob("x", "y");
    for (int k = 0; k < 100000; ++k) p.op(')').reduce();
    p.op('s').op('.');
    cases.push_back({"call chain", p.b, "x.y"});
  }
  {  // more MARKs than the VM accepts
    std::vector<uint8_t> marks = {0x80, 2};
    marks.insert(marks.end(), (1 << 20) + 10, '(');
    cases.push_back({"too many marks", marks, "MARK"});
  }
  for (const Case& c : cases) {
    const std::string what = c.what;
    CAPTURE(what);
    const std::vector<uint8_t> z = zip_with_pickle(c.pkl);
    PthCheckpoint ck;
    std::string err;
    CHECK(open_bytes(z, &ck, &err) != Status::ok);
    CHECK_MESSAGE(contains(err, c.message), err);
  }
  {  // unknown globals are opaque objects, not errors
    Pickle p;
    p.proto().op('}').str("model").op('}').op('s');
    p.str("args").glob("some.module", "Thing").mark().i(1).str("x").tuple().reduce();
    p.op('}').str("model").str("ctor").op('s').op('b').op('s');
    p.str("epoch").glob("numpy.core.multiarray", "scalar").op(')').reduce().op('s').op('.');
    PthCheckpoint ck;
    std::string err;
    REQUIRE_MESSAGE(open_bytes(zip_with_pickle(p.b), &ck, &err) == Status::ok, err);
    CHECK(ck.tensors.empty());
    CHECK(ck.constructor() == "ctor");
    CHECK(ck.args_type() == "some.module.Thing");
    CHECK(!ck.has_epoch());
  }
}

// =============================================================================================
// Config

TEST_CASE("derived configs equal config.json") {
  for (const char* m : kModels) {
    const std::string model = m;
    CAPTURE(model);
    PthCheckpoint ck;
    std::string err;
    REQUIRE(ck.open(golden(m, "model.pth"), &err) == Status::ok);
    ConversionPlan plan;
    REQUIRE_MESSAGE(plan_conversion(infos_of(ck), ck.constructor(), &plan, &err) == Status::ok,
                    err);
    const ModelConfig& c = plan.cfg;
    const Json j = load_json(golden(m, "config.json"));
    const Json& a = j["arch"];
    CHECK(c.patch_size == j["image"]["patch_size"].i());
    CHECK(c.enc_dim == a["enc_embed_dim"].i());
    CHECK(c.enc_depth == a["enc_depth"].i());
    CHECK(c.enc_heads == a["enc_num_heads"].i());
    CHECK(c.enc_head_dim() == a["enc_head_dim"].i());
    CHECK(c.dec_dim == a["dec_embed_dim"].i());
    CHECK(c.dec_depth == a["dec_depth"].i());
    CHECK(c.dec_heads == a["dec_num_heads"].i());
    CHECK(c.dec_head_dim() == a["dec_head_dim"].i());
    CHECK(c.state_heads == a["state_dec_num_heads"].i());
    CHECK(c.state_heads == 2);
    CHECK(c.state_head_dim() == a["state_head_dim"].i());
    CHECK(c.state_size == a["state_size"].i());
    CHECK(c.state_pos_width == a["state_pos_width"].i());
    CHECK(c.mem_size == a["local_mem_size"].i());
    CHECK(c.mem_dim == a["pose_retriever"]["dim"].i());
    CHECK(c.mem_heads == a["pose_retriever"]["num_heads"].i());
    CHECK(c.mem_depth == a["pose_retriever"]["depth"].i());
    CHECK(c.mlp_ratio == a["mlp_ratio"].i());
    CHECK(c.ln_eps == float(a["layer_norm_eps"].num));
    CHECK(c.rope_base == float(a["rope_base"].num));
    CHECK(c.rope_f0 == float(a["rope_F0"].num));
    CHECK(c.final_transform_blocks == a["final_transform"]["blocks"].i());
    CHECK(c.final_transform_heads == a["final_transform"]["num_heads"].i());
    CHECK(c.pose_mlp_hidden == 4 * c.dec_dim);
    CHECK(c.constructor == j["constructor"].str);
    CHECK((c.head_type == HeadType::dpt ? "dpt" : "linear") == a["head_type"].str);
    if (c.head_type == HeadType::dpt) {
      CHECK(c.dpt_feature_dim == a["dpt"]["feature_dim"].i());
      CHECK(c.dpt_feature_dim == 32);
      CHECK(c.dpt_last_dim == a["dpt"]["last_dim"].i());
      CHECK(c.dpt_last_dim == 16);
      for (int k = 0; k < 4; ++k)
        CHECK(c.dpt_layer_dims[k] == a["dpt"]["layer_dims"][size_t(k)].i());
      CHECK(c.dpt_layer_dims[3] == 40);
      CHECK(c.train_size == 80);
      CHECK(plan.unused.size() == 54);
    } else {
      CHECK(c.linear_hidden == 4 * c.dec_dim);
      CHECK(c.train_size == 64);
      CHECK(plan.unused.size() == 30);
    }
    // expected_tensors() is the checkpoint list minus the unused ones, in checkpoint order.
    const Json tj = load_json(golden(m, "tensors.json"));
    std::vector<std::string> want;
    for (const Json& e : tj.arr) {
      const std::string g = gguf_name_from_torch(e[0].str);
      if (!g.empty()) want.push_back(g);
    }
    const std::vector<TensorSpec> ex = expected_tensors(c);
    REQUIRE(ex.size() == want.size());
    for (size_t k = 0; k < ex.size(); ++k) {
      CHECK(ex[k].name == want[k]);
      CHECK(ex[k].name.size() <= 63);
      CHECK(gguf_name_from_torch(torch_name_from_gguf(ex[k].name)) == ex[k].name);
    }
  }
}

TEST_CASE("released checkpoints: defaults, key counts, parameter counts, name lengths") {
  const std::string dpt_ctor =
      "ARCroco3DStereo(ARCroco3DStereoConfig(freeze='encoder', state_size=768, state_pe='2d', "
      "pos_embed='RoPE100', rgb_head=True, pose_head=True, patch_embed_cls='ManyAR_PatchEmbed', "
      "img_size=(512, 512), head_type='dpt', output_mode='pts3d+pose', depth_mode=('exp', -inf, "
      "inf), conf_mode=('exp', 1, inf), pose_mode=('exp', -inf, inf), enc_embed_dim=1024, "
      "enc_depth=24, enc_num_heads=16, dec_embed_dim=768, dec_depth=12, dec_num_heads=12, "
      "landscape_only=False))";
  const std::string lin_ctor =
      "ARCroco3DStereo(ARCroco3DStereoConfig(freeze='encoder', state_size=768, state_pe='2d', "
      "pos_embed='RoPE100', rgb_head=True, pose_head=True,  img_size=(224, 224), "
      "head_type='linear', output_mode='pts3d+pose', depth_mode=('exp', -inf, inf), "
      "conf_mode=('exp', 1, inf), pose_mode=('exp', -inf, inf), enc_embed_dim=1024, "
      "enc_depth=24, enc_num_heads=16, dec_embed_dim=768, dec_depth=12, dec_num_heads=12))";
  struct R {
    HeadType head;
    const std::string* ctor;
    size_t keys;
    int64_t params;
  } rs[] = {{HeadType::dpt, &dpt_ctor, 1248, 793307858},
            {HeadType::linear, &lin_ctor, 1056, 748443655}};
  for (const R& r : rs) {
    ModelConfig want = released(r.head);
    std::vector<CheckpointTensorInfo> t;
    for (const TensorSpec& s : expected_tensors(want))
      t.push_back({torch_name_from_gguf(s.name), s.shape});
    for (const TensorSpec& s : unused_tensors(want, 2)) t.push_back({s.name, s.shape});
    CHECK(t.size() == r.keys);
    int64_t params = 0;
    std::set<std::string> distinct;
    for (const CheckpointTensorInfo& x : t) {
      int64_t n = 1;
      for (int64_t d : x.shape) n *= d;
      if (x.name.find(".scratch.layer_rn.") == std::string::npos) params += n;  // aliases
      CHECK(gguf_name_from_torch(x.name).size() <= 63);
      distinct.insert(x.name);
    }
    CHECK(distinct.size() == t.size());
    CHECK(params == r.params);
    ConversionPlan plan;
    std::string err;
    REQUIRE_MESSAGE(plan_conversion(t, *r.ctor, &plan, &err) == Status::ok, err);
    want.constructor = *r.ctor;
    check_same_config(plan.cfg, want);
    CHECK(plan.cfg.state_heads == 16);  // default: not in the constructor
    CHECK(plan.cfg.mem_size == 256);
    CHECK(plan.cfg.state_head_dim() == 48);
    CHECK(plan.cfg.mem_heads == 12);
    CHECK(plan.cfg.final_transform_heads == 12);
  }
}

TEST_CASE("constructor parsing and refusals") {
  PthCheckpoint ck;
  std::string err;
  REQUIRE(ck.open(golden("tiny-dpt", "model.pth"), &err) == Status::ok);
  const std::vector<CheckpointTensorInfo> t = infos_of(ck);
  const std::string base = ck.constructor();
  auto with = [&](const std::string& from, const std::string& to) {
    std::string s = base;
    const size_t p = s.find(from);
    REQUIRE_MESSAGE(p != std::string::npos, from);
    return s.replace(p, from.size(), to);
  };
  ConversionPlan plan;
  // Spaces removed (what load_model does) and float('inf') parse the same.
  std::string nospace;
  for (char c : base)
    if (c != ' ') nospace += c;
  CHECK(plan_conversion(t, nospace, &plan, &err) == Status::ok);
  CHECK(plan_conversion(t, with("-inf, inf), conf", "float('-inf'), float('inf')), conf"), &plan,
                        &err) == Status::ok);
  CHECK(plan_conversion(t, with("img_size=(80, 80)", "img_size=80"), &plan, &err) == Status::ok);
  CHECK(plan.cfg.train_size == 80);
  // state_dec_num_heads absent -> 16 heads of width 2: refused by the RoPE check.
  CHECK(plan_conversion(t, with("state_dec_num_heads=2, ", ""), &plan, &err) != Status::ok);
  CHECK(contains(err, "state decoder"));
  CHECK(contains(err, "16"));
  struct Bad {
    const char* from;
    const char* to;
    const char* message;
  } bad[] = {
      {"state_pe='2d'", "state_pe='1d'", "state_pe"},
      {"output_mode='pts3d+pose'", "output_mode='pts3d'", "output_mode"},
      {"depth_mode=('exp', -inf, inf)", "depth_mode=('linear', -inf, inf)", "depth_mode"},
      {"conf_mode=('exp', 1, inf)", "conf_mode=('exp', 0, inf)", "conf_mode"},
      {"pose_mode=('exp', -inf, inf)", "pose_mode=('exp', 0, inf)", "pose_mode"},
      {"rgb_head=True", "rgb_head=False", "rgb_head"},
      {"pose_head=True, ", "", "pose_head"},
      {"pos_embed='RoPE100'", "pos_embed='cosine'", "pos_embed"},
      {"head_type='dpt'", "head_type='linear'", "head_type='linear'"},
      {"head_type='dpt'", "head_type='fancy'", "head_type"},
      {"enc_num_heads=4", "enc_num_heads=32", "encoder head width"},
      {"dec_num_heads=4", "dec_num_heads=3", "not divisible"},
      {"enc_embed_dim=64", "enc_embed_dim=128", "enc_embed_dim=128"},
      {"local_mem_size=8", "local_mem_size=9", "local_mem_size"},
      {"freeze='encoder'", "mystery=1", "mystery"},
      {"ARCroco3DStereo(", "Other(", "unsupported constructor"},
      {"landscape_only=False))", "landscape_only=False)", "parse"},
  };
  for (const Bad& b : bad) {
    const std::string to = b.to;
    CAPTURE(to);
    const Status s = plan_conversion(t, with(b.from, b.to), &plan, &err);
    CHECK(s != Status::ok);
    CHECK_MESSAGE(contains(err, b.message), err);
  }
  CHECK(plan_conversion(t, "", &plan, &err) != Status::ok);
  CHECK(contains(err, "constructor"));
  // The dec-head count also sets the retriever and final_transform heads.
  REQUIRE(plan_conversion(t, with("dec_num_heads=4", "dec_num_heads=8"), &plan, &err) ==
          Status::ok);
  CHECK(plan.cfg.dec_heads == 8);
  CHECK(plan.cfg.mem_heads == 8);
  CHECK(plan.cfg.final_transform_heads == 8);
  CHECK(plan.cfg.state_heads == 2);
}

TEST_CASE("tensor set checks: missing, extra, mis-shaped, duplicated") {
  for (const char* m : kModels) {
    const std::string model = m;
    CAPTURE(model);
    PthCheckpoint ck;
    std::string err;
    REQUIRE(ck.open(golden(m, "model.pth"), &err) == Status::ok);
    const std::vector<CheckpointTensorInfo> base = infos_of(ck);
    const std::string ctor = ck.constructor();
    ConversionPlan plan;
    for (const char* victim : {"dec_blocks.1.cross_attn.projk.bias", "head_rgb", "enc_norm.weight",
                               "pose_retriever.read_blocks.1.norm_y.weight"}) {
      std::string name = victim;
      if (name == "head_rgb")
        name = std::string(m) == "tiny-dpt" ? "downstream_head.dpt_rgb.head.4.bias"
                                            : "downstream_head.rgb_proj.fc2.weight";
      CAPTURE(name);
      std::vector<CheckpointTensorInfo> t;
      for (const auto& x : base)
        if (x.name != name) t.push_back(x);
      REQUIRE(t.size() + 1 == base.size());
      CHECK(plan_conversion(t, ctor, &plan, &err) == Status::model_mismatch);
      CHECK_MESSAGE(contains(err, "missing tensor '" + name + "'"), err);

      t = base;
      for (auto& x : t)
        if (x.name == name) x.shape.back() += 1;
      CHECK(plan_conversion(t, ctor, &plan, &err) == Status::model_mismatch);
      CHECK_MESSAGE(contains(err, "'" + name + "'"), err);
      CHECK(contains(err, "expected"));
    }
    // Unknown tensors, including look-alikes of the known-unused set.
    for (const char* extra :
         {"dec_blocks.0.attn.extra.weight", "enc_blocks_ray_map.2.norm1.weight",
          "masked_img_tokens", "downstream_head.dpt_self.scratch.layer_rn.4.weight",
          "dec_blocks.4.norm1.weight"}) {
      const std::string extra_name = extra;
      CAPTURE(extra_name);
      std::vector<CheckpointTensorInfo> t = base;
      t.push_back({extra, {64}});
      CHECK(plan_conversion(t, ctor, &plan, &err) == Status::model_mismatch);
      CHECK_MESSAGE(contains(err, extra), err);
    }
    {  // an unused tensor with the wrong shape
      std::vector<CheckpointTensorInfo> t = base;
      for (auto& x : t)
        if (x.name == "masked_ray_map_token") x.shape = {1, 65};
      CHECK(plan_conversion(t, ctor, &plan, &err) == Status::model_mismatch);
      CHECK(contains(err, "masked_ray_map_token"));
    }
    {  // a duplicated name
      std::vector<CheckpointTensorInfo> t = base;
      t.push_back(t[5]);
      CHECK(plan_conversion(t, ctor, &plan, &err) == Status::model_mismatch);
      CHECK(contains(err, t[5].name));
    }
    {  // a whole block missing from the state stream
      std::vector<CheckpointTensorInfo> t;
      for (const auto& x : base)
        if (x.name.compare(0, 19, "dec_blocks_state.3.") != 0) t.push_back(x);
      CHECK(plan_conversion(t, ctor, &plan, &err) == Status::model_mismatch);
      CHECK(contains(err, "dec_blocks_state"));
    }
  }
}

// =============================================================================================
// GGUF

TEST_CASE("GGUF round trip: metadata, tensors of each type, alignment") {
  std::vector<float> a(7 * 3), b(5);
  for (size_t k = 0; k < a.size(); ++k) a[k] = float(k) * 0.5f - 3;
  for (size_t k = 0; k < b.size(); ++k) b[k] = float(k);
  std::vector<uint8_t> h(2 * 64 * 2, 0x3c), q(34 * 4, 7);
  GgufWriter w;
  w.set_u32("x.u", 4000000000u);
  w.set_i32("x.i", -7);
  w.set_f32("x.f", 0.25f);
  w.set_bool("x.b", true);
  w.set_str("x.s", "hello \xe2\x9c\x93");
  w.set_arr_i32("x.a", {1, -2, 3});
  w.set_str("x.s", "replaced");
  w.add_tensor("a", GgmlType::f32, {7, 3}, a.data(), a.size() * 4);
  w.add_tensor("b.bias", GgmlType::f32, {5}, b.data(), b.size() * 4);
  w.add_tensor("h", GgmlType::f16, {2, 64}, h.data(), h.size());
  w.add_tensor("q", GgmlType::q8_0, {2, 64}, q.data(), q.size());
  const std::string path = kOut + "/convert-roundtrip.gguf";
  std::string err;
  REQUIRE_MESSAGE(w.write(path, &err) == Status::ok, err);
  CHECK(!exists(path + ".tmp"));

  GgufFile f;
  REQUIRE_MESSAGE(f.open(path, &err) == Status::ok, err);
  CHECK(f.value("x.u")->kind == GgufValue::u32);
  CHECK(f.value("x.u")->u == 4000000000u);
  CHECK(f.value("x.i")->i == -7);
  CHECK(f.value("x.f")->f == 0.25f);
  CHECK(f.value("x.b")->b);
  CHECK(f.value("x.s")->s == "replaced");
  CHECK(f.value("x.a")->ai == std::vector<int32_t>{1, -2, 3});
  CHECK(f.value("general.alignment")->u == 32);
  CHECK(f.value("missing") == nullptr);
  REQUIRE(f.tensors().size() == 4);
  const GgufTensor* ta = f.tensor("a");
  REQUIRE(ta);
  CHECK(ta->shape == std::vector<int64_t>{7, 3});
  CHECK(ta->type == GgmlType::f32);
  CHECK(ta->numel() == 21);
  CHECK(ta->nbytes == 84);
  CHECK(std::memcmp(ta->data, a.data(), 84) == 0);
  CHECK(std::memcmp(f.tensor("b.bias")->data, b.data(), 20) == 0);
  CHECK(f.tensor("h")->nbytes == h.size());
  CHECK(f.tensor("q")->nbytes == 136);
  CHECK(f.tensor("q")->type == GgmlType::q8_0);
  for (const GgufTensor& t : f.tensors())
    CHECK((static_cast<const uint8_t*>(t.data) - static_cast<const uint8_t*>(f.tensor("a")->data)) %
              32 ==
          0);
  CHECK(ggml_row_bytes(GgmlType::q8_0, 64) == 68);
  CHECK(ggml_row_bytes(GgmlType::q8_0, 33) == 0);

  // The same file, parsed in place.
  const std::vector<uint8_t> bytes = read_bytes(path);
  GgufFile g;
  REQUIRE(g.open_memory(bytes.data(), bytes.size(), &err) == Status::ok);
  const uint8_t* ga = static_cast<const uint8_t*>(g.tensor("a")->data);
  CHECK(ga > bytes.data());
  CHECK(ga + 84 <= bytes.data() + bytes.size());
  CHECK(std::memcmp(ga, a.data(), 84) == 0);
  const GgufTensor* last = g.tensor("q");
  const size_t data_end =
      size_t(static_cast<const uint8_t*>(last->data) - bytes.data()) + last->nbytes;

  // Every truncation before the end of the data is a format error (each prefix in its own
  // exact-size buffer, so that a sanitizer sees any over-read).
  for (size_t n = 0; n < data_end; ++n) {
    std::unique_ptr<uint8_t[]> cut(new uint8_t[n ? n : 1]);
    std::memcpy(cut.get(), bytes.data(), n);
    GgufFile x;
    CHECK(x.open_memory(cut.get(), n, &err) == Status::format_error);
  }
  // Every single-byte corruption parses or fails cleanly.
  for (size_t k = 0; k < bytes.size(); ++k) {
    for (uint8_t v : {uint8_t(0xff), uint8_t(bytes[k] ^ 0x10)}) {
      std::vector<uint8_t> c = bytes;
      c[k] = v;
      GgufFile x;
      if (x.open_memory(c.data(), c.size(), &err) == Status::ok)
        for (const GgufTensor& t : x.tensors()) {
          const uint8_t* p = static_cast<const uint8_t*>(t.data);
          CHECK(p >= c.data());
          CHECK(p + t.nbytes <= c.data() + c.size());
        }
    }
  }

  // Writer refusals.
  GgufWriter bad;
  bad.add_tensor(std::string(64, 'n'), GgmlType::f32, {5}, b.data(), 20);
  CHECK(bad.write(kOut + "/convert-bad.gguf", &err) == Status::invalid_argument);
  CHECK(contains(err, "63"));
  GgufWriter bad2;
  bad2.add_tensor("t", GgmlType::f32, {6}, b.data(), 20);
  CHECK(bad2.write(kOut + "/convert-bad.gguf", &err) == Status::invalid_argument);
  GgufWriter bad3;
  bad3.add_tensor("t", GgmlType::f32, {5}, b.data(), 20);
  bad3.add_tensor("t", GgmlType::f32, {5}, b.data(), 20);
  CHECK(bad3.write(kOut + "/convert-bad.gguf", &err) == Status::invalid_argument);
  CHECK(contains(err, "duplicate"));
  CHECK(!exists(kOut + "/convert-bad.gguf"));
  GgufWriter nodir;
  CHECK(nodir.write(kOut + "/convert-no/such/dir/x.gguf", &err) == Status::io_error);
}

TEST_CASE("GGUF errors: missing, truncated, bad magic, tensor offset past the end") {
  std::string err;
  GgufFile f;
  CHECK(f.open(kOut + "/convert-does-not-exist.gguf", &err) == Status::io_error);
  CHECK(contains(err, "does-not-exist.gguf"));

  // One tensor "t" of 4 floats: header 24, alignment kv 33, info 8+1+4+8+4+8 => offset at 82.
  const float v[4] = {1, 2, 3, 4};
  GgufWriter w;
  w.add_tensor("t", GgmlType::f32, {4}, v, 16);
  const std::string path = kOut + "/convert-one.gguf";
  REQUIRE(w.write(path, &err) == Status::ok);
  std::vector<uint8_t> b = read_bytes(path);
  REQUIRE(b.size() == 96 + 32);
  REQUIRE(f.open(path, &err) == Status::ok);
  REQUIRE(b[82] == 0);

  std::vector<uint8_t> c = b;
  c[82] = 64;  // offset 64: aligned, but past the end
  write_all(kOut + "/convert-offset.gguf", c);
  CHECK(f.open(kOut + "/convert-offset.gguf", &err) == Status::format_error);
  CHECK(contains(err, "'t'"));
  CHECK(contains(err, "past the end"));
  c = b;
  c[82] = 8;  // misaligned
  CHECK(f.open_memory(c.data(), c.size(), &err) == Status::format_error);
  CHECK(contains(err, "aligned"));
  c = b;
  c[0] = 'X';
  CHECK(f.open_memory(c.data(), c.size(), &err) == Status::format_error);
  CHECK(contains(err, "magic"));
  c = b;
  c[4] = 9;
  CHECK(f.open_memory(c.data(), c.size(), &err) == Status::format_error);
  CHECK(contains(err, "version"));
  c = b;
  c[8 + 7] = 0x10;  // tensor count 2^60
  CHECK(f.open_memory(c.data(), c.size(), &err) == Status::format_error);
  CHECK(contains(err, "tensor count"));
  c = b;
  c[78] = 1;  // type f16: the 8 bytes fit, fine; then q8_0 (4 elements) is invalid
  CHECK(f.open_memory(c.data(), c.size(), &err) == Status::ok);
  c[78] = 8;
  CHECK(f.open_memory(c.data(), c.size(), &err) == Status::format_error);
  c[78] = 77;
  CHECK(f.open_memory(c.data(), c.size(), &err) == Status::format_error);
  CHECK(contains(err, "type"));

  // A truncated converted model, written to disk.
  const std::vector<uint8_t> model = read_bytes(kOut + "/tiny-dpt.gguf");
  write_all(kOut + "/convert-truncated.gguf",
            std::vector<uint8_t>(model.begin(), model.begin() + long(model.size() - 100)));
  CHECK(f.open(kOut + "/convert-truncated.gguf", &err) == Status::format_error);
  CHECK(contains(err, "past the end"));
  write_all(kOut + "/convert-truncated.gguf", std::vector<uint8_t>(model.begin(), model.begin() + 1000));
  CHECK(f.open(kOut + "/convert-truncated.gguf", &err) == Status::format_error);
  CHECK(contains(err, "truncated"));
  CHECK(f.tensors().empty());
}

TEST_CASE("converted golden GGUF files: config round trip and tensor validation") {
  for (const char* m : kModels) {
    const std::string model = m;
    CAPTURE(model);
    PthCheckpoint ck;
    std::string err;
    REQUIRE(ck.open(golden(m, "model.pth"), &err) == Status::ok);
    ConversionPlan plan;
    REQUIRE(plan_conversion(infos_of(ck), ck.constructor(), &plan, &err) == Status::ok);

    GgufFile f;
    REQUIRE_MESSAGE(f.open(kOut + "/" + m + ".gguf", &err) == Status::ok, err);
    CHECK(f.value("general.architecture")->s == "cut3r");
    CHECK(f.value("general.name")->s == m);
    CHECK(f.value("cut3r.constructor")->s == ck.constructor());
    CHECK(f.value("cut3r.weight_type")->s == "f32");
    ModelConfig c;
    REQUIRE_MESSAGE(config_from_gguf(f, &c, &err) == Status::ok, err);
    check_same_config(c, plan.cfg);
    CHECK(c.constructor == plan.cfg.constructor);
    REQUIRE_MESSAGE(validate_tensors(f, c, &err) == Status::ok, err);
    CHECK(f.tensors().size() == plan.tensors.size());
    CHECK(f.tensor("head.pose_head.mlp.fc2.bias"));

    // Tensor data equals the checkpoint's.
    for (const ConversionPlan::Entry& e : plan.tensors) {
      const GgufTensor* t = f.tensor(e.gguf_name);
      REQUIRE(t);
      CHECK(t->shape == e.shape);
      std::vector<float> v;
      REQUIRE(ck.to_f32(ck.tensors[e.source], &v, &err) == Status::ok);
      REQUIRE(t->nbytes == v.size() * 4);
      CHECK(std::memcmp(t->data, v.data(), t->nbytes) == 0);
    }
    NpyArray mem;
    REQUIRE(npy_read(golden(m, "inter/init_mem.npy"), &mem, &err) == Status::ok);
    CHECK(std::memcmp(f.tensor("pose_retriever.mem")->data, mem.data.data(), mem.data.size() * 4) ==
          0);

    // Dropped / added / reshaped tensors are named by validate_tensors.
    const std::string victim = c.head_type == HeadType::dpt
                                   ? "head.dpt_cross.act_postprocess.1.0.weight"
                                   : "head.cross_proj.fc1.weight";
    {
      GgufWriter w;
      copy_into(f, &w, victim);
      const std::string p = kOut + "/convert-" + m + "-drop.gguf";
      REQUIRE(w.write(p, &err) == Status::ok);
      GgufFile g;
      REQUIRE(g.open(p, &err) == Status::ok);
      CHECK(validate_tensors(g, c, &err) == Status::model_mismatch);
      CHECK(contains(err, "missing tensor '" + victim + "'"));
    }
    {
      GgufWriter w;
      copy_into(f, &w);
      const float x[3] = {1, 2, 3};
      w.add_tensor("head.extra.weight", GgmlType::f32, {3}, x, 12);
      const std::string p = kOut + "/convert-" + m + "-extra.gguf";
      REQUIRE(w.write(p, &err) == Status::ok);
      GgufFile g;
      REQUIRE(g.open(p, &err) == Status::ok);
      CHECK(validate_tensors(g, c, &err) == Status::model_mismatch);
      CHECK(contains(err, "head.extra.weight"));
    }
    {
      GgufWriter w;
      for (const auto& kv : f.values())
        if (kv.first != "general.alignment") w.set(kv.first, kv.second);
      for (const GgufTensor& t : f.tensors()) {
        std::vector<int64_t> s = t.shape;
        if (t.name == victim) std::swap(s[0], s[1]);
        w.add_tensor(t.name, t.type, s, t.data, t.nbytes);
      }
      const std::string p = kOut + "/convert-" + m + "-reshape.gguf";
      REQUIRE(w.write(p, &err) == Status::ok);
      GgufFile g;
      REQUIRE(g.open(p, &err) == Status::ok);
      CHECK(validate_tensors(g, c, &err) == Status::model_mismatch);
      CHECK(contains(err, "'" + victim + "'"));
      CHECK(contains(err, "expected"));
    }
    {  // metadata errors
      GgufWriter w;
      copy_into(f, &w);
      w.set_str("cut3r.head_type", "dpt2");
      const std::string p = kOut + "/convert-" + m + "-meta.gguf";
      REQUIRE(w.write(p, &err) == Status::ok);
      GgufFile g;
      REQUIRE(g.open(p, &err) == Status::ok);
      ModelConfig x;
      CHECK(config_from_gguf(g, &x, &err) != Status::ok);
      CHECK(contains(err, "dpt2"));
    }
    {
      GgufWriter w;
      for (const auto& kv : f.values())
        if (kv.first != "general.alignment" && kv.first != "cut3r.state_dec_num_heads")
          w.set(kv.first, kv.second);
      w.set_u32("cut3r.dec_num_heads", 5);
      const std::string p = kOut + "/convert-" + m + "-meta.gguf";
      REQUIRE(w.write(p, &err) == Status::ok);
      GgufFile g;
      REQUIRE(g.open(p, &err) == Status::ok);
      ModelConfig x;
      CHECK(config_from_gguf(g, &x, &err) == Status::format_error);
      CHECK(contains(err, "cut3r.state_dec_num_heads"));
      w.set_u32("cut3r.state_dec_num_heads", 2);
      REQUIRE(w.write(p, &err) == Status::ok);
      REQUIRE(g.open(p, &err) == Status::ok);
      CHECK(config_from_gguf(g, &x, &err) == Status::format_error);
      CHECK(contains(err, "divisible"));
    }
  }
}

TEST_CASE("config_to_gguf / config_from_gguf round trip") {
  for (HeadType h : {HeadType::linear, HeadType::dpt}) {
    ModelConfig c = released(h);
    c.constructor = "ARCroco3DStereo(ARCroco3DStereoConfig())";
    std::string err;
    REQUIRE(validate_config(c, &err));
    GgufWriter w;
    config_to_gguf(c, &w);
    const std::string p = kOut + "/convert-config-only.gguf";
    REQUIRE(w.write(p, &err) == Status::ok);
    GgufFile f;
    REQUIRE(f.open(p, &err) == Status::ok);
    ModelConfig back;
    REQUIRE_MESSAGE(config_from_gguf(f, &back, &err) == Status::ok, err);
    check_same_config(back, c);
    CHECK(back.constructor == c.constructor);
    // No tensors: every expected one is missing.
    CHECK(validate_tensors(f, back, &err) == Status::model_mismatch);
    CHECK(contains(err, "missing tensor 'pose_token'"));
  }
}

// =============================================================================================
// Conversion

TEST_CASE("convert_checkpoint: storage records at addresses not aligned for floats") {
  // A record's data need not start at a multiple of 4 in the archive (here each one a byte
  // early: its local header's extra field one shorter, so its values are not the real ones).
  // Converted to f16 and Q8_0 they are read value by value, not through a misaligned float
  // pointer (which tools/test.sh's sanitized build aborts on, and strict-alignment CPUs fault on).
  std::vector<uint8_t> b = read_bytes(golden("tiny-linear", "model.pth"));
  REQUIRE(!b.empty());
  int shifted = 0;
  for (size_t i = 0; i + 30 <= b.size(); i++) {
    if (!(b[i] == 'P' && b[i + 1] == 'K' && b[i + 2] == 3 && b[i + 3] == 4)) continue;
    const size_t name_len = b[i + 26] | size_t(b[i + 27]) << 8, extra = b[i + 28] | size_t(b[i + 29]) << 8;
    if (i + 30 + name_len > b.size() || extra == 0) continue;
    const std::string name(b.begin() + long(i + 30), b.begin() + long(i + 30 + name_len));
    if (name.find("/data/") == std::string::npos) continue;
    b[i + 28] = uint8_t(extra - 1);
    b[i + 29] = uint8_t((extra - 1) >> 8);
    shifted++;
  }
  REQUIRE(shifted > 10);
  PthCheckpoint ck;
  std::string err, log;
  REQUIRE_MESSAGE(open_bytes(b, &ck, &err) == Status::ok, err);
  int misaligned = 0;
  for (const PthTensor& t : ck.tensors)
    if (const void* p = ck.f32_bytes(t)) misaligned += reinterpret_cast<uintptr_t>(p) % 4 != 0;
  REQUIRE(misaligned > 10);
  for (GgmlType type : {GgmlType::f16, GgmlType::q8_0}) {
    CAPTURE(int(type));
    ConvertOptions opt;
    opt.type = type;
    const std::string out = kOut + "/convert-misaligned-" + std::to_string(int(type)) + ".gguf";
    REQUIRE_MESSAGE(convert_checkpoint(ck, out, opt, &err, &log) == Status::ok, err);
    GgufFile g;
    REQUIRE_MESSAGE(g.open(out, &err) == Status::ok, err);
    CHECK(g.tensor("enc_blocks.1.attn.qkv.weight")->type == type);
  }
}

TEST_CASE("convert_checkpoint: edited checkpoints are refused, nothing is written") {
  PthCheckpoint ck;
  std::string err, log;
  REQUIRE(ck.open(golden("tiny-linear", "model.pth"), &err) == Status::ok);
  const std::string out = kOut + "/convert-edited.gguf";
  std::remove(out.c_str());
  ConvertOptions opt;

  const std::vector<PthTensor> saved = ck.tensors;
  ck.tensors.erase(ck.tensors.begin() + 10);
  CHECK(convert_checkpoint(ck, out, opt, &err, &log) == Status::model_mismatch);
  CHECK(contains(err, "missing tensor '" + saved[10].name + "'"));
  CHECK(!exists(out));

  ck.tensors = saved;
  ck.tensors.push_back(saved[3]);
  ck.tensors.back().name = "unknown.weight";
  CHECK(convert_checkpoint(ck, out, opt, &err, &log) == Status::model_mismatch);
  CHECK(contains(err, "unknown.weight"));
  CHECK(!exists(out));

  ck.tensors = saved;
  for (PthTensor& t : ck.tensors)
    if (t.name == "decoder_embed.weight") {
      t.shape = {64, 32};
      t.stride = {32, 1};
    }
  CHECK(convert_checkpoint(ck, out, opt, &err, &log) == Status::model_mismatch);
  CHECK(contains(err, "decoder_embed.weight"));
  CHECK(contains(err, "[64, 32]"));
  CHECK(!exists(out));

  ck.tensors = saved;
  opt.keep_given = true;
  opt.keep = {"head.*=q8_0"};  // kept tensors are never stored below f16
  CHECK(convert_checkpoint(ck, out, opt, &err, &log) == Status::invalid_argument);
  CHECK(contains(err, "head.*=q8_0"));
  CHECK(!exists(out));
  opt.keep = {"enc_blocks.0.*=f32"};
  opt.type = GgmlType::f16;
  REQUIRE_MESSAGE(convert_checkpoint(ck, out, opt, &err, &log) == Status::ok, err);
  CHECK(contains(log, " f16 ("));
  {
    GgufFile h;
    REQUIRE(h.open(out, &err) == Status::ok);
    CHECK(h.tensor("enc_blocks.0.attn.qkv.weight")->type == GgmlType::f32);
    CHECK(h.tensor("enc_blocks.1.attn.qkv.weight")->type == GgmlType::f16);
    CHECK(h.tensor("patch_embed.proj.weight")->type == GgmlType::f16);  // the list replaced the defaults
    CHECK(h.value("cut3r.weight_keep")->s == "enc_blocks.0.*=f32");
  }
  opt.type = GgmlType::f32;
  opt.keep_given = false;
  opt.keep.clear();

  // A constructor override, and a custom name.
  opt.name = "custom";
  opt.constructor = ck.constructor() + " ";
  REQUIRE_MESSAGE(convert_checkpoint(ck, out, opt, &err, &log) == Status::ok, err);
  CHECK(contains(log, "constructor: ARCroco3DStereo("));
  CHECK(contains(log, "wrote 378 tensors"));
  GgufFile f;
  REQUIRE(f.open(out, &err) == Status::ok);
  CHECK(f.value("general.name")->s == "custom");
  CHECK(!exists(out + ".tmp"));
}

TEST_CASE("mut3r_convert command line") {
  const std::string exe = MUT3R_CONVERT_EXE;
  const std::string out = kOut + "/convert-cli.gguf";
  std::remove(out.c_str());
  CHECK(run(exe + " --help") == 0);
  CHECK(run(exe) == 2);
  CHECK(run(exe + " a.pth") == 2);
  CHECK(run(exe + " a.pth b.gguf c") == 2);
  CHECK(run(exe + " --bogus a.pth b.gguf") == 2);
  CHECK(run(exe + " a.pth b.gguf --type f64") == 2);

  CHECK(run(exe + " " + kOut + "/convert-does-not-exist.pth " + out) == 1);
  CHECK(!exists(out));
  CHECK(!exists(out + ".tmp"));

  const std::vector<uint8_t> good = read_bytes(golden("tiny-dpt", "model.pth"));
  const std::string half = kOut + "/convert-cli-truncated.pth";
  write_all(half, std::vector<uint8_t>(good.begin(), good.begin() + long(good.size() / 2)));
  CHECK(run(exe + " " + half + " " + out) == 1);
  CHECK(!exists(out));
  CHECK(!exists(out + ".tmp"));

  CHECK(run(exe + " " + golden("tiny-dpt", "model.pth") + " " + out + " --type q4_0") == 2);
  CHECK(run(exe + " " + golden("tiny-dpt", "model.pth") + " " + out + " --type q8_0 --keep 'head.*=q8_0'") == 2);
  CHECK(run(exe + " " + golden("tiny-dpt", "model.pth") + " " + out + " --type q8_0 --keep ,") == 2);
  CHECK(run(exe + " " + golden("tiny-dpt", "model.pth") + " " + out + " --keep") == 2);
  CHECK(!exists(out));
  CHECK(run(exe + " " + golden("tiny-dpt", "model.pth") + " " + out + " --type q8_0 --keep none") == 0);
  {
    GgufFile q;
    std::string e;
    REQUIRE(q.open(out, &e) == Status::ok);
    CHECK(q.tensor("head.pose_head.mlp.fc2.weight")->type == GgmlType::q8_0);  // not kept back
    CHECK(q.value("cut3r.weight_keep")->s.empty());
  }
  CHECK(run(exe + " " + golden("tiny-dpt", "model.pth") + " " + out +
            " --type=q8_0 --keep 'enc_blocks.*' --keep 'head.pose_head.*=f32'") == 0);
  {
    GgufFile q;
    std::string e;
    REQUIRE(q.open(out, &e) == Status::ok);
    CHECK(q.tensor("enc_blocks.1.mlp.fc2.weight")->type == GgmlType::f16);
    CHECK(q.tensor("head.pose_head.mlp.fc2.weight")->type == GgmlType::f32);
    CHECK(q.tensor("dec_blocks.0.mlp.fc2.weight")->type == GgmlType::q8_0);
  }
  std::remove(out.c_str());

  // An existing output survives a failed run untouched.
  write_all(out, {'o', 'l', 'd'});
  CHECK(run(exe + " " + half + " " + out) == 1);
  CHECK(read_bytes(out) == std::vector<uint8_t>{'o', 'l', 'd'});

  CHECK(run(exe + " " + golden("tiny-dpt", "model.pth") + " " + out + " --type f32") == 0);
  GgufFile f;
  std::string err;
  REQUIRE(f.open(out, &err) == Status::ok);
  ModelConfig c;
  REQUIRE(config_from_gguf(f, &c, &err) == Status::ok);
  CHECK(validate_tensors(f, c, &err) == Status::ok);
  CHECK(f.value("general.name")->s == "convert-cli");

  // The message names the problem.
  const std::string msg = kOut + "/convert-cli-msg.txt";
  std::system((exe + " " + half + " " + out + " 2>" + msg + " >/dev/null").c_str());
  const std::vector<uint8_t> m = read_bytes(msg);
  const std::string text(m.begin(), m.end());
  CHECK(contains(text, "cli-truncated.pth"));
  CHECK(contains(text, "truncated"));
}
