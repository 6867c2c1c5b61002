// A whole regular file mapped read-only (the GGUF loader and the checkpoint reader share it).
#pragma once

#include <cstddef>
#include <cstdint>
#include <string>

#include "mut3r/status.h"

namespace mut3r {

class MappedFile {
 public:
  MappedFile() = default;
  ~MappedFile() { close(); }
  MappedFile(const MappedFile&) = delete;
  MappedFile& operator=(const MappedFile&) = delete;

  // `what` names the expected content in messages ("GGUF file", "checkpoint").
  Status open(const std::string& path, const char* what, std::string* err);
  void close();
  const uint8_t* data() const { return data_; }
  size_t size() const { return size_; }

 private:
  const uint8_t* data_ = nullptr;
  size_t size_ = 0;
};

}  // namespace mut3r
