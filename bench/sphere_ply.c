/* A Fibonacci sphere of N points with its normals, as binary little-endian float32 PLY on stdout
 * (bench/upload_rss.py's model: fixed, and generated in a second where Python takes minutes).
 * With a second argument "attributes", each vertex has a colour (uchar red green blue) and a
 * float intensity too. */
#include <math.h>
#include <stdio.h>
#include <stdlib.h>

int main(int argc, char** argv) {
  const long n = argc > 1 ? atol(argv[1]) : 5000000;
  const int attributes = argc > 2 && argv[2][0] == 'a';
  printf("ply\nformat binary_little_endian 1.0\nelement vertex %ld\nproperty float x\n"
         "property float y\nproperty float z\nproperty float nx\nproperty float ny\n"
         "property float nz\n%send_header\n", n,
         attributes ? "property uchar red\nproperty uchar green\nproperty uchar blue\n"
                      "property float intensity\n" : "");
  const double golden = M_PI * (3 - sqrt(5));
  for (long i = 0; i < n; ++i) {
    const double z = 1 - 2 * (i + 0.5) / (double)n;
    const double r = sqrt(fmax(0.0, 1 - z * z));
    const float v[6] = {(float)(r * cos(golden * i)), (float)(r * sin(golden * i)), (float)z,
                        (float)(r * cos(golden * i)), (float)(r * sin(golden * i)), (float)z};
    fwrite(v, sizeof v, 1, stdout);
    if (attributes) {
      const unsigned char rgb[3] = {(unsigned char)(i % 256), (unsigned char)(i / 256 % 256),
                                    (unsigned char)(127.5 * (1 + z))};
      const float intensity = (float)(0.5 + 0.5 * z);
      fwrite(rgb, sizeof rgb, 1, stdout);
      fwrite(&intensity, sizeof intensity, 1, stdout);
    }
  }
  return 0;
}
