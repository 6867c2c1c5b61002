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

  // How the bytes come in: map, mapped and faulted in page by page as they are read (the
  // checkpoint reader, which skips what it does not convert); map_all, mapped with every page
  // brought in before open() returns (a model's weights, all read every frame: the first frame
  // then does not fault them in); read, read into anonymous memory (2 MiB pages where the
  // kernel gives them, then made read-only): the process's own pages, which costs a read at
  // load but spares the TLB misses and page-table work of 4 KiB file pages.
  enum class Access { map, map_all, read };
  // `what` names the expected content in messages ("GGUF file", "checkpoint").
  Status open(const std::string& path, const char* what, std::string* err, Access how = Access::map);
  void close();
  const uint8_t* data() const { return data_; }
  size_t size() const { return size_; }

 private:
  const uint8_t* data_ = nullptr;
  size_t size_ = 0;
  HugePageBuffer read_;  // the file's bytes when read in (else empty: data_ maps the file)
};

}  // namespace mut3r
