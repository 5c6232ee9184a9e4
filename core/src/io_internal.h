#pragma once
// Format readers behind read_point_set(bytes, format). Internal to mps_core: every function takes
// untrusted bytes and throws InvalidInput with a message naming the format and the problem.

#include <string>
#include <string_view>
#include <vector>

#include "mps/point_set.h"

namespace mps::io_detail {

PointSet read_ply(std::string_view bytes);
PointSet read_obj(std::string_view bytes);
PointSet read_off(std::string_view bytes);
PointSet read_xyz(std::string_view bytes);

/// Checks what every reader promises: finite coordinates, finite non-zero normals (then
/// normalized). `format` prefixes the messages.
void finish_read(PointSet& points, const char* format);

/// The whitespace of the text formats (std::isspace without its locale).
inline bool is_space(char c) {
  return c == ' ' || c == '\t' || c == '\r' || c == '\n' || c == '\v' || c == '\f';
}

/// The words of one line (views into it), split at is_space.
inline std::vector<std::string_view> split_words(std::string_view line) {
  std::vector<std::string_view> words;
  std::size_t i = 0;
  while (i < line.size()) {
    while (i < line.size() && is_space(line[i])) ++i;
    const std::size_t start = i;
    while (i < line.size() && !is_space(line[i])) ++i;
    if (i > start) words.push_back(line.substr(start, i - start));
  }
  return words;
}

}  // namespace mps::io_detail
