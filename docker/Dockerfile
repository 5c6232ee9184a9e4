# Multi-stage Debian 12 image of mps-server and the mps client. The build stage runs exactly the
# tested path: scripts/install-deps.sh, then the same cmake configure and build commands.
#
#   docker build -f docker/Dockerfile -t mps .
#   docker run --rm -p 50051:50051 -v "$PWD/docker/tokens:/run/secrets/mps_tokens:ro" mps
#
# The entry point (docker/entrypoint.sh) serves TLS: a certificate mounted as the secrets
# mps_tls_cert and mps_tls_key, or a self-signed one it makes at the first start in the data
# volume (/var/lib/mps/tls/server.pem; clients verify with it: mps --ca server.pem). The default
# command needs a tokens file at /run/secrets/mps_tokens (docker/tokens.example says how to write
# one) and keeps hierarchies in /var/lib/mps/mps.db. No key is part of the image.
FROM debian:12 AS build
ENV DEBIAN_FRONTEND=noninteractive
WORKDIR /src
COPY scripts/install-deps.sh scripts/install-deps.sh
RUN scripts/install-deps.sh && rm -rf /var/lib/apt/lists/*
COPY . .
RUN cmake -S . -B build -G Ninja -DCMAKE_BUILD_TYPE=Release -DMPS_BUILD_BENCH=OFF \
    && cmake --build build -j"$(nproc)" --target mps-server mps \
    && cmake --install build --prefix /opt/mps --component Unspecified

FROM debian:12 AS runtime
ENV DEBIAN_FRONTEND=noninteractive
# Runtime libraries only (the -dev packages of the build stage pull these in there).
RUN apt-get update -qq && apt-get install -y -qq --no-install-recommends \
      libgrpc++1.51 libprotobuf32 libdraco7 libgomp1 libpng16-16 libsqlite3-0 libpq5 \
      ca-certificates openssl \
    && rm -rf /var/lib/apt/lists/*
COPY --from=build /opt/mps/bin/mps-server /opt/mps/bin/mps /usr/local/bin/
COPY docker/entrypoint.sh /usr/local/bin/mps-entrypoint
RUN useradd --system --no-create-home mps && mkdir -p /var/lib/mps && chown mps /var/lib/mps
VOLUME /var/lib/mps
USER mps
EXPOSE 50051
# SIGTERM (docker stop) shuts the server down cleanly.
STOPSIGNAL SIGTERM
ENTRYPOINT ["mps-entrypoint"]
CMD ["--listen", "0.0.0.0:50051", "--tokens", "/run/secrets/mps_tokens", \
     "--data-dir", "/var/lib/mps"]
