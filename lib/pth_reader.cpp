// torch.save zip archives and the pickle subset they use. See pth_reader.h.
#include "pth_reader.h"
#include "error_text.h"


#include <algorithm>
#include <cerrno>
#include <cmath>
#include <cstdio>
#include <cstring>
#include <deque>
#include <limits>
#include <unordered_map>
#include <utility>

namespace mut3r {

namespace {

// Hard limits that keep a corrupt pickle from exhausting memory or time.
constexpr size_t kMaxStack = size_t(1) << 20;    // values on the pickle stack
constexpr size_t kMaxObjects = size_t(1) << 21;  // values created by one pickle
constexpr size_t kMaxCells = size_t(1) << 24;    // container slots, all containers together
constexpr size_t kMaxMemo = size_t(1) << 21;     // memo entries
constexpr size_t kMaxTensors = size_t(1) << 18;  // tensors rebuilt by one pickle
constexpr int kMaxDims = 32;                     // tensor rank
constexpr int kMaxDepth = 64;                    // nesting followed when reading results
constexpr int64_t kMaxIndex = int64_t(1) << 62;  // element counts / offsets

uint16_t rd16(const uint8_t* p) { return uint16_t(p[0] | (p[1] << 8)); }
uint32_t rd32(const uint8_t* p) {
  return uint32_t(p[0]) | (uint32_t(p[1]) << 8) | (uint32_t(p[2]) << 16) | (uint32_t(p[3]) << 24);
}
uint64_t rd64(const uint8_t* p) { return uint64_t(rd32(p)) | (uint64_t(rd32(p + 4)) << 32); }

bool host_little_endian() {
  const uint32_t one = 1;
  uint8_t b;
  std::memcpy(&b, &one, 1);
  return b == 1;
}

// Checked a*b and a+b for non-negative values below kMaxIndex.
bool mul_ok(int64_t a, int64_t b, int64_t* r) {
  if (a < 0 || b < 0) return false;
  if (a != 0 && b > kMaxIndex / a) return false;
  *r = a * b;
  return true;
}
bool add_ok(int64_t a, int64_t b, int64_t* r) {
  if (a < 0 || b < 0 || a > kMaxIndex - b) return false;
  *r = a + b;
  return true;
}

// ---------------------------------------------------------------------------------------------
// Pickle values. All values live in one arena owned by the VM and refer to each other by raw
// pointer: cycles (omegaconf nodes point to their parent) and deep nesting cost nothing to free.

struct Obj {
  enum Kind : uint8_t {
    none,
    boolean,
    integer,
    bigint,
    real,
    str,
    bytes,
    tuple,
    list,
    dict,
    set,
    global,
    object,
    storage,
    tensor
  };
  Kind kind = none;
  bool b = false;
  int64_t i = 0;
  double f = 0;
  std::string s, s2;                      // str/bytes; global: module (s) and name (s2)
  std::vector<Obj*> items;                // tuple/list/set; object: appended items
  std::vector<std::pair<Obj*, Obj*>> kv;  // dict; object: items set on it
  Obj* cls = nullptr;                     // object: its class (a global)
  Obj* args = nullptr;                    // object: the argument tuple it was built with
  Obj* state = nullptr;                   // object: BUILD state
  int index = -1;                         // storage / tensor index
};

const char* kind_name(Obj::Kind k) {
  switch (k) {
    case Obj::none:
      return "None";
    case Obj::boolean:
      return "bool";
    case Obj::integer:
      return "int";
    case Obj::bigint:
      return "int (over 64 bits)";
    case Obj::real:
      return "float";
    case Obj::str:
      return "str";
    case Obj::bytes:
      return "bytes";
    case Obj::tuple:
      return "tuple";
    case Obj::list:
      return "list";
    case Obj::dict:
      return "dict";
    case Obj::set:
      return "set";
    case Obj::global:
      return "global";
    case Obj::object:
      return "object";
    case Obj::storage:
      return "storage";
    case Obj::tensor:
      return "tensor";
  }
  return "?";
}

bool is_global(const Obj* o, const char* module, const char* name) {
  return o && o->kind == Obj::global && o->s == module && o->s2 == name;
}

std::string global_name(const Obj* o) {
  // Objects built by calling other objects form chains (never cycles: a class exists before
  // what it builds): follow them without recursion.
  while (o && o->kind == Obj::object && o->cls) o = o->cls;
  if (!o) return "?";
  if (o->kind == Obj::global) return o->s + "." + o->s2;
  return kind_name(o->kind);
}

// Looks a string key up in a dict (the last assignment wins, as in Python).
Obj* dict_get(const Obj* d, const std::string& key) {
  if (!d) return nullptr;
  const std::vector<std::pair<Obj*, Obj*>>* kv = nullptr;
  if (d->kind == Obj::dict || d->kind == Obj::object) kv = &d->kv;
  if (!kv) return nullptr;
  for (size_t i = kv->size(); i-- > 0;) {
    const Obj* k = (*kv)[i].first;
    if (k && k->kind == Obj::str && k->s == key) return (*kv)[i].second;
  }
  return nullptr;
}

// Attribute lookup on a pickled object: its BUILD state (a dict, or a (dict, slots) pair) or a
// plain dict.
Obj* attr_get(const Obj* o, const std::string& key) {
  if (!o) return nullptr;
  if (o->kind == Obj::dict) return dict_get(o, key);
  if (o->kind != Obj::object) return nullptr;
  const Obj* st = o->state;
  if (st && st->kind == Obj::dict) {
    if (Obj* r = dict_get(st, key)) return r;
  } else if (st && st->kind == Obj::tuple) {
    for (const Obj* part : st->items)
      if (part && part->kind == Obj::dict)
        if (Obj* r = dict_get(part, key)) return r;
  }
  return dict_get(o, key);
}

struct StorageType {
  const char* name;
  PthDType dtype;
  size_t elem;
};
const StorageType kStorageTypes[] = {
    {"FloatStorage", PthDType::f32, 4},          {"HalfStorage", PthDType::f16, 2},
    {"BFloat16Storage", PthDType::bf16, 2},      {"DoubleStorage", PthDType::f64, 8},
    {"LongStorage", PthDType::other, 8},         {"IntStorage", PthDType::other, 4},
    {"ShortStorage", PthDType::other, 2},        {"CharStorage", PthDType::other, 1},
    {"ByteStorage", PthDType::other, 1},         {"BoolStorage", PthDType::other, 1},
    {"ComplexFloatStorage", PthDType::other, 8}, {"ComplexDoubleStorage", PthDType::other, 16},
};

// The archive as the VM sees it: record lookup by name.
struct Archive {
  const uint8_t* base = nullptr;
  size_t size = 0;
  std::string prefix;
  std::unordered_map<std::string, const ZipEntry*> by_name;
};

struct RawTensor {
  std::vector<int64_t> shape, stride;
  int64_t offset = 0;
  int storage = -1;
};

class Unpickler {
 public:
  Unpickler(const uint8_t* p, size_t n, const Archive& ar, std::vector<PthStorage>* storages)
      : p_(p), n_(n), ar_(ar), storages_(storages) {}

  // Runs to STOP. On failure returns the status and sets *err.
  Status run(Obj** result, std::string* err);
  const std::vector<RawTensor>& tensors() const { return tensors_; }

 private:
  bool fail(const std::string& msg, Status s = Status::format_error) {
    if (status_ == Status::ok) {
      status_ = s;
      err_ = "data.pkl, byte " + std::to_string(op_pos_) + ": " + msg;
    }
    return false;
  }
  bool need(size_t k) {
    if (k > n_ - pos_) return fail("truncated pickle (needs " + std::to_string(k) + " more bytes)");
    return true;
  }
  Obj* make(Obj::Kind k) {
    if (arena_.size() >= kMaxObjects) {
      fail("too many objects in the pickle");
      return nullptr;
    }
    arena_.emplace_back();
    arena_.back().kind = k;
    return &arena_.back();
  }
  // Accounts for container slots, so that copies cannot multiply memory.
  bool charge(size_t n) {
    if (n > kMaxCells - cells_) return fail("pickle containers too large");
    cells_ += n;
    return true;
  }
  bool push(Obj* o) {
    if (!o) return false;
    if (stack_.size() >= kMaxStack) return fail("pickle stack too deep");
    stack_.push_back(o);
    return true;
  }
  size_t floor_() const { return marks_.empty() ? 0 : marks_.back(); }
  bool pop(Obj** o) {
    if (stack_.size() <= floor_()) return fail("pickle stack underflow");
    *o = stack_.back();
    stack_.pop_back();
    return true;
  }
  bool top(Obj** o) {
    if (stack_.size() <= floor_()) return fail("pickle stack underflow");
    *o = stack_.back();
    return true;
  }
  // Pops everything down to the last MARK (and the mark).
  bool pop_mark(std::vector<Obj*>* items) {
    if (marks_.empty()) return fail("no MARK on the pickle stack");
    const size_t m = marks_.back();
    marks_.pop_back();
    items->assign(stack_.begin() + long(m), stack_.end());
    stack_.resize(m);
    return true;
  }
  bool read_line(std::string* s) {
    const size_t start = pos_;
    while (pos_ < n_ && p_[pos_] != '\n') {
      if (pos_ - start > 4096) return fail("GLOBAL name too long");
      ++pos_;
    }
    if (pos_ >= n_) return fail("truncated GLOBAL name");
    s->assign(reinterpret_cast<const char*>(p_ + start), pos_ - start);
    ++pos_;
    return true;
  }
  bool read_bytes(size_t len, Obj::Kind kind) {
    if (!need(len)) return false;
    Obj* o = make(kind);
    if (!o) return false;
    o->s.assign(reinterpret_cast<const char*>(p_ + pos_), len);
    pos_ += len;
    return push(o);
  }
  bool memo_put(uint64_t key) {
    Obj* o = nullptr;
    if (!top(&o)) return false;
    if (memo_.size() >= kMaxMemo && !memo_.count(key)) return fail("too many memo entries");
    memo_[key] = o;
    return true;
  }
  bool memo_get(uint64_t key) {
    auto it = memo_.find(key);
    if (it == memo_.end()) return fail("memo key " + std::to_string(key) + " not found");
    return push(it->second);
  }
  bool make_global(std::string module, std::string name) {
    if (module == "__builtin__") module = "builtins";
    if (module == "builtins" && name == "long") name = "int";
    Obj* g = make(Obj::global);
    if (!g) return false;
    g->s = std::move(module);
    g->s2 = std::move(name);
    return push(g);
  }
  bool call(Obj* callable, Obj* args, bool newobj);
  bool rebuild_tensor(Obj* args);
  bool persistent_load(Obj* pid);
  bool set_items(Obj* target, const std::vector<Obj*>& items);
  bool append_items(Obj* target, const std::vector<Obj*>& items);
  bool step();

  const uint8_t* p_;
  size_t n_;
  size_t pos_ = 0, op_pos_ = 0;
  const Archive& ar_;
  std::vector<PthStorage>* storages_;
  std::deque<Obj> arena_;
  std::vector<Obj*> stack_;
  std::vector<size_t> marks_;
  std::unordered_map<uint64_t, Obj*> memo_;
  std::vector<RawTensor> tensors_;
  std::map<std::pair<std::string, std::string>, int> storage_index_;
  size_t cells_ = 0;
  Status status_ = Status::ok;
  std::string err_;
  bool stopped_ = false;
  Obj* result_ = nullptr;
};

bool Unpickler::persistent_load(Obj* pid) {
  // ('storage', <storage type>, key, location, numel)
  if (!pid || pid->kind != Obj::tuple || pid->items.size() < 5)
    return fail(
        "unsupported persistent id (expected a 5-tuple ('storage', type, key, location, "
        "numel))");
  const Obj* tag = pid->items[0];
  const Obj* type = pid->items[1];
  const Obj* key = pid->items[2];
  const Obj* numel = pid->items[4];
  if (!tag || tag->kind != Obj::str || tag->s != "storage")
    return fail("unsupported persistent id (first element is not 'storage')");
  if (!type || type->kind != Obj::global) return fail("persistent id: storage type is not a class");
  if (!key || key->kind != Obj::str) return fail("persistent id: storage key is not a string");
  if (!numel || numel->kind != Obj::integer || numel->i < 0)
    return fail("persistent id: storage size is not a non-negative integer");
  const StorageType* st = nullptr;
  if (type->s == "torch")
    for (const StorageType& t : kStorageTypes)
      if (type->s2 == t.name) st = &t;
  if (!st) return fail("unknown storage type " + global_name(type), Status::unsupported);

  const auto ik = storage_index_.find({key->s, type->s2});
  if (ik != storage_index_.end()) {
    if ((*storages_)[size_t(ik->second)].numel != numel->i)
      return fail("storage '" + key->s + "' declared with two different sizes");
    Obj* o = make(Obj::storage);
    if (!o) return false;
    o->index = ik->second;
    return push(o);
  }
  const std::string rec = ar_.prefix + "data/" + key->s;
  const auto it = ar_.by_name.find(rec);
  if (it == ar_.by_name.end()) return fail("storage record '" + rec + "' not found in the archive");
  const ZipEntry& e = *it->second;
  int64_t bytes = 0;
  if (!mul_ok(numel->i, int64_t(st->elem), &bytes) || uint64_t(bytes) > e.size)
    return fail("storage '" + key->s + "' declares " + std::to_string(numel->i) + " " + st->name +
                " elements but its record holds only " + std::to_string(e.size) + " bytes");
  PthStorage s;
  s.key = key->s;
  s.type_name = st->name;
  s.dtype = st->dtype;
  s.elem_size = st->elem;
  s.numel = numel->i;
  s.data = ar_.base + e.data_offset;
  s.nbytes = size_t(bytes);
  storages_->push_back(std::move(s));
  const int idx = int(storages_->size() - 1);
  storage_index_[{key->s, type->s2}] = idx;
  Obj* o = make(Obj::storage);
  if (!o) return false;
  o->index = idx;
  return push(o);
}

bool Unpickler::rebuild_tensor(Obj* args) {
  // _rebuild_tensor_v2(storage, storage_offset, size, stride, requires_grad, backward_hooks[, md])
  if (!args || args->kind != Obj::tuple || args->items.size() < 4)
    return fail("_rebuild_tensor_v2: expected at least 4 arguments");
  const Obj* st = args->items[0];
  const Obj* off = args->items[1];
  const Obj* size = args->items[2];
  const Obj* stride = args->items[3];
  if (!st || st->kind != Obj::storage)
    return fail("_rebuild_tensor_v2: first argument is not a storage");
  if (!off || off->kind != Obj::integer || off->i < 0)
    return fail("_rebuild_tensor_v2: storage offset is not a non-negative integer");
  if (!size || size->kind != Obj::tuple || !stride || stride->kind != Obj::tuple)
    return fail("_rebuild_tensor_v2: size and stride must be tuples");
  if (size->items.size() != stride->items.size())
    return fail("_rebuild_tensor_v2: size and stride have different lengths");
  if (size->items.size() > size_t(kMaxDims)) return fail("_rebuild_tensor_v2: too many dimensions");
  if (tensors_.size() >= kMaxTensors) return fail("too many tensors in the pickle");
  RawTensor t;
  t.storage = st->index;
  t.offset = off->i;
  for (size_t d = 0; d < size->items.size(); ++d) {
    const Obj* a = size->items[d];
    const Obj* b = stride->items[d];
    if (!a || a->kind != Obj::integer || a->i < 0 || a->i > kMaxIndex)
      return fail("_rebuild_tensor_v2: bad size element");
    if (!b || b->kind != Obj::integer || b->i < 0 || b->i > kMaxIndex)
      return fail("_rebuild_tensor_v2: bad stride element (negative strides are not supported)");
    t.shape.push_back(a->i);
    t.stride.push_back(b->i);
  }
  // Bounds against the storage, checked here once and again whenever data is read.
  const PthStorage& s = (*storages_)[size_t(t.storage)];
  int64_t numel = 1, last = t.offset;
  bool empty = false;
  for (size_t d = 0; d < t.shape.size(); ++d) {
    if (t.shape[d] == 0) empty = true;
    if (!mul_ok(numel, t.shape[d], &numel))
      return fail("_rebuild_tensor_v2: element count overflows");
  }
  if (!empty) {
    for (size_t d = 0; d < t.shape.size(); ++d) {
      int64_t span;
      if (!mul_ok(t.shape[d] - 1, t.stride[d], &span) || !add_ok(last, span, &last))
        return fail("_rebuild_tensor_v2: strides overflow");
    }
    if (last >= s.numel)
      return fail("tensor " + shape_str(t.shape) + " at offset " + std::to_string(t.offset) +
                  " reaches element " + std::to_string(last) + " of storage '" + s.key +
                  "' which has " + std::to_string(s.numel) + " elements");
    if (numel > s.numel)
      return fail("tensor " + shape_str(t.shape) + " has more elements than its storage '" + s.key +
                  "' (overlapping views are not supported)");
  }
  tensors_.push_back(std::move(t));
  Obj* o = make(Obj::tensor);
  if (!o) return false;
  o->index = int(tensors_.size() - 1);
  return push(o);
}

// REDUCE / NEWOBJ: only the callables a checkpoint needs do anything; every other class or
// function gives an opaque object that keeps its arguments.
bool Unpickler::call(Obj* callable, Obj* args, bool newobj) {
  if (!args || args->kind != Obj::tuple)
    return fail(std::string(newobj ? "NEWOBJ" : "REDUCE") + ": arguments are not a tuple");
  if (callable && callable->kind == Obj::global) {
    const std::string& m = callable->s;
    const std::string& n = callable->s2;
    if (m == "torch._utils" && n == "_rebuild_tensor_v2") return rebuild_tensor(args);
    if (m == "torch._utils" &&
        (n == "_rebuild_parameter" || n == "_rebuild_parameter_with_state")) {
      if (args->items.empty() || !args->items[0] || args->items[0]->kind != Obj::tensor)
        return fail("_rebuild_parameter: first argument is not a tensor");
      return push(args->items[0]);
    }
    if ((m == "collections" && (n == "OrderedDict" || n == "defaultdict")) ||
        (m == "builtins" && n == "dict")) {
      Obj* d = make(Obj::dict);
      if (!d) return false;
      d->s2 = n;
      // dict(iterable of pairs) / OrderedDict(pairs): copy what is there (defaultdict's
      // argument is its factory).
      if (n != "defaultdict" && !args->items.empty() && args->items[0] &&
          (args->items[0]->kind == Obj::list || args->items[0]->kind == Obj::tuple)) {
        if (!charge(args->items[0]->items.size())) return false;
        for (Obj* pair : args->items[0]->items)
          if (pair && pair->kind == Obj::tuple && pair->items.size() == 2)
            d->kv.emplace_back(pair->items[0], pair->items[1]);
      } else if (n != "defaultdict" && !args->items.empty() && args->items[0] &&
                 args->items[0]->kind == Obj::dict) {
        if (!charge(args->items[0]->kv.size())) return false;
        d->kv = args->items[0]->kv;
      }
      return push(d);
    }
    if (m == "builtins" && (n == "list" || n == "tuple" || n == "set" || n == "frozenset")) {
      Obj* l = make(n == "list" ? Obj::list : n == "tuple" ? Obj::tuple : Obj::set);
      if (!l) return false;
      if (!args->items.empty() && args->items[0] &&
          (args->items[0]->kind == Obj::list || args->items[0]->kind == Obj::tuple ||
           args->items[0]->kind == Obj::set)) {
        if (!charge(args->items[0]->items.size())) return false;
        l->items = args->items[0]->items;
      }
      return push(l);
    }
    if (m == "builtins" && n == "int" && args->items.size() == 1 && args->items[0] &&
        args->items[0]->kind == Obj::integer)
      return push(args->items[0]);
    if (m == "copyreg" && n == "_reconstructor" && !args->items.empty() && args->items[0] &&
        args->items[0]->kind == Obj::global) {
      Obj* o = make(Obj::object);
      if (!o) return false;
      o->cls = args->items[0];
      return push(o);
    }
  }
  Obj* o = make(Obj::object);
  if (!o) return false;
  o->cls = callable;
  o->args = args;
  return push(o);
}

bool Unpickler::set_items(Obj* target, const std::vector<Obj*>& items) {
  if (items.size() % 2) return fail("SETITEMS with an odd number of values");
  if (target->kind != Obj::dict && target->kind != Obj::object)
    return fail(std::string("SETITEM on a ") + kind_name(target->kind));
  if (!charge(items.size() / 2)) return false;
  for (size_t i = 0; i < items.size(); i += 2) target->kv.emplace_back(items[i], items[i + 1]);
  return true;
}

bool Unpickler::append_items(Obj* target, const std::vector<Obj*>& items) {
  if (target->kind != Obj::list && target->kind != Obj::object && target->kind != Obj::set)
    return fail(std::string("APPEND on a ") + kind_name(target->kind));
  if (!charge(items.size())) return false;
  target->items.insert(target->items.end(), items.begin(), items.end());
  return true;
}

bool Unpickler::step() {
  op_pos_ = pos_;
  if (!need(1)) return false;
  const uint8_t op = p_[pos_++];
  Obj *a = nullptr, *b = nullptr, *c = nullptr;
  std::vector<Obj*> items;
  switch (op) {
    case 0x80:  // PROTO
      if (!need(1)) return false;
      if (p_[pos_] > 5) return fail("unsupported pickle protocol " + std::to_string(p_[pos_]));
      ++pos_;
      return true;
    case 0x95:  // FRAME (protocol 4): a length we do not need
      if (!need(8)) return false;
      pos_ += 8;
      return true;
    case '.':  // STOP
      if (!pop(&a)) return false;
      result_ = a;
      stopped_ = true;
      return true;
    case '(':  // MARK
      if (marks_.size() >= kMaxStack) return fail("too many MARKs");
      marks_.push_back(stack_.size());
      return true;
    case '0':  // POP
      return pop(&a);
    case '1':  // POP_MARK
      return pop_mark(&items);
    case '2':  // DUP
      return top(&a) && push(a);
    case 'N':
      return push(make(Obj::none));
    case 0x88:  // NEWTRUE
    case 0x89:  // NEWFALSE
      if (!(a = make(Obj::boolean))) return false;
      a->b = op == 0x88;
      return push(a);
    case 'J':  // BININT
      if (!need(4) || !(a = make(Obj::integer))) return false;
      a->i = int32_t(rd32(p_ + pos_));
      pos_ += 4;
      return push(a);
    case 'K':  // BININT1
      if (!need(1) || !(a = make(Obj::integer))) return false;
      a->i = p_[pos_++];
      return push(a);
    case 'M':  // BININT2
      if (!need(2) || !(a = make(Obj::integer))) return false;
      a->i = rd16(p_ + pos_);
      pos_ += 2;
      return push(a);
    case 0x8a:    // LONG1
    case 0x8b: {  // LONG4
      size_t len;
      if (op == 0x8a) {
        if (!need(1)) return false;
        len = p_[pos_++];
      } else {
        if (!need(4)) return false;
        const int32_t l = int32_t(rd32(p_ + pos_));
        if (l < 0) return fail("LONG4 with a negative length");
        pos_ += 4;
        len = size_t(l);
      }
      if (!need(len)) return false;
      if (len <= 8) {
        uint64_t v = 0;
        for (size_t k = 0; k < len; ++k) v |= uint64_t(p_[pos_ + k]) << (8 * k);
        if (len > 0 && len < 8 && (p_[pos_ + len - 1] & 0x80)) v |= ~uint64_t(0) << (8 * len);
        if (!(a = make(Obj::integer))) return false;
        std::memcpy(&a->i, &v, 8);
      } else if (!(a = make(Obj::bigint))) {
        return false;
      }
      pos_ += len;
      return push(a);
    }
    case 'G': {  // BINFLOAT (big-endian)
      if (!need(8) || !(a = make(Obj::real))) return false;
      uint64_t v = 0;
      for (int k = 0; k < 8; ++k) v = (v << 8) | p_[pos_ + size_t(k)];
      std::memcpy(&a->f, &v, 8);
      pos_ += 8;
      return push(a);
    }
    case 'X':  // BINUNICODE
    case 'T':  // BINSTRING
    case 'B':  // BINBYTES
      if (!need(4)) return false;
      pos_ += 4;
      return read_bytes(rd32(p_ + pos_ - 4), op == 'B' ? Obj::bytes : Obj::str);
    case 0x8c:  // SHORT_BINUNICODE
    case 'U':   // SHORT_BINSTRING
    case 'C':   // SHORT_BINBYTES
      if (!need(1)) return false;
      ++pos_;
      return read_bytes(p_[pos_ - 1], op == 'C' ? Obj::bytes : Obj::str);
    case 0x8d:    // BINUNICODE8
    case 0x8e: {  // BINBYTES8
      if (!need(8)) return false;
      const uint64_t len = rd64(p_ + pos_);
      pos_ += 8;
      if (len > n_ - pos_) return fail("truncated pickle (string longer than the data)");
      return read_bytes(size_t(len), op == 0x8d ? Obj::str : Obj::bytes);
    }
    case ')':  // EMPTY_TUPLE
      return push(make(Obj::tuple));
    case 0x85:    // TUPLE1
    case 0x86:    // TUPLE2
    case 0x87: {  // TUPLE3
      const size_t k = size_t(op - 0x84);
      if (stack_.size() < floor_() + k) return fail("pickle stack underflow");
      if (!(a = make(Obj::tuple))) return false;
      a->items.assign(stack_.end() - long(k), stack_.end());
      stack_.resize(stack_.size() - k);
      return push(a);
    }
    case 't':  // TUPLE
      if (!pop_mark(&items) || !charge(items.size()) || !(a = make(Obj::tuple))) return false;
      a->items = std::move(items);
      return push(a);
    case ']':  // EMPTY_LIST
      return push(make(Obj::list));
    case 'l':  // LIST
      if (!pop_mark(&items) || !charge(items.size()) || !(a = make(Obj::list))) return false;
      a->items = std::move(items);
      return push(a);
    case '}':  // EMPTY_DICT
      return push(make(Obj::dict));
    case 'd':  // DICT
      if (!pop_mark(&items) || !(a = make(Obj::dict))) return false;
      return set_items(a, items) && push(a);
    case 0x8f:  // EMPTY_SET
      return push(make(Obj::set));
    case 0x91:  // FROZENSET
      if (!pop_mark(&items) || !charge(items.size()) || !(a = make(Obj::set))) return false;
      a->items = std::move(items);
      return push(a);
    case 0x90:  // ADDITEMS
      return pop_mark(&items) && top(&a) && append_items(a, items);
    case 'a':  // APPEND
      return pop(&b) && top(&a) && append_items(a, {b});
    case 'e':  // APPENDS
      return pop_mark(&items) && top(&a) && append_items(a, items);
    case 's':  // SETITEM
      return pop(&c) && pop(&b) && top(&a) && set_items(a, {b, c});
    case 'u':  // SETITEMS
      return pop_mark(&items) && top(&a) && set_items(a, items);
    case 'q':  // BINPUT
      if (!need(1)) return false;
      return memo_put(p_[pos_++]);
    case 'r':  // LONG_BINPUT
      if (!need(4)) return false;
      pos_ += 4;
      return memo_put(rd32(p_ + pos_ - 4));
    case 0x94:  // MEMOIZE
      return memo_put(memo_.size());
    case 'h':  // BINGET
      if (!need(1)) return false;
      return memo_get(p_[pos_++]);
    case 'j':  // LONG_BINGET
      if (!need(4)) return false;
      pos_ += 4;
      return memo_get(rd32(p_ + pos_ - 4));
    case 'c': {  // GLOBAL
      std::string module, name;
      return read_line(&module) && read_line(&name) && make_global(module, name);
    }
    case 0x93:  // STACK_GLOBAL
      if (!pop(&b) || !pop(&a)) return false;
      if (a->kind != Obj::str || b->kind != Obj::str) return fail("STACK_GLOBAL needs two strings");
      return make_global(a->s, b->s);
    case 'Q':  // BINPERSID
      return pop(&a) && persistent_load(a);
    case 'R':  // REDUCE
      return pop(&b) && pop(&a) && call(a, b, false);
    case 0x81:  // NEWOBJ
      return pop(&b) && pop(&a) && call(a, b, true);
    case 0x92:  // NEWOBJ_EX (kwargs ignored)
      return pop(&c) && pop(&b) && pop(&a) && call(a, b, true);
    case 'b':  // BUILD
      if (!pop(&b) || !top(&a)) return false;
      // OrderedDict's state is its _metadata attribute: not needed. Objects keep their state.
      if (a->kind == Obj::object) a->state = b;
      return true;
    default:
      break;
  }
  char hex[8];
  std::snprintf(hex, sizeof hex, "0x%02x", op);
  return fail(std::string("unsupported pickle opcode ") + hex, Status::unsupported);
}

Status Unpickler::run(Obj** result, std::string* err) {
  while (!stopped_) {
    if (!step()) {
      set_err(err, err_);
      return status_;
    }
  }
  *result = result_;
  return Status::ok;
}

// Reads a constructor string off args (argparse.Namespace, omegaconf DictConfig, or a dict).
bool extract_constructor(const Obj* args, std::string* out) {
  const Obj* v = nullptr;
  if (args && args->kind == Obj::object &&
      is_global(args->cls, "omegaconf.dictconfig", "DictConfig")) {
    v = dict_get(attr_get(args, "_content"), "model");
  } else {
    v = attr_get(args, "model");
  }
  // omegaconf value nodes (AnyNode, StringNode, ...) keep the value in '_val'.
  for (int depth = 0; v && v->kind == Obj::object && depth < kMaxDepth; ++depth)
    v = attr_get(v, "_val");
  if (!v || v->kind != Obj::str) return false;
  *out = v->s;
  return true;
}

}  // namespace

// ---------------------------------------------------------------------------------------------

const char* pth_dtype_name(PthDType t) {
  switch (t) {
    case PthDType::f32:
      return "float32";
    case PthDType::f16:
      return "float16";
    case PthDType::bf16:
      return "bfloat16";
    case PthDType::f64:
      return "float64";
    case PthDType::other:
      return "non-float";
  }
  return "?";
}

int64_t PthTensor::numel() const {
  int64_t n = 1;
  for (int64_t d : shape) {
    if (!mul_ok(n, d, &n)) return -1;
  }
  return n;
}

bool PthTensor::contiguous() const {
  if (shape.size() != stride.size()) return false;
  int64_t expect = 1;
  for (size_t i = shape.size(); i-- > 0;) {
    if (shape[i] != 1 && stride[i] != expect) return false;
    if (!mul_ok(expect, shape[i], &expect)) return false;
  }
  return true;
}

Status zip_read_directory(const uint8_t* p, size_t n, std::vector<ZipEntry>* entries,
                          std::string* err) {
  entries->clear();
  if (n < 22) {
    set_err(err, "not a zip archive (file too short: " + std::to_string(n) + " bytes)");
    return Status::format_error;
  }
  // End of central directory: the last signature within 64 KiB + 22 of the end.
  size_t eocd = SIZE_MAX;
  const size_t lowest = n > 22 + 65535 ? n - 22 - 65535 : 0;
  for (size_t i = n - 22 + 1; i-- > lowest;) {
    if (rd32(p + i) == 0x06054b50 && i + 22 + rd16(p + i + 20) <= n) {
      eocd = i;
      break;
    }
  }
  if (eocd == SIZE_MAX) {
    if (n >= 4 && rd32(p) == 0x04034b50)
      set_err(err, "zip archive is truncated (no end-of-central-directory record)");
    else
      set_err(err, "not a zip archive (no end-of-central-directory record)");
    return Status::format_error;
  }
  uint64_t count = rd16(p + eocd + 10);
  uint64_t cd_size = rd32(p + eocd + 12);
  uint64_t cd_off = rd32(p + eocd + 16);
  if (rd16(p + eocd + 4) != 0 || rd16(p + eocd + 6) != 0 || rd16(p + eocd + 8) != count) {
    set_err(err, "multi-disk zip archives are not supported");
    return Status::unsupported;
  }
  // Zip64: the locator sits right before the classic record.
  if (eocd >= 20 && rd32(p + eocd - 20) == 0x07064b50) {
    const uint64_t z = rd64(p + eocd - 20 + 8);
    if (z > n || n - z < 56 || rd32(p + z) != 0x06064b50) {
      set_err(err, "bad zip64 end-of-central-directory record");
      return Status::format_error;
    }
    count = rd64(p + z + 32);
    cd_size = rd64(p + z + 40);
    cd_off = rd64(p + z + 48);
  } else if (count == 0xFFFF || cd_size == 0xFFFFFFFFu || cd_off == 0xFFFFFFFFu) {
    set_err(err, "zip64 archive without a zip64 locator");
    return Status::format_error;
  }
  if (cd_off > n || cd_size > n - cd_off) {
    set_err(err, "zip central directory lies outside the file (truncated archive?)");
    return Status::format_error;
  }
  if (count > cd_size / 46) {
    set_err(err, "zip central directory too small for " + std::to_string(count) + " entries");
    return Status::format_error;
  }
  entries->reserve(size_t(count));
  size_t q = size_t(cd_off);
  const size_t cd_end = size_t(cd_off + cd_size);
  for (uint64_t k = 0; k < count; ++k) {
    if (cd_end - q < 46 || rd32(p + q) != 0x02014b50) {
      set_err(err, "bad zip central directory entry " + std::to_string(k));
      return Status::format_error;
    }
    const uint16_t flags = rd16(p + q + 8);
    const uint16_t method = rd16(p + q + 10);
    uint64_t csize = rd32(p + q + 20);
    uint64_t usize = rd32(p + q + 24);
    const size_t nl = rd16(p + q + 28), el = rd16(p + q + 30), cl = rd16(p + q + 32);
    uint64_t loff = rd32(p + q + 42);
    if (cd_end - q - 46 < nl + el + cl) {
      set_err(err, "zip central directory entry " + std::to_string(k) + " is truncated");
      return Status::format_error;
    }
    ZipEntry e;
    e.name.assign(reinterpret_cast<const char*>(p + q + 46), nl);
    // Zip64 extended information: present fields follow the order usize, csize, offset.
    const uint8_t* x = p + q + 46 + nl;
    for (size_t xo = 0; xo + 4 <= el;) {
      const uint16_t id = rd16(x + xo), len = rd16(x + xo + 2);
      if (xo + 4 + len > el) break;
      if (id == 0x0001) {
        const uint8_t* f = x + xo + 4;
        size_t avail = len;
        auto take = [&](uint64_t* v) {
          if (*v != 0xFFFFFFFFu) return true;
          if (avail < 8) return false;
          *v = rd64(f);
          f += 8;
          avail -= 8;
          return true;
        };
        if (!take(&usize) || !take(&csize) || !take(&loff)) {
          set_err(err, "bad zip64 extra field for '" + e.name + "'");
          return Status::format_error;
        }
      }
      xo += 4 + len;
    }
    if (flags & 1) {
      set_err(err, "zip entry '" + e.name + "' is encrypted");
      return Status::unsupported;
    }
    if (method != 0) {
      set_err(err, "zip entry '" + e.name + "' is compressed (method " + std::to_string(method) +
                       "); torch.save writes uncompressed entries, re-save the checkpoint without "
                       "compression");
      return Status::unsupported;
    }
    if (csize != usize) {
      set_err(err, "zip entry '" + e.name + "' is stored but its sizes differ");
      return Status::format_error;
    }
    if (loff > n || n - loff < 30 || rd32(p + loff) != 0x04034b50) {
      set_err(err, "zip entry '" + e.name + "': bad local header (truncated archive?)");
      return Status::format_error;
    }
    const uint64_t data = loff + 30 + rd16(p + loff + 26) + rd16(p + loff + 28);
    if (data > n || usize > n - data) {
      set_err(err, "zip entry '" + e.name + "' extends past the end of the file (" +
                       std::to_string(n) + " bytes): truncated archive");
      return Status::format_error;
    }
    e.data_offset = data;
    e.size = usize;
    e.method = method;
    entries->push_back(std::move(e));
    q += 46 + nl + el + cl;
  }
  return Status::ok;
}

PthCheckpoint::~PthCheckpoint() { reset(); }

void PthCheckpoint::reset() {
  map_.close();
  base_ = nullptr;
  size_ = 0;
  tensors.clear();
  storages_.clear();
  index_.clear();
  constructor_.clear();
  args_type_.clear();
  prefix_.clear();
  has_epoch_ = false;
  epoch_ = 0;
  stripped_module_ = 0;
}

Status PthCheckpoint::open(const std::string& path, std::string* err) {
  reset();
  const Status ms = map_.open(path, "checkpoint", err);
  if (ms != Status::ok) return ms;
  base_ = map_.data();
  size_ = map_.size();
  std::string e;
  const Status s = parse(&e);
  if (s != Status::ok) {
    set_err(err, path + ": " + e);
    reset();
  }
  return s;
}

Status PthCheckpoint::open_memory(const void* data, size_t size, std::string* err) {
  reset();
  if (!data && size) {
    set_err(err, "null checkpoint buffer");
    return Status::invalid_argument;
  }
  base_ = static_cast<const uint8_t*>(data);
  size_ = size;
  const Status s = parse(err);
  if (s != Status::ok) reset();
  return s;
}

Status PthCheckpoint::parse(std::string* err) {
  std::vector<ZipEntry> entries;
  Status s = zip_read_directory(base_, size_, &entries, err);
  if (s != Status::ok) return s;
  Archive ar;
  ar.base = base_;
  ar.size = size_;
  const ZipEntry* pkl = nullptr;
  for (const ZipEntry& e : entries) {
    if (!ar.by_name.emplace(e.name, &e).second) {
      set_err(err, "zip archive has two entries named '" + e.name + "'");
      return Status::format_error;
    }
    const std::string suffix = "data.pkl";
    if (e.name.size() >= suffix.size() &&
        e.name.compare(e.name.size() - suffix.size(), suffix.size(), suffix) == 0 &&
        (e.name.size() == suffix.size() || e.name[e.name.size() - suffix.size() - 1] == '/')) {
      if (pkl) {
        set_err(err, "archive has more than one data.pkl ('" + pkl->name + "', '" + e.name + "')");
        return Status::format_error;
      }
      pkl = &e;
    }
  }
  if (!pkl) {
    set_err(err, "no data.pkl in the archive: not a torch.save checkpoint");
    return Status::format_error;
  }
  ar.prefix = pkl->name.substr(0, pkl->name.size() - 8);
  prefix_ = ar.prefix;
  const auto bo = ar.by_name.find(ar.prefix + "byteorder");
  if (bo != ar.by_name.end()) {
    const std::string order(reinterpret_cast<const char*>(base_ + bo->second->data_offset),
                            size_t(std::min<uint64_t>(bo->second->size, 16)));
    if (order != "little") {
      set_err(err, "checkpoint byte order is '" + order + "'; only little-endian is supported");
      return Status::unsupported;
    }
  }

  Unpickler vm(base_ + pkl->data_offset, size_t(pkl->size), ar, &storages_);
  Obj* root = nullptr;
  s = vm.run(&root, err);
  if (s != Status::ok) return s;
  if (!root || root->kind != Obj::dict) {
    set_err(err, std::string("checkpoint top level is a ") + (root ? kind_name(root->kind) : "?") +
                     ", expected a dict {'model': state_dict, 'args': ...}");
    return Status::format_error;
  }
  Obj* sd = dict_get(root, "model");
  if (!sd) sd = dict_get(root, "state_dict");
  if (!sd) {
    set_err(err, "checkpoint has no 'model' entry (the state dict)");
    return Status::format_error;
  }
  if (sd->kind != Obj::dict) {
    set_err(err, std::string("checkpoint 'model' entry is a ") + kind_name(sd->kind) + " (" +
                     global_name(sd) + "), expected a state dict");
    return Status::format_error;
  }
  for (const auto& kv : sd->kv) {
    if (!kv.first || kv.first->kind != Obj::str) {
      set_err(err, "state dict has a key that is not a string");
      return Status::format_error;
    }
    std::string name = kv.first->s;
    if (!kv.second || kv.second->kind != Obj::tensor) {
      set_err(err, "state dict entry '" + name + "' is not a tensor (it is a " +
                       (kv.second ? std::string(kind_name(kv.second->kind)) + " " +
                                        (kv.second->kind == Obj::object ? global_name(kv.second)
                                                                        : std::string())
                                  : std::string("?")) +
                       ")");
      return Status::format_error;
    }
    if (name.compare(0, 7, "module.") == 0) {
      name = name.substr(7);
      ++stripped_module_;
    }
    const RawTensor& r = vm.tensors()[size_t(kv.second->index)];
    PthTensor t;
    t.name = name;
    t.shape = r.shape;
    t.stride = r.stride;
    t.offset = r.offset;
    t.storage = r.storage;
    if (!index_.emplace(name, tensors.size()).second) {
      set_err(err, "state dict has the tensor '" + name + "' twice");
      return Status::format_error;
    }
    tensors.push_back(std::move(t));
  }
  if (Obj* args = dict_get(root, "args")) {
    args_type_ = global_name(args);
    extract_constructor(args, &constructor_);
  }
  if (Obj* ep = dict_get(root, "epoch")) {
    if (ep->kind == Obj::integer) {
      has_epoch_ = true;
      epoch_ = ep->i;
    }
  }
  return Status::ok;
}

const PthTensor* PthCheckpoint::find(const std::string& name) const {
  // The public list may have been edited: fall back to a scan when the index is stale.
  const auto it = index_.find(name);
  if (it != index_.end() && it->second < tensors.size() && tensors[it->second].name == name)
    return &tensors[it->second];
  for (const PthTensor& t : tensors)
    if (t.name == name) return &t;
  return nullptr;
}

namespace {

float half_to_float(uint16_t h) {
  const uint32_t sign = uint32_t(h & 0x8000) << 16;
  uint32_t exp = (h >> 10) & 0x1f;
  uint32_t man = h & 0x3ff;
  uint32_t bits;
  if (exp == 0) {
    if (man == 0) {
      bits = sign;
    } else {  // subnormal
      exp = 127 - 15 + 1;
      while (!(man & 0x400)) {
        man <<= 1;
        --exp;
      }
      man &= 0x3ff;
      bits = sign | (exp << 23) | (man << 13);
    }
  } else if (exp == 0x1f) {
    bits = sign | 0x7f800000u | (man << 13);
  } else {
    bits = sign | ((exp + 127 - 15) << 23) | (man << 13);
  }
  float f;
  std::memcpy(&f, &bits, 4);
  return f;
}

// Checks a (possibly edited) view against its storage. Returns "" when it fits.
std::string check_view(const PthTensor& t, const std::vector<PthStorage>& storages) {
  if (t.storage < 0 || size_t(t.storage) >= storages.size()) return "has no storage";
  if (t.shape.size() != t.stride.size()) return "has mismatched shape and stride";
  const PthStorage& s = storages[size_t(t.storage)];
  int64_t numel = 1, last = t.offset;
  if (t.offset < 0) return "has a negative offset";
  for (size_t d = 0; d < t.shape.size(); ++d) {
    if (t.shape[d] < 0 || t.stride[d] < 0) return "has a negative size or stride";
    if (!mul_ok(numel, t.shape[d], &numel)) return "is too large";
  }
  if (numel == 0) return "";
  for (size_t d = 0; d < t.shape.size(); ++d) {
    int64_t span;
    if (!mul_ok(t.shape[d] - 1, t.stride[d], &span) || !add_ok(last, span, &last))
      return "is too large";
  }
  if (last >= s.numel || numel > s.numel)
    return "does not fit in its storage '" + s.key + "' (" + std::to_string(s.numel) + " elements)";
  return "";
}

}  // namespace

const void* PthCheckpoint::f32_bytes(const PthTensor& t) const {
  if (!host_little_endian() || !check_view(t, storages_).empty() || !t.contiguous()) return nullptr;
  const PthStorage& s = storages_[size_t(t.storage)];
  if (s.dtype != PthDType::f32) return nullptr;
  return s.data + size_t(t.offset) * 4;
}

Status PthCheckpoint::to_f32(const PthTensor& t, float* dst, size_t dst_count,
                             std::string* err) const {
  const std::string bad = check_view(t, storages_);
  if (!bad.empty()) {
    set_err(err, "tensor '" + t.name + "' " + bad);
    return Status::format_error;
  }
  const int64_t numel = t.numel();
  if (numel < 0 || uint64_t(numel) > dst_count) {
    set_err(err, "tensor '" + t.name + "': destination too small");
    return Status::invalid_argument;
  }
  const PthStorage& s = storages_[size_t(t.storage)];
  if (s.dtype == PthDType::other) {
    set_err(err, "tensor '" + t.name + "' has storage type " + s.type_name +
                     ", not a floating-point type");
    return Status::unsupported;
  }
  if (numel == 0) return Status::ok;
  const size_t nd = t.shape.size();
  std::vector<int64_t> idx(nd, 0);
  int64_t src = t.offset;
  for (int64_t k = 0; k < numel; ++k) {
    const uint8_t* b = s.data + size_t(src) * s.elem_size;
    float v;
    switch (s.dtype) {
      case PthDType::f32: {
        const uint32_t u = rd32(b);
        std::memcpy(&v, &u, 4);
        break;
      }
      case PthDType::f16:
        v = half_to_float(rd16(b));
        break;
      case PthDType::bf16: {
        const uint32_t u = uint32_t(rd16(b)) << 16;
        std::memcpy(&v, &u, 4);
        break;
      }
      case PthDType::f64: {
        const uint64_t u = rd64(b);
        double d;
        std::memcpy(&d, &u, 8);
        v = float(d);
        break;
      }
      default:
        v = 0;
        break;
    }
    dst[k] = v;
    // Advance the multi-index (innermost first).
    for (size_t d = nd; d-- > 0;) {
      if (++idx[d] < t.shape[d]) {
        src += t.stride[d];
        break;
      }
      src -= (t.shape[d] - 1) * t.stride[d];
      idx[d] = 0;
    }
  }
  return Status::ok;
}

Status PthCheckpoint::to_f32(const PthTensor& t, std::vector<float>* out, std::string* err) const {
  const std::string bad = check_view(t, storages_);
  if (!bad.empty()) {
    set_err(err, "tensor '" + t.name + "' " + bad);
    return Status::format_error;
  }
  out->assign(size_t(t.numel()), 0.0f);
  return to_f32(t, out->data(), out->size(), err);
}

}  // namespace mut3r
