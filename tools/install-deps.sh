#!/usr/bin/env bash
# Installs the Debian 12 packages mut3r builds with. Idempotent; uses sudo when not root.
#   tools/install-deps.sh          native build and tests
#   tools/install-deps.sh --cross  also the ARM cross compilers and qemu-user
#   tools/install-deps.sh --test   what tools/test.sh needs: --cross, and clang with its
#                                  sanitizer runtimes (the sanitized build; the fuzz targets)
set -euo pipefail
pkgs=(build-essential cmake pkgconf libomp-dev libxsimd-dev libstb-dev doctest-dev)
if [ "${1:-}" = "--cross" ] || [ "${1:-}" = "--test" ]; then
  pkgs+=(g++-aarch64-linux-gnu g++-arm-linux-gnueabihf qemu-user)
fi
if [ "${1:-}" = "--test" ]; then
  pkgs+=(clang-14 libclang-rt-14-dev)
fi
missing=()
for p in "${pkgs[@]}"; do
  dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
done
if [ ${#missing[@]} -gt 0 ]; then
  SUDO=""
  [ "$(id -u)" -eq 0 ] || SUDO="sudo"
  export DEBIAN_FRONTEND=noninteractive
  $SUDO apt-get update -qq
  $SUDO apt-get install -y -qq "${missing[@]}"
fi
