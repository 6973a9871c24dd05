#!/usr/bin/env bash
# Debian packages for headless OpenGL (OSMesa and EGL on Mesa llvmpipe).
# Idempotent: installs only what dpkg does not already report as installed.
set -euo pipefail
pkgs=(libosmesa6 libegl1 libegl-mesa0 libgl1-mesa-dri libgles2 libglu1-mesa)
missing=()
for p in "${pkgs[@]}"; do
  dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
done
[ ${#missing[@]} -eq 0 ] && exit 0
SUDO=""; [ "$(id -u)" -ne 0 ] && SUDO="sudo"
echo "installing system packages: ${missing[*]}"
$SUDO apt-get update -qq
DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq "${missing[@]}" >/dev/null
