// Line-oriented text formats: OBJ (v, vn), OFF (with the N/C prefixes), XYZ (3 or 6 columns).
// Faces, colours and everything else are skipped. Numbers are parsed with from_chars (locale
// independent, exact); a malformed line is an error naming its line number.

#include <charconv>
#include <cstdint>
#include <string>
#include <string_view>
#include <vector>

#include "io_internal.h"
#include "mps/error.h"

namespace mps {
namespace {

using io_detail::is_space;
using io_detail::split_words;


/// Splits `bytes` into lines, strips comments from `comment` on and surrounding space.
class LineReader {
 public:
  LineReader(std::string_view bytes, char comment) : bytes_(bytes), comment_(comment) {}

  /// Next line with content; false at the end.
  bool next(std::string_view& line) {
    while (pos_ < bytes_.size()) {
      const std::size_t eol = bytes_.find('\n', pos_);
      const std::size_t end = eol == std::string_view::npos ? bytes_.size() : eol;
      line = bytes_.substr(pos_, end - pos_);
      pos_ = eol == std::string_view::npos ? bytes_.size() : eol + 1;
      ++number_;
      const std::size_t hash = line.find(comment_);
      if (hash != std::string_view::npos) line = line.substr(0, hash);
      while (!line.empty() && is_space(line.front())) line.remove_prefix(1);
      while (!line.empty() && is_space(line.back())) line.remove_suffix(1);
      if (!line.empty()) return true;
    }
    return false;
  }

  int number() const { return number_; }
  std::size_t remaining() const { return bytes_.size() - pos_; }

 private:
  std::string_view bytes_;
  char comment_;
  std::size_t pos_ = 0;
  int number_ = 0;
};


[[noreturn]] void fail(const char* format, int line, const std::string& message) {
  throw InvalidInput(std::string(format) + ": line " + std::to_string(line) + ": " + message);
}

double parse_number(std::string_view word, const char* format, int line) {
  const char* first = word.data();
  const char* last = word.data() + word.size();
  if (first != last && *first == '+') ++first;  // from_chars does not take a leading '+'
  double value = 0;
  const auto r = std::from_chars(first, last, value);
  if (r.ec != std::errc() || r.ptr != last) {
    fail(format, line, "bad number '" + std::string(word.substr(0, 40)) + "'");
  }
  return value;
}

Vec3 parse_vec3(const std::vector<std::string_view>& words, std::size_t first, const char* format,
                int line) {
  return Vec3(parse_number(words[first], format, line),
              parse_number(words[first + 1], format, line),
              parse_number(words[first + 2], format, line));
}

std::uint64_t parse_count(std::string_view word, const char* format, int line) {
  std::uint64_t value = 0;
  const auto r = std::from_chars(word.data(), word.data() + word.size(), value);
  if (r.ec != std::errc() || r.ptr != word.data() + word.size()) {
    fail(format, line, "bad count '" + std::string(word.substr(0, 40)) + "'");
  }
  return value;
}

}  // namespace

namespace io_detail {

PointSet read_obj(std::string_view bytes) {
  if (bytes.empty()) throw InvalidInput("OBJ: the input is empty");
  PointSet out;
  std::vector<Vec3> normals;
  LineReader lines(bytes, '#');
  std::string_view line;
  while (lines.next(line)) {
    if (line.size() < 2 || line[0] != 'v') continue;
    const bool is_normal = line[1] == 'n' && line.size() > 2 && is_space(line[2]);
    if (!is_normal && !is_space(line[1])) continue;  // vt, vp: not ours
    const std::vector<std::string_view> words = split_words(line);
    if (words.size() < 4) fail("OBJ", lines.number(), "expected three coordinates");
    const Vec3 v = parse_vec3(words, 1, "OBJ", lines.number());
    (is_normal ? normals : out.positions).push_back(v);
  }
  if (out.positions.empty()) throw InvalidInput("OBJ: no vertex ('v') line");
  // vn lines are only per-vertex normals when there is one for each vertex.
  if (normals.size() == out.positions.size()) out.normals = std::move(normals);
  finish_read(out, "OBJ");
  return out;
}

PointSet read_off(std::string_view bytes) {
  if (bytes.empty()) throw InvalidInput("OFF: the input is empty");
  LineReader lines(bytes, '#');
  std::string_view line;
  if (!lines.next(line)) throw InvalidInput("OFF: the input has no header");
  std::vector<std::string_view> words = split_words(line);
  const std::string_view keyword = words[0];
  if (keyword.size() < 3 || keyword.substr(keyword.size() - 3) != "OFF") {
    throw InvalidInput("OFF: not an OFF file (the header is not 'OFF')");
  }
  const std::string_view prefix = keyword.substr(0, keyword.size() - 3);
  if (prefix.find_first_not_of("CN") != std::string_view::npos) {
    throw InvalidInput("OFF: unsupported variant '" + std::string(keyword) + "'");
  }
  const bool with_normals = prefix.find('N') != std::string_view::npos;
  // The counts may follow the keyword on the same line.
  words.erase(words.begin());
  if (words.empty()) {
    if (!lines.next(line)) throw InvalidInput("OFF: the counts line is missing");
    words = split_words(line);
  }
  if (words.size() < 2) fail("OFF", lines.number(), "expected 'vertices faces [edges]'");
  const std::uint64_t count = parse_count(words[0], "OFF", lines.number());
  // A vertex line is at least "0 0 0\n": refuse counts the bytes cannot hold before allocating.
  if (count > (lines.remaining() + 1) / 6) {
    throw InvalidInput("OFF: the header declares " + std::to_string(count) +
                       " vertices, more than the file can hold");
  }
  PointSet out;
  out.positions.reserve(static_cast<std::size_t>(count));
  if (with_normals) out.normals.reserve(static_cast<std::size_t>(count));
  const std::size_t columns = with_normals ? 6 : 3;
  for (std::uint64_t i = 0; i < count; ++i) {
    if (!lines.next(line)) {
      throw InvalidInput("OFF: the file is truncated after " + std::to_string(i) + " of " +
                         std::to_string(count) + " vertices");
    }
    words = split_words(line);
    if (words.size() < columns) {
      fail("OFF", lines.number(), "expected " + std::to_string(columns) + " numbers");
    }
    out.positions.push_back(parse_vec3(words, 0, "OFF", lines.number()));
    if (with_normals) out.normals.push_back(parse_vec3(words, 3, "OFF", lines.number()));
  }
  finish_read(out, "OFF");
  return out;
}

PointSet read_xyz(std::string_view bytes) {
  if (bytes.empty()) throw InvalidInput("XYZ: the input is empty");
  PointSet out;
  LineReader lines(bytes, '#');
  std::string_view line;
  std::size_t columns = 0;
  while (lines.next(line)) {
    const std::vector<std::string_view> words = split_words(line);
    if (words.size() != 3 && words.size() != 6) {
      fail("XYZ", lines.number(),
           std::to_string(words.size()) + " columns; expected 3 (x y z) or 6 (x y z nx ny nz)");
    }
    if (columns == 0) columns = words.size();
    if (words.size() != columns) {
      fail("XYZ", lines.number(),
           std::to_string(words.size()) + " columns where earlier lines have " +
               std::to_string(columns));
    }
    out.positions.push_back(parse_vec3(words, 0, "XYZ", lines.number()));
    if (columns == 6) out.normals.push_back(parse_vec3(words, 3, "XYZ", lines.number()));
  }
  if (out.positions.empty()) throw InvalidInput("XYZ: no point");
  finish_read(out, "XYZ");
  return out;
}

}  // namespace io_detail
}  // namespace mps
