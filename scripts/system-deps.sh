#!/usr/bin/env bash
# Installs the system packages clothsim uses on Debian/Ubuntu: Mesa's EGL and software OpenGL for
# the offscreen renderer; with --test also Chromium for the viewer's browser test. Uses sudo when
# not root; installs nothing that is already there.
set -euo pipefail
packages="libegl1 libgl1 libegl-mesa0 libgl1-mesa-dri"
if [ "${1:-}" = "--test" ]; then packages="$packages chromium"; fi
missing=""
for p in $packages; do
  dpkg -s "$p" >/dev/null 2>&1 || missing="$missing $p"
done
[ -z "$missing" ] && exit 0
SUDO=""
if [ "$(id -u)" -ne 0 ]; then SUDO="sudo"; fi
export DEBIAN_FRONTEND=noninteractive
$SUDO apt-get update -qq
$SUDO apt-get install -y -qq --no-install-recommends $missing
