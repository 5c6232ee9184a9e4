#pragma once
// Output of the benchmark: a small JSON value (machines) and Markdown tables (people).

#include <cstddef>
#include <map>
#include <memory>
#include <string>
#include <utility>
#include <vector>

namespace mps::bench {

/// A JSON value; objects keep their keys in insertion order so the file reads like the report.
class Json {
 public:
  Json() = default;  ///< null
  Json(bool b) : kind_(Kind::kBool), bool_(b) {}
  Json(double x) : kind_(Kind::kNumber), number_(x) {}
  Json(int x) : Json(static_cast<double>(x)) {}
  Json(long x) : Json(static_cast<double>(x)) {}
  Json(unsigned long x) : Json(static_cast<double>(x)) {}
  Json(unsigned x) : Json(static_cast<double>(x)) {}
  Json(long long x) : Json(static_cast<double>(x)) {}
  Json(unsigned long long x) : Json(static_cast<double>(x)) {}
  Json(std::string s) : kind_(Kind::kString), string_(std::move(s)) {}
  Json(const char* s) : Json(std::string(s)) {}

  static Json object() { Json j; j.kind_ = Kind::kObject; return j; }
  static Json array() { Json j; j.kind_ = Kind::kArray; return j; }

  /// Object member (created if missing; turns a null into an object).
  Json& operator[](const std::string& key);
  /// Appends to an array (turns a null into an array).
  Json& push(Json value);
  bool is_null() const { return kind_ == Kind::kNull; }

  std::string dump(int indent = 2) const;

 private:
  enum class Kind { kNull, kBool, kNumber, kString, kArray, kObject };
  void write(std::string& out, int indent, int depth) const;

  Kind kind_ = Kind::kNull;
  bool bool_ = false;
  double number_ = 0;
  std::string string_;
  std::vector<Json> items_;
  std::vector<std::pair<std::string, Json>> members_;
};

/// A Markdown table built row by row.
class MarkdownTable {
 public:
  explicit MarkdownTable(std::vector<std::string> header) : header_(std::move(header)) {}
  void add(std::vector<std::string> row) { rows_.push_back(std::move(row)); }
  bool empty() const { return rows_.empty(); }
  std::string str() const;

 private:
  std::vector<std::string> header_;
  std::vector<std::vector<std::string>> rows_;
};

/// printf-style number formatting for tables.
std::string fmt(const char* format, double value);
/// 1234567 -> "1,234,567".
std::string thousands(std::size_t n);
/// Bytes as "12.3 MiB".
std::string mib(std::size_t bytes);

}  // namespace mps::bench
