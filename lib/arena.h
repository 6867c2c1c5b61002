// Arena: the one buffer all of a stream's activations live in.
//
// The forward pass allocates from the arena like a stack (ArenaScope releases on scope exit),
// so buffers whose lifetimes do not overlap share memory. Planning runs the same forward pass
// in "plan" mode: allocations return placeholder addresses, no kernel runs, and the peak
// offset is the arena size. The real run then gets identical offsets from the real base.
#pragma once

#include <cstddef>
#include <cstdint>

namespace mut3r {

class Arena {
 public:
  static constexpr size_t kAlign = 64;

  // Plan mode: nothing is touched; only offsets are tracked.
  void begin_plan() {
    base_ = reinterpret_cast<uint8_t*>(uintptr_t(kAlign));
    size_ = SIZE_MAX / 2;
    plan_ = true;
    top_ = peak_ = 0;
  }
  // Run mode over a real buffer of `size` bytes (aligned to kAlign).
  void begin_run(void* base, size_t size) {
    base_ = static_cast<uint8_t*>(base);
    size_ = size;
    plan_ = false;
    top_ = peak_ = 0;
  }
  bool planning() const { return plan_; }

  // Returns kAlign-aligned storage for n floats, or nullptr if a run overflows its buffer
  // (which a correct plan never lets happen).
  float* alloc_f32(size_t n) { return static_cast<float*>(alloc_bytes(n * sizeof(float))); }
  int32_t* alloc_i32(size_t n) { return static_cast<int32_t*>(alloc_bytes(n * sizeof(int32_t))); }
  void* alloc_bytes(size_t bytes) {
    const size_t off = top_;
    const size_t end = off + ((bytes + kAlign - 1) / kAlign) * kAlign;
    if (end > size_) {
      overflow_ = true;
      return nullptr;
    }
    top_ = end;
    if (top_ > peak_) peak_ = top_;
    return base_ + off;
  }

  size_t mark() const { return top_; }
  void release(size_t mark) { top_ = mark; }
  size_t peak() const { return peak_; }
  bool overflowed() const { return overflow_; }

 private:
  uint8_t* base_ = nullptr;
  size_t size_ = 0;
  size_t top_ = 0;
  size_t peak_ = 0;
  bool plan_ = true;
  bool overflow_ = false;
};

// Releases everything allocated in its lifetime.
class ArenaScope {
 public:
  explicit ArenaScope(Arena& a) : a_(a), mark_(a.mark()) {}
  ~ArenaScope() { a_.release(mark_); }
  ArenaScope(const ArenaScope&) = delete;
  ArenaScope& operator=(const ArenaScope&) = delete;

 private:
  Arena& a_;
  size_t mark_;
};

}  // namespace mut3r
