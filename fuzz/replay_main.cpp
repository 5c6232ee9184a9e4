// Replays a corpus (fuzz/corpus, fuzz/corpus_stages) through a fuzz entry point without
// libFuzzer, so the corpus (seeds and every input a fuzzing run found interesting) is a
// regression test under any compiler. `--mutations N` also runs N mutants of every input (bit
// flips, bytes set to 0 or 255, truncations, repeated slices; the first byte, the decoder or
// stage, kept), drawn by a fixed generator: a fuzzing run of bounded count that needs no clang.
//   mps-fuzz-replay [--mutations N] DIR...

#include <algorithm>
#include <cstdint>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <filesystem>
#include <fstream>
#include <iterator>
#include <string>

extern "C" int LLVMFuzzerTestOneInput(const std::uint8_t* data, std::size_t size);

namespace {

std::uint64_t splitmix64(std::uint64_t& state) {
  std::uint64_t z = (state += 0x9e3779b97f4a7c15ULL);
  z = (z ^ (z >> 30)) * 0xbf58476d1ce4e5b9ULL;
  z = (z ^ (z >> 27)) * 0x94d049bb133111ebULL;
  return z ^ (z >> 31);
}

/// One to four random edits of `bytes` past its first byte.
std::string mutant(std::string bytes, std::uint64_t& state) {
  const int edits = 1 + int(splitmix64(state) % 4);
  for (int e = 0; e < edits && bytes.size() > 1; ++e) {
    const std::size_t at = 1 + splitmix64(state) % (bytes.size() - 1);
    switch (splitmix64(state) % 5) {
      case 0: bytes[at] = char(bytes[at] ^ (1 << (splitmix64(state) % 8))); break;
      case 1: bytes[at] = 0; break;
      case 2: bytes[at] = char(0xff); break;
      case 3: bytes.resize(at); break;
      default: {
        const std::size_t length = 1 + splitmix64(state) % std::min<std::size_t>(16, bytes.size() - at);
        bytes.insert(at, bytes.substr(at, length));
      }
    }
  }
  return bytes;
}

void run(const std::string& bytes) {
  LLVMFuzzerTestOneInput(reinterpret_cast<const std::uint8_t*>(bytes.data()), bytes.size());
}

}  // namespace

int main(int argc, char** argv) {
  std::size_t count = 0, mutations = 0;
  std::uint64_t state = 20261225;
  for (int a = 1; a < argc; ++a) {
    if (std::strcmp(argv[a], "--mutations") == 0 && a + 1 < argc) {
      mutations = std::strtoull(argv[++a], nullptr, 10);
      continue;
    }
    for (const auto& entry : std::filesystem::recursive_directory_iterator(argv[a])) {
      if (!entry.is_regular_file()) continue;
      std::ifstream in(entry.path(), std::ios::binary);
      const std::string bytes((std::istreambuf_iterator<char>(in)), std::istreambuf_iterator<char>());
      run(bytes);
      for (std::size_t m = 0; m < mutations; ++m) run(mutant(bytes, state));
      ++count;
    }
  }
  std::printf("replayed %zu inputs, %zu mutants each\n", count, mutations);
  return count > 0 ? 0 : 1;
}
