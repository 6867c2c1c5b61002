#include "mapped_file.h"

#include <fcntl.h>
#include <sys/mman.h>
#include <sys/stat.h>
#include <unistd.h>

#include <cerrno>
#include <algorithm>
#include <cstring>

namespace mut3r {

Status MappedFile::open(const std::string& path, const char* what, std::string* err, bool read) {
  close();
  auto fail = [&](Status s, const std::string& m) {
    if (err) *err = m;
    return s;
  };
  const int fd = ::open(path.c_str(), O_RDONLY | O_CLOEXEC);
  if (fd < 0) return fail(Status::io_error, "cannot open '" + path + "': " + std::strerror(errno));
  struct stat st;
  if (fstat(fd, &st) != 0 || !S_ISREG(st.st_mode)) {
    ::close(fd);
    return fail(Status::io_error, "'" + path + "' is not a regular file");
  }
  if (st.st_size == 0) {
    ::close(fd);
    return fail(Status::format_error, "'" + path + "' is empty: not a " + what);
  }
  const size_t size = size_t(st.st_size);
  if (!read) {
    void* m = mmap(nullptr, size, PROT_READ, MAP_PRIVATE, fd, 0);
    ::close(fd);
    if (m == MAP_FAILED) return fail(Status::io_error, "cannot map '" + path + "': " + std::strerror(errno));
    data_ = static_cast<const uint8_t*>(m);
    size_ = mapped_ = size;
    return Status::ok;
  }
  constexpr size_t kHuge = size_t(2) << 20;
  const size_t len = (size + kHuge - 1) / kHuge * kHuge;
  void* m = mmap(nullptr, len, PROT_READ | PROT_WRITE, MAP_PRIVATE | MAP_ANONYMOUS, -1, 0);
  if (m == MAP_FAILED) {
    ::close(fd);
    return fail(Status::out_of_memory, "cannot allocate " + std::to_string(len) + " bytes for '" + path + "'");
  }
#ifdef MADV_HUGEPAGE
  madvise(m, len, MADV_HUGEPAGE);  // a hint: without transparent huge pages, 4 KiB pages
#endif
  size_t done = 0;
  while (done < size) {
    const ssize_t r = pread(fd, static_cast<uint8_t*>(m) + done, std::min(size - done, size_t(1) << 26), off_t(done));
    if (r < 0 && errno == EINTR) continue;
    if (r <= 0) {
      const std::string why = r < 0 ? std::strerror(errno) : "the file shrank while being read";
      ::close(fd);
      munmap(m, len);
      return fail(Status::io_error, "cannot read '" + path + "': " + why);
    }
    done += size_t(r);
  }
#ifdef POSIX_FADV_DONTNEED
  posix_fadvise(fd, 0, 0, POSIX_FADV_DONTNEED);  // the page cache's copy is not needed again
#endif
  ::close(fd);
  mprotect(m, len, PROT_READ);  // immutable from here, as a mapping of the file would be
  data_ = static_cast<const uint8_t*>(m);
  size_ = size;
  mapped_ = len;
  return Status::ok;
}

void MappedFile::close() {
  if (data_) munmap(const_cast<uint8_t*>(data_), mapped_);
  data_ = nullptr;
  size_ = mapped_ = 0;
}

}  // namespace mut3r
