// Anonymous memory on 2 MiB boundaries, with transparent huge pages asked for (MADV_HUGEPAGE).
// The arena and read-in weights live in it: the engine walks them with large strides every
// frame, and with 4 KiB pages that costs TLB misses (more so under virtualisation). Without
// transparent huge pages the kernel gives 4 KiB pages and nothing else changes.
#pragma once

#include <cstddef>

namespace mut3r {

class HugePageBuffer {
 public:
  HugePageBuffer() = default;
  ~HugePageBuffer() { release(); }
  HugePageBuffer(const HugePageBuffer&) = delete;
  HugePageBuffer& operator=(const HugePageBuffer&) = delete;

  // bytes > 0, rounded up to whole 2 MiB pages; zero-filled. False if out of memory.
  bool allocate(size_t bytes);
  void release();
  // Read-only from here on (the read-in weights).
  void protect_read_only();
  void* data() const { return data_; }
  size_t size() const { return size_; }  // the rounded-up size

 private:
  void* data_ = nullptr;
  size_t size_ = 0;
};

}  // namespace mut3r
