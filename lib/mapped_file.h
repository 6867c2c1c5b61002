// A whole regular file mapped read-only (the GGUF loader and the checkpoint reader share it).
#pragma once

#include <cstddef>
#include <cstdint>
#include <string>

#include "huge_pages.h"
#include "mut3r/status.h"

namespace mut3r {

class MappedFile {
 public:
  MappedFile() = default;
  ~MappedFile() { close(); }
  MappedFile(const MappedFile&) = delete;
  MappedFile& operator=(const MappedFile&) = delete;

  // `what` names the expected content in messages ("GGUF file", "checkpoint"). With `read`,
  // the file is read into anonymous memory (2 MiB pages where the kernel gives them, then
  // made read-only) instead of being mapped: its pages are then the process's own, which
  // costs a read at load but spares the TLB misses and page-table work of 4 KiB file pages.
  Status open(const std::string& path, const char* what, std::string* err, bool read = false);
  void close();
  const uint8_t* data() const { return data_; }
  size_t size() const { return size_; }

 private:
  const uint8_t* data_ = nullptr;
  size_t size_ = 0;
  HugePageBuffer read_;  // the file's bytes when read in (else empty: data_ maps the file)
};

}  // namespace mut3r
