#pragma once
// What a hierarchy's name may hold: printable text within --max-name-bytes.

#include <cstddef>
#include <string_view>

namespace mps::server {

/// INVALID_ARGUMENT (a ServiceError naming --max-name-bytes) for a name over `max_name_bytes`,
/// then check_name_characters().
void check_name(std::string_view name, std::size_t max_name_bytes);

/// INVALID_ARGUMENT (mps::InvalidInput) unless `name` is free of control characters (C0, DEL
/// and C1): a name with ESC or BEL would drive the terminal of whoever lists it.
void check_name_characters(std::string_view name);

}  // namespace mps::server
