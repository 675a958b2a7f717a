#!/usr/bin/env bash
# Installs what a fresh Debian or Ubuntu machine lacks to build and run this workspace, and
# nothing it already has:
# - a C compiler and the C library headers (Rust links through `cc`; mimalloc is built from C);
# - Mesa's EGL, GL and Vulkan drivers, for the headless renderer (wgpu on llvmpipe / lavapipe).
# The Rust toolchain itself (1.90 or newer) must already be installed. Run as root, or as a user
# who may use sudo. Used by the README's first command and by CI (.ci/run).
set -euo pipefail

if ! command -v cargo >/dev/null 2>&1; then
  echo "setup: cargo not found; install the Rust toolchain (1.90 or newer) first" >&2
  exit 1
fi

need=()
command -v cc >/dev/null 2>&1 || need+=(gcc libc6-dev)
for pkg in libegl1 libegl-mesa0 libgl1-mesa-dri mesa-vulkan-drivers; do
  dpkg-query -W -f='${Status}' "$pkg" 2>/dev/null | grep -q "install ok installed" || need+=("$pkg")
done
if [ ${#need[@]} -eq 0 ]; then
  exit 0
fi

if [ "$(id -u)" -eq 0 ]; then
  sudo=()
elif command -v sudo >/dev/null 2>&1; then
  sudo=(sudo)
else
  echo "setup: these packages are missing and this user cannot install them: ${need[*]}" >&2
  echo "setup: as root: apt-get update && apt-get install -y ${need[*]}" >&2
  exit 1
fi
echo "setup: installing ${need[*]}"
export DEBIAN_FRONTEND=noninteractive
"${sudo[@]}" apt-get update -qq
"${sudo[@]}" apt-get install -y -qq --no-install-recommends "${need[@]}" >/dev/null
