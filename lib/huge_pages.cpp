#include "huge_pages.h"

#include <sys/mman.h>

#include <cstdint>

namespace mut3r {

namespace {
constexpr size_t kHugePage = size_t(2) << 20;
}

bool HugePageBuffer::allocate(size_t bytes) {
  release();
  if (bytes == 0 || bytes > SIZE_MAX - 2 * kHugePage) return false;
  const size_t len = (bytes + kHugePage - 1) / kHugePage * kHugePage;
  // One extra huge page of slack: mmap only promises 4 KiB alignment.
  const size_t map_len = len + kHugePage;
  void* m = mmap(nullptr, map_len, PROT_READ | PROT_WRITE, MAP_PRIVATE | MAP_ANONYMOUS, -1, 0);
  if (m == MAP_FAILED) return false;
  const uintptr_t lo = reinterpret_cast<uintptr_t>(m);
  const uintptr_t base = (lo + kHugePage - 1) / kHugePage * kHugePage;
  // Unmap the slack on both sides, so only the aligned range stays mapped.
  if (base > lo) munmap(m, base - lo);
  const uintptr_t end = lo + map_len, used_end = base + len;
  if (end > used_end) munmap(reinterpret_cast<void*>(used_end), end - used_end);
  data_ = reinterpret_cast<void*>(base);
  size_ = len;
#ifdef MADV_HUGEPAGE
  madvise(data_, len, MADV_HUGEPAGE);  // a hint; 4 KiB pages without transparent huge pages
#endif
  return true;
}

void HugePageBuffer::protect_read_only() {
  if (data_) mprotect(data_, size_, PROT_READ);
}

void HugePageBuffer::release() {
  if (data_) munmap(data_, size_);
  data_ = nullptr;
  size_ = 0;
}

}  // namespace mut3r
