#include "report.h"

#include <cmath>
#include <cstdio>

namespace mps::bench {
namespace {

void escape(std::string& out, const std::string& s) {
  out += '"';
  for (const char c : s) {
    switch (c) {
      case '"': out += "\\\""; break;
      case '\\': out += "\\\\"; break;
      case '\n': out += "\\n"; break;
      case '\r': out += "\\r"; break;
      case '\t': out += "\\t"; break;
      default:
        if (static_cast<unsigned char>(c) < 0x20) {
          char buf[8];
          std::snprintf(buf, sizeof buf, "\\u%04x", c);
          out += buf;
        } else {
          out += c;
        }
    }
  }
  out += '"';
}

}  // namespace

Json& Json::operator[](const std::string& key) {
  if (kind_ == Kind::kNull) kind_ = Kind::kObject;
  for (auto& [k, v] : members_) {
    if (k == key) return v;
  }
  members_.emplace_back(key, Json());
  return members_.back().second;
}

Json& Json::push(Json value) {
  if (kind_ == Kind::kNull) kind_ = Kind::kArray;
  items_.push_back(std::move(value));
  return items_.back();
}

std::string Json::dump(int indent) const {
  std::string out;
  write(out, indent, 0);
  out += '\n';
  return out;
}

void Json::write(std::string& out, int indent, int depth) const {
  const std::string pad(static_cast<std::size_t>(indent * (depth + 1)), ' ');
  const std::string close_pad(static_cast<std::size_t>(indent * depth), ' ');
  switch (kind_) {
    case Kind::kNull: out += "null"; break;
    case Kind::kBool: out += bool_ ? "true" : "false"; break;
    case Kind::kNumber: {
      if (!std::isfinite(number_)) {
        out += "null";  // JSON has no NaN/Inf
      } else if (number_ == std::floor(number_) && std::abs(number_) < 1e15) {
        char buf[32];
        std::snprintf(buf, sizeof buf, "%.0f", number_);
        out += buf;
      } else {
        char buf[32];
        std::snprintf(buf, sizeof buf, "%.6g", number_);
        out += buf;
      }
      break;
    }
    case Kind::kString: escape(out, string_); break;
    case Kind::kArray: {
      if (items_.empty()) { out += "[]"; break; }
      // Arrays of scalars stay on one line.
      bool flat = true;
      for (const Json& j : items_) flat = flat && j.kind_ != Kind::kArray && j.kind_ != Kind::kObject;
      out += '[';
      for (std::size_t i = 0; i < items_.size(); ++i) {
        if (i > 0) out += flat ? ", " : ",";
        if (!flat) out += "\n" + pad;
        items_[i].write(out, indent, depth + 1);
      }
      if (!flat) out += "\n" + close_pad;
      out += ']';
      break;
    }
    case Kind::kObject: {
      if (members_.empty()) { out += "{}"; break; }
      out += '{';
      for (std::size_t i = 0; i < members_.size(); ++i) {
        if (i > 0) out += ',';
        out += "\n" + pad;
        escape(out, members_[i].first);
        out += ": ";
        members_[i].second.write(out, indent, depth + 1);
      }
      out += "\n" + close_pad + '}';
      break;
    }
  }
}

std::string MarkdownTable::str() const {
  std::string out = "|";
  for (const auto& h : header_) out += " " + h + " |";
  out += "\n|";
  for (std::size_t i = 0; i < header_.size(); ++i) out += i == 0 ? "---|" : "---:|";
  out += "\n";
  for (const auto& row : rows_) {
    out += "|";
    for (std::size_t i = 0; i < header_.size(); ++i) out += " " + (i < row.size() ? row[i] : "") + " |";
    out += "\n";
  }
  return out;
}

std::string fmt(const char* format, double value) {
  if (!std::isfinite(value)) return "—";
  char buf[64];
  std::snprintf(buf, sizeof buf, format, value);
  return buf;
}

std::string thousands(std::size_t n) {
  std::string digits = std::to_string(n);
  std::string out;
  const int len = static_cast<int>(digits.size());
  for (int i = 0; i < len; ++i) {
    if (i > 0 && (len - i) % 3 == 0) out += ',';
    out += digits[static_cast<std::size_t>(i)];
  }
  return out;
}

std::string mib(std::size_t bytes) { return fmt("%.1f MiB", static_cast<double>(bytes) / (1 << 20)); }

}  // namespace mps::bench
