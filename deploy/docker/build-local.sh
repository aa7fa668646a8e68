#!/usr/bin/env bash
# Builds the dexopt image without pulling any base image: the binary is built here, a root
# file system holds it and the shared libraries `ldd` lists, and `docker build` makes an image
# from scratch. Usage: deploy/docker/build-local.sh [IMAGE]   (default dexopt:local)
# DEXOPT_BIN, if set, is an already built dexopt binary to package instead (CI passes the one
# `cargo test` has just built, saving a third full build).
set -euo pipefail
cd "$(dirname "$0")/../.."
IMAGE=${1:-${DEXOPT_IMAGE:-dexopt:local}}
BIN=${DEXOPT_BIN:-}
if [ -z "$BIN" ]; then
  cargo build --release --bin dexopt
  BIN=target/release/dexopt
fi
ROOT=target/docker-rootfs
rm -rf "$ROOT"
mkdir -p "$ROOT/usr/local/bin" "$ROOT/etc" "$ROOT/data" "$ROOT/tmp" "$ROOT/run/secrets"
strip -o "$ROOT/usr/local/bin/dexopt" "$BIN"
for lib in $(ldd "$BIN" | awk '/=> \// {print $3} $1 ~ /^\// {print $1}'); do
  mkdir -p "$ROOT$(dirname "$lib")"
  cp -L "$lib" "$ROOT$lib"
done
printf 'root:x:0:0:root:/:/sbin/nologin\ndexopt:x:10001:10001:dexopt:/data:/sbin/nologin\n' >"$ROOT/etc/passwd"
printf 'root:x:0:\ndexopt:x:10001:\n' >"$ROOT/etc/group"
# COPY keeps modes (not owners): world-writable with the sticky bit, like /tmp.
chmod 1777 "$ROOT/tmp" "$ROOT/data"
DOCKER_BUILDKIT=0 docker build -q -f deploy/docker/Dockerfile.scratch -t "$IMAGE" "$ROOT" >/dev/null
echo "$IMAGE"
