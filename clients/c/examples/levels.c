/* levels: prints every level of a hierarchy as the C API receives it, in C99 (it also proves
 * that mps_client.h is plain C).
 *   levels ADDRESS ID [points|details] [lossless]
 * Prints one line per level: level, version, points, payload bytes, and the sum of the
 * coordinates (a checksum to compare runs). Exit status: 0, or the stream's status code. */
#include <stdio.h>
#include <string.h>

#include "mps_client.h"

int main(int argc, char** argv) {
  if (argc < 3) {
    fprintf(stderr, "usage: %s ADDRESS ID [points|details] [lossless]\n", argv[0]);
    return 2;
  }
  mps_stream_options options;
  mps_stream_options_init(&options);
  if (argc > 3 && strcmp(argv[3], "details") == 0) options.mode = MPS_MODE_DETAILS;
  if (argc > 4 && strcmp(argv[4], "lossless") == 0) options.lossless = 1;
  mps_stream* stream = NULL;
  if (mps_stream_open(argv[1], argv[2], &options, &stream) != 0) {
    fprintf(stderr, "%s\n", mps_stream_error(stream));
    int status = mps_stream_status(stream);
    mps_stream_close(stream);
    return status;
  }
  mps_level level;
  while (mps_stream_next(stream, &level) == 1) {
    double sum = 0;
    for (uint64_t i = 0; i < 3 * level.point_count; ++i) sum += level.positions[i];
    printf("level %u version %llu points %llu bytes %llu sum %.17g%s\n", level.level,
           (unsigned long long)level.version, (unsigned long long)level.point_count,
           (unsigned long long)level.payload_bytes, sum, level.normals ? " normals" : "");
  }
  int status = mps_stream_status(stream);
  if (status != 0) fprintf(stderr, "%s\n", mps_stream_error(stream));
  mps_stream_close(stream);
  return status;
}
