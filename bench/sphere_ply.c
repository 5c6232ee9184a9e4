/* A Fibonacci sphere of N points with its normals, as binary little-endian float32 PLY on stdout
 * (bench/upload_rss.py's model: fixed, and generated in a second where Python takes minutes). */
#include <math.h>
#include <stdio.h>
#include <stdlib.h>

int main(int argc, char** argv) {
  const long n = argc > 1 ? atol(argv[1]) : 5000000;
  printf("ply\nformat binary_little_endian 1.0\nelement vertex %ld\nproperty float x\n"
         "property float y\nproperty float z\nproperty float nx\nproperty float ny\n"
         "property float nz\nend_header\n", n);
  const double golden = M_PI * (3 - sqrt(5));
  for (long i = 0; i < n; ++i) {
    const double z = 1 - 2 * (i + 0.5) / (double)n;
    const double r = sqrt(fmax(0.0, 1 - z * z));
    const float v[6] = {(float)(r * cos(golden * i)), (float)(r * sin(golden * i)), (float)z,
                        (float)(r * cos(golden * i)), (float)(r * sin(golden * i)), (float)z};
    fwrite(v, sizeof v, 1, stdout);
  }
  return 0;
}
