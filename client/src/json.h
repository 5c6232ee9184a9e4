#pragma once
// A minimal JSON value for the client's --json output (objects keep insertion order).

#include <cmath>
#include <cstdint>
#include <cstdio>
#include <map>
#include <memory>
#include <string>
#include <utility>
#include <variant>
#include <vector>

namespace mps::client {

class Json {
 public:
  using Object = std::vector<std::pair<std::string, Json>>;
  using Array = std::vector<Json>;

  Json() : value_(nullptr) {}
  Json(std::nullptr_t) : value_(nullptr) {}
  Json(bool b) : value_(b) {}
  Json(int v) : value_(double(v)) {}
  Json(long v) : value_(double(v)) {}
  Json(unsigned v) : value_(double(v)) {}
  Json(unsigned long v) : value_(double(v)) {}
  Json(unsigned long long v) : value_(double(v)) {}
  Json(long long v) : value_(double(v)) {}
  Json(double v) : value_(v) {}
  Json(const char* s) : value_(std::string(s)) {}
  Json(std::string s) : value_(std::move(s)) {}
  static Json object() { Json j; j.value_ = Object{}; return j; }
  static Json array() { Json j; j.value_ = Array{}; return j; }

  /// Adds or replaces a key of an object.
  Json& set(const std::string& key, Json value) {
    auto& o = std::get<Object>(value_);
    for (auto& [k, v] : o) {
      if (k == key) { v = std::move(value); return *this; }
    }
    o.emplace_back(key, std::move(value));
    return *this;
  }
  /// Appends to an array.
  Json& push(Json value) {
    std::get<Array>(value_).push_back(std::move(value));
    return *this;
  }

  std::string dump() const {
    std::string out;
    write(out);
    return out;
  }

 private:
  static void write_string(std::string& out, const std::string& s) {
    out += '"';
    for (unsigned char c : s) {
      switch (c) {
        case '"': out += "\\\""; break;
        case '\\': out += "\\\\"; break;
        case '\n': out += "\\n"; break;
        case '\t': out += "\\t"; break;
        case '\r': out += "\\r"; break;
        default:
          if (c < 0x20) {
            char buf[8];
            std::snprintf(buf, sizeof buf, "\\u%04x", c);
            out += buf;
          } else {
            out += char(c);
          }
      }
    }
    out += '"';
  }
  void write(std::string& out) const {
    if (std::holds_alternative<std::nullptr_t>(value_)) {
      out += "null";
    } else if (const bool* b = std::get_if<bool>(&value_)) {
      out += *b ? "true" : "false";
    } else if (const double* d = std::get_if<double>(&value_)) {
      if (!std::isfinite(*d)) { out += "null"; return; }
      char buf[32];
      if (*d == std::floor(*d) && std::fabs(*d) < 1e15) {
        std::snprintf(buf, sizeof buf, "%.0f", *d);
      } else {
        std::snprintf(buf, sizeof buf, "%.9g", *d);
      }
      out += buf;
    } else if (const std::string* s = std::get_if<std::string>(&value_)) {
      write_string(out, *s);
    } else if (const Object* o = std::get_if<Object>(&value_)) {
      out += '{';
      bool first = true;
      for (const auto& [k, v] : *o) {
        if (!first) out += ',';
        first = false;
        write_string(out, k);
        out += ':';
        v.write(out);
      }
      out += '}';
    } else if (const Array* a = std::get_if<Array>(&value_)) {
      out += '[';
      for (std::size_t i = 0; i < a->size(); ++i) {
        if (i) out += ',';
        (*a)[i].write(out);
      }
      out += ']';
    }
  }

  std::variant<std::nullptr_t, bool, double, std::string, Object, Array> value_;
};

}  // namespace mps::client
