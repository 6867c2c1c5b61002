// A small JSON reader for the golden data's descriptions (config.json, tensors.json,
// variant.json, info.json): a malformed file fails the test that reads it.
#pragma once

#include <doctest/doctest.h>

#include <cctype>
#include <cstdint>
#include <cstdlib>
#include <string>
#include <utility>
#include <vector>

#include "test_util.h"

namespace test {

struct Json {
  enum Kind { null, boolean, number, string, array, object } kind = null;
  bool b = false;
  double num = 0;
  std::string str;
  std::vector<Json> arr;
  std::vector<std::pair<std::string, Json>> obj;

  const Json& operator[](const std::string& k) const {
    static const Json none;
    for (const auto& kv : obj)
      if (kv.first == k) return kv.second;
    return none;
  }
  bool has(const std::string& k) const {
    for (const auto& kv : obj)
      if (kv.first == k) return true;
    return false;
  }
  const Json& operator[](size_t i) const { return arr.at(i); }
  int64_t i() const { return int64_t(num); }
};

struct JsonParser {
  const std::string& s;
  size_t p = 0;
  // The character at p; running off the end is a malformed file.
  char at() const {
    REQUIRE_MESSAGE(p < s.size(), "JSON ends early");
    return s[p];
  }
  void ws() {
    while (p < s.size() && std::isspace(static_cast<unsigned char>(s[p]))) ++p;
  }
  Json value() {
    ws();
    Json j;
    REQUIRE(p < s.size());
    const char c = at();
    if (c == '{') {
      j.kind = Json::object;
      ++p;
      ws();
      if (at() == '}') return ++p, j;
      for (;;) {
        Json k = value();
        ws();
        REQUIRE(at() == ':');
        ++p;
        j.obj.emplace_back(k.str, value());
        ws();
        if (at() == ',')
          ++p;
        else {
          REQUIRE(at() == '}');
          ++p;
          return j;
        }
      }
    }
    if (c == '[') {
      j.kind = Json::array;
      ++p;
      ws();
      if (at() == ']') return ++p, j;
      for (;;) {
        j.arr.push_back(value());
        ws();
        if (at() == ',')
          ++p;
        else {
          REQUIRE(at() == ']');
          ++p;
          return j;
        }
      }
    }
    if (c == '"') {
      j.kind = Json::string;
      ++p;
      while (at() != '"') {
        if (at() == '\\') {
          ++p;
          const char e = (at(), s[p++]);
          j.str += e == 'n' ? '\n' : e == 't' ? '\t' : e;
        } else {
          j.str += (at(), s[p++]);
        }
      }
      ++p;
      return j;
    }
    if (s.compare(p, 4, "true") == 0) {
      p += 4;
      j.kind = Json::boolean;
      j.b = true;
      return j;
    }
    if (s.compare(p, 5, "false") == 0) {
      p += 5;
      j.kind = Json::boolean;
      return j;
    }
    if (s.compare(p, 4, "null") == 0) {
      p += 4;
      return j;
    }
    char* end = nullptr;
    j.kind = Json::number;
    j.num = std::strtod(s.c_str() + p, &end);
    REQUIRE(end != s.c_str() + p);
    p = size_t(end - s.c_str());
    return j;
  }
};

inline Json load_json(const std::string& path) {
  const std::vector<uint8_t> b = read_bytes(path);
  const std::string s(b.begin(), b.end());
  JsonParser jp{s};
  return jp.value();
}

}  // namespace test
