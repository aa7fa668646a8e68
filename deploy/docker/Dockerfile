# Production image (for users with a registry): a multi-stage build from the official Rust
# image to a small Debian runtime, non-root. One image serves `dexopt coordinator` and
# `dexopt worker`:
#   docker build -f deploy/docker/Dockerfile -t dexopt:latest .
FROM rust:1.95-bookworm AS build
WORKDIR /src
COPY . .
RUN cargo build --release --locked --bin dexopt \
 && strip target/release/dexopt

FROM debian:bookworm-slim
RUN apt-get update \
 && apt-get install -y --no-install-recommends ca-certificates \
 && rm -rf /var/lib/apt/lists/* \
 && useradd --system --uid 10001 --user-group --home-dir /data --shell /usr/sbin/nologin dexopt \
 && mkdir -p /data \
 && chown dexopt:dexopt /data
COPY --from=build /src/target/release/dexopt /usr/local/bin/dexopt
USER 10001:10001
WORKDIR /data
EXPOSE 50051 9090
HEALTHCHECK --interval=10s --timeout=5s CMD ["dexopt", "health", "--url", "http://127.0.0.1:50051"]
ENTRYPOINT ["dexopt"]
CMD ["--help"]
