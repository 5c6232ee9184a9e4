#include "hierarchy_names.h"

#include <cstdio>
#include <string>

#include "mps/error.h"
#include "service_error.h"

namespace mps::server {

void check_name(std::string_view name, std::size_t max_name_bytes) {
  if (name.size() > max_name_bytes) {
    throw ServiceError(grpc::StatusCode::INVALID_ARGUMENT,
                       "the name has " + std::to_string(name.size()) +
                           " bytes; the server's limit is " + std::to_string(max_name_bytes),
                       name_limit_info(max_name_bytes));
  }
  check_name_characters(name);
}

void check_name_characters(std::string_view name) {
  for (std::size_t i = 0; i < name.size(); ++i) {
    const auto c = static_cast<unsigned char>(name[i]);
    // C1 controls U+0080..U+009F are 0xC2 0x80..0x9F in UTF-8.
    const bool c1 = c == 0xC2 && i + 1 < name.size() &&
                    (static_cast<unsigned char>(name[i + 1]) & 0xE0) == 0x80;
    if (c < 0x20 || c == 0x7F || c1) {
      char code[8];
      std::snprintf(code, sizeof code, "0x%02X",
                    c1 ? unsigned(static_cast<unsigned char>(name[i + 1])) : unsigned(c));
      throw InvalidInput(std::string("the name has a control character (") +
                         (c1 ? "U+00" + std::string(code + 2) : std::string(code)) + ") at byte " +
                         std::to_string(i) +
                         "; names are printable text (no ESC, BEL, newline or tab)");
    }
  }
}

}  // namespace mps::server
