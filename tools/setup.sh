#!/usr/bin/env bash
# Installs the system packages sanerf builds against, if they are missing:
# OpenCV 4 (SIFT, matching, RANSAC) and libclang (the opencv crate's binding generator).
set -euo pipefail
need=()
pkg-config --exists opencv4 2>/dev/null || need+=(libopencv-dev)
command -v clang >/dev/null || need+=(clang)
# clang-sys loads an unversioned libclang.so or libclang-N.so, which only libclang-dev provides.
{ ls /usr/lib/llvm-*/lib/libclang.so /usr/lib/llvm-*/lib/libclang-*.so /usr/lib/x86_64-linux-gnu/libclang.so 2>/dev/null || true; } | grep -q . || need+=(libclang-dev)
command -v pkg-config >/dev/null || need+=(pkg-config)
command -v cc >/dev/null || need+=(gcc libc6-dev)
if [ ${#need[@]} -eq 0 ]; then
  exit 0
fi
echo "installing: ${need[*]}" >&2
sudo=""
[ "$(id -u)" -eq 0 ] || sudo="sudo"
$sudo apt-get update -q
DEBIAN_FRONTEND=noninteractive $sudo apt-get install -y -q --no-install-recommends "${need[@]}"
