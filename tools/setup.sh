#!/usr/bin/env bash
# Set up a fresh machine for mjtestbed: the Mesa EGL libraries for offscreen rendering (Debian
# packages, only where missing) and the Python package with its pinned dependencies.
# Usage: bash tools/setup.sh [extras]   e.g. `bash tools/setup.sh test`
set -euo pipefail
cd "$(dirname "$0")/.."

have_lib() { ldconfig -p 2>/dev/null | grep -q "$1"; }
missing=0
for lib in libEGL.so.1 libGL.so.1 libEGL_mesa.so.0; do have_lib "$lib" || missing=1; done
ls /usr/lib/*/dri/swrast_dri.so >/dev/null 2>&1 || missing=1  # llvmpipe, Mesa's CPU renderer
if [ "$missing" -eq 1 ]; then
  if command -v apt-get >/dev/null 2>&1; then
    echo "setup: installing the Mesa EGL/GL libraries (Debian packages)" >&2
    SUDO=""; [ "$(id -u)" -ne 0 ] && SUDO="sudo"
    $SUDO apt-get update -qq
    DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq --no-install-recommends \
      libegl1 libgl1 libgles2 libegl-mesa0 libgl1-mesa-dri libglx-mesa0 >/dev/null
  else
    echo "setup: warning: no EGL libraries and no apt-get; offscreen rendering will not work" >&2
  fi
fi

extras="${1:-}"
target="."
[ -n "$extras" ] && target=".[$extras]"
python3 -m pip install --quiet --disable-pip-version-check --root-user-action=ignore -e "$target"
