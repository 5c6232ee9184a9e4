#include "footprint.h"

#include <unistd.h>

#include <fstream>

namespace mps::server {

std::size_t resident_bytes() {
  std::ifstream in("/proc/self/statm");
  std::size_t size = 0, resident = 0;
  if (!(in >> size >> resident)) return 0;
  return resident * std::size_t(sysconf(_SC_PAGESIZE));
}

}  // namespace mps::server
