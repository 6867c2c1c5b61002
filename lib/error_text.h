// The two helpers every loader's and the converter's error messages use (library internal).
#pragma once

#include <cstdint>
#include <string>
#include <vector>

namespace mut3r {

// *err = msg when the caller asked for a message.
inline void set_err(std::string* err, const std::string& msg) {
  if (err) *err = msg;
}

// A shape as "[2, 3, 4]".
inline std::string shape_str(const std::vector<int64_t>& s) {
  std::string r = "[";
  for (size_t i = 0; i < s.size(); ++i) r += (i ? ", " : "") + std::to_string(s[i]);
  return r + "]";
}

}  // namespace mut3r
