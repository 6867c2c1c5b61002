#include "mapped_file.h"

#include <fcntl.h>
#include <sys/mman.h>
#include <sys/stat.h>
#include <unistd.h>

#include <cerrno>
#include <cstring>

namespace mut3r {

Status MappedFile::open(const std::string& path, const char* what, std::string* err) {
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
  void* m = mmap(nullptr, size_t(st.st_size), PROT_READ, MAP_PRIVATE, fd, 0);
  ::close(fd);
  if (m == MAP_FAILED) return fail(Status::io_error, "cannot map '" + path + "': " + std::strerror(errno));
  data_ = static_cast<const uint8_t*>(m);
  size_ = size_t(st.st_size);
  return Status::ok;
}

void MappedFile::close() {
  if (data_) munmap(const_cast<uint8_t*>(data_), size_);
  data_ = nullptr;
  size_ = 0;
}

}  // namespace mut3r
