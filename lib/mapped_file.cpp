#include "mapped_file.h"

#include <fcntl.h>
#include <sys/mman.h>
#include <sys/stat.h>
#include <unistd.h>

#include <algorithm>
#include <cerrno>
#include <cstring>

namespace mut3r {

Status MappedFile::open(const std::string& path, const char* what, std::string* err, Access how) {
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
  if (how != Access::read) {
    // map_all: the pages come in now (the file read where it is not cached). MAP_POPULATE
    // where the kernel has it; a read of each page covers systems and emulators that ignore
    // it (and finds the pages already there after it).
    int flags = MAP_PRIVATE;
#ifdef MAP_POPULATE
    if (how == Access::map_all) flags |= MAP_POPULATE;
#endif
    void* m = mmap(nullptr, size, PROT_READ, flags, fd, 0);
    ::close(fd);
    if (m == MAP_FAILED) return fail(Status::io_error, "cannot map '" + path + "': " + std::strerror(errno));
    if (how == Access::map_all) {
      const long page = sysconf(_SC_PAGESIZE);
      const size_t step = page > 0 ? size_t(page) : 4096;
      const volatile uint8_t* bytes = static_cast<const uint8_t*>(m);
      for (size_t off = 0; off < size; off += step) (void)bytes[off];
    }
    data_ = static_cast<const uint8_t*>(m);
    size_ = size;
    return Status::ok;
  }
  if (!read_.allocate(size)) {
    ::close(fd);
    return fail(Status::out_of_memory, "cannot allocate " + std::to_string(size) + " bytes for '" + path + "'");
  }
  uint8_t* m = static_cast<uint8_t*>(read_.data());
  size_t done = 0;
  while (done < size) {
    const ssize_t r = pread(fd, m + done, std::min(size - done, size_t(1) << 26), off_t(done));
    if (r < 0 && errno == EINTR) continue;
    if (r <= 0) {
      const std::string why = r < 0 ? std::strerror(errno) : "the file shrank while being read";
      ::close(fd);
      read_.release();
      return fail(Status::io_error, "cannot read '" + path + "': " + why);
    }
    done += size_t(r);
  }
#ifdef POSIX_FADV_DONTNEED
  posix_fadvise(fd, 0, 0, POSIX_FADV_DONTNEED);  // the page cache's copy is not needed again
#endif
  ::close(fd);
  read_.protect_read_only();  // immutable from here, as a mapping of the file would be
  data_ = m;
  size_ = size;
  return Status::ok;
}

void MappedFile::close() {
  if (data_ && !read_.data()) munmap(const_cast<uint8_t*>(data_), size_);
  read_.release();
  data_ = nullptr;
  size_ = 0;
}

}  // namespace mut3r
