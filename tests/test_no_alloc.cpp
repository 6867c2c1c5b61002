// Stream::step() must not touch the heap: this binary replaces the global allocator (operator
// new/delete and malloc/calloc/realloc/free) with counting versions and runs several frames of
// both golden models, the first frame included.
#include <doctest/doctest.h>

#include <atomic>
#include <cstdlib>
#include <new>
#include <string>
#include <vector>

#include "mut3r/mut3r.h"
#include "test_util.h"

extern "C" {
void* __libc_malloc(size_t);
void* __libc_calloc(size_t, size_t);
void* __libc_realloc(void*, size_t);
void __libc_free(void*);
void* __libc_memalign(size_t, size_t);
}

namespace {
std::atomic<long> g_allocs{0};
std::atomic<bool> g_counting{false};
inline void count() {
  if (g_counting.load(std::memory_order_relaxed)) g_allocs.fetch_add(1, std::memory_order_relaxed);
}
}  // namespace

extern "C" {
void* malloc(size_t n) {
  count();
  return __libc_malloc(n);
}
void* calloc(size_t a, size_t b) {
  count();
  return __libc_calloc(a, b);
}
void* realloc(void* p, size_t n) {
  count();
  return __libc_realloc(p, n);
}
void free(void* p) { __libc_free(p); }
void* aligned_alloc(size_t al, size_t n) {
  count();
  return __libc_memalign(al, n);
}
int posix_memalign(void** out, size_t al, size_t n) {
  count();
  *out = __libc_memalign(al, n);
  return *out ? 0 : 12;
}
}

void* operator new(size_t n) {
  count();
  void* p = __libc_malloc(n ? n : 1);
  if (!p) throw std::bad_alloc();
  return p;
}
void* operator new[](size_t n) { return operator new(n); }
void* operator new(size_t n, const std::nothrow_t&) noexcept {
  count();
  return __libc_malloc(n ? n : 1);
}
void* operator new[](size_t n, const std::nothrow_t& t) noexcept { return operator new(n, t); }
void operator delete(void* p) noexcept { __libc_free(p); }
void operator delete[](void* p) noexcept { __libc_free(p); }
void operator delete(void* p, size_t) noexcept { __libc_free(p); }
void operator delete[](void* p, size_t) noexcept { __libc_free(p); }

TEST_CASE("the counting allocator sees allocations (the test can fail)") {
  g_allocs = 0;
  g_counting = true;
  std::vector<int>* v = new std::vector<int>(100);
  void* m = std::malloc(10);
  g_counting = false;
  std::free(m);
  delete v;
  CHECK(g_allocs.load() >= 3);
}

TEST_CASE("Stream::step does no heap allocation, from the first frame on") {
  // f32 and the quantized conversions (the Q8_0 int8 path takes its scratch from the arena).
  for (const char* file : {"tiny-linear", "tiny-dpt", "tiny-linear-q8_0", "tiny-dpt-q8_0", "tiny-dpt-f16"}) {
    CAPTURE(file);
    const std::string f = file;
    const std::string name = f.substr(0, f.find('-', 5));  // the golden model the file came from
    mut3r::Model model;
    std::string err;
    REQUIRE_MESSAGE(model.load(test::out_dir() + "/" + f + ".gguf", &err) == mut3r::Status::ok, err);
    std::vector<mut3r::NpyArray> frames;
    for (int t = 0; t < 4; t++)
      frames.push_back(test::load_npy(test::golden(name) + "/inputs/img_" + test::frame_tag(t) + ".npy"));
    mut3r::StreamOptions opt;
    opt.height = int(frames[0].shape[2]);
    opt.width = int(frames[0].shape[3]);
    for (int variant = 0; variant < 5; variant++) {
      // 0: ungated, own arena; 1: ungated, caller's arena; 2: two-pass gating; 3: streaming;
      // 4: two-pass, self-view maps only.
      const bool caller_arena = variant == 1;
      opt.gate.enabled = variant >= 2;
      opt.gate.mode = variant == 3 ? mut3r::GateMode::streaming : mut3r::GateMode::two_pass;
      opt.outputs = variant == 4 ? unsigned(mut3r::output_self) : unsigned(mut3r::output_all);
      CAPTURE(variant);
      std::vector<unsigned char> buf;
      if (caller_arena) {
        size_t bytes = 0;
        REQUIRE(mut3r::Stream::plan_arena_bytes(model, opt, &bytes, &err) == mut3r::Status::ok);
        buf.resize(bytes + 64);
        uintptr_t p = reinterpret_cast<uintptr_t>(buf.data());
        opt.arena = reinterpret_cast<void*>((p + 63) / 64 * 64);
        opt.arena_size = bytes;
      }
      mut3r::Stream stream;
      REQUIRE_MESSAGE(stream.create(model, opt, &err) == mut3r::Status::ok, err);
      mut3r::FrameOutputs out;
      g_allocs = 0;
      g_counting = true;
      bool ok = true;
      for (int rep = 0; rep < 2; rep++) {
        for (const auto& f : frames) ok = ok && stream.step(f.data.data(), &out) == mut3r::Status::ok;
        stream.reset();
      }
      g_counting = false;
      CHECK(ok);
      CHECK(g_allocs.load() == 0);
      opt.arena = nullptr;
      opt.arena_size = 0;
    }
  }
}
