#include "mps/check.h"

namespace mps::detail {

void invariant_violated(const char* file, int line, const char* condition,
                        const std::string& message) {
  throw InvariantViolation(std::string(file) + ":" + std::to_string(line) + ": " + condition +
                           ": " + message);
}

}  // namespace mps::detail
