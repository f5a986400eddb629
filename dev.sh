#!/usr/bin/env bash
# One entry point for users and CI: sets up (or reuses) the virtual environment in .venv/ and runs
# a command in it.
#
#   ./dev.sh test [PYTEST ARGS]   run the test suite (two worker processes, a test file each: -n N for N)
#   ./dev.sh demo [ARGS]          the main job: generate, train, evaluate, report (tiny preset, IC-BIN)
#   ./dev.sh quick [ARGS]         a one-minute check: dataset, a small render and a preview picture
#   ./dev.sh setup                only create/update .venv
#   ./dev.sh python ARGS          run the environment's python (e.g. ./dev.sh python -m dltpose.dataset_info)
#
# Set-up installs the Debian libraries that offscreen rendering and Blender need when they are
# missing (as root, or through sudo), creates .venv with Python 3.11 and installs the project with
# its pinned dependencies. It records a hash of what it installed, so a second run installs nothing.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")"
ROOT=$(pwd)
VENV="$ROOT/.venv"
STAMP="$VENV/.dltpose-installed"
SETUP_VERSION=2   # bump to force a reinstall when this script's install steps change

# EGL/Mesa for pyrender's offscreen rendering (OSMesa as the fallback); X client libraries that the
# bpy wheel links against.
DEB_PACKAGES=(libegl1 libegl-mesa0 libgl1-mesa-dri libgbm1 libgl1 libosmesa6 libx11-6 libxrender1 libxfixes3
              libxi6 libxkbcommon0 libsm6)

say() { echo "[dev.sh] $*" >&2; }

as_root() {
  if [ "$(id -u)" = 0 ]; then "$@"
  elif command -v sudo >/dev/null 2>&1; then sudo "$@"
  else say "need root to run: $*"; say "run it yourself, then rerun this command"; exit 1
  fi
}

ensure_debian_packages() {
  command -v dpkg-query >/dev/null 2>&1 || return 0   # not Debian/Ubuntu: the user provides the libraries
  local missing=() p
  for p in "${DEB_PACKAGES[@]}" "$@"; do
    dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
  done
  if [ ${#missing[@]} -gt 0 ]; then
    say "installing Debian packages: ${missing[*]}"
    as_root apt-get update -qq
    as_root env DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends "${missing[@]}" >/dev/null
  fi
}

find_python() {
  local c
  for c in python3.11 python3 python; do
    if command -v "$c" >/dev/null 2>&1 && "$c" -c 'import sys; sys.exit(sys.version_info[:2] != (3, 11))' 2>/dev/null; then
      echo "$c"; return 0
    fi
  done
  return 1
}

setup() {
  ensure_debian_packages
  local want
  want="$SETUP_VERSION $(sha256sum pyproject.toml | cut -d' ' -f1)"
  if [ -x "$VENV/bin/python" ] && [ -f "$STAMP" ] && [ "$(cat "$STAMP")" = "$want" ]; then
    return 0
  fi
  local py
  if ! py=$(find_python); then
    if command -v apt-get >/dev/null 2>&1; then
      say "Python 3.11 not found: installing python3.11 and python3.11-venv"
      as_root apt-get update -qq
      as_root env DEBIAN_FRONTEND=noninteractive apt-get install -y -qq python3.11 python3.11-venv >/dev/null
      py=$(find_python) || { say "Python 3.11 is still not on PATH"; exit 1; }
    else
      say "Python 3.11 is required (the bpy wheels are built for 3.11 only): install it and rerun"; exit 1
    fi
  fi
  if [ ! -x "$VENV/bin/python" ]; then
    say "creating $VENV with $($py --version)"
    if ! "$py" -m venv "$VENV" 2>/dev/null; then
      rm -rf "$VENV"
      ensure_debian_packages python3.11-venv
      "$py" -m venv "$VENV"
    fi
  fi
  say "installing the project and its pinned dependencies into .venv (first time: a few minutes, ~7 GB)"
  # pip may warn about local index folders that it skips: those lines are noise, errors still show.
  if ! "$VENV/bin/python" -m pip install --disable-pip-version-check -q -e ".[test]" 2>&1 \
      | { grep -v "^WARNING: Location .* is ignored" || true; }; then
    say "pip install failed (see above); fix the cause and rerun"; exit 1
  fi
  # OSMesa (the fallback offscreen GL) needs PyOpenGL >= 3.1.10 but pyrender pins 3.1.0: keep the
  # newer one apart; datagen puts it first on sys.path only when PYOPENGL_PLATFORM=osmesa.
  if ! "$VENV/bin/python" -m pip install --disable-pip-version-check -q --no-deps --upgrade \
      --target "$VENV/gl-osmesa" "PyOpenGL==3.1.10" 2>&1 | { grep -v "^WARNING: Location .* is ignored" || true; }; then
    say "pip install of PyOpenGL for OSMesa failed (see above)"; exit 1
  fi
  echo "$want" > "$STAMP"
  say "environment ready"
}

# Offscreen OpenGL through EGL on Mesa (pyrender); a user's own choice wins.
export PYOPENGL_PLATFORM="${PYOPENGL_PLATFORM:-egl}"
export EGL_PLATFORM="${EGL_PLATFORM:-surfaceless}"

cmd="${1:-}"
[ $# -gt 0 ] && shift
case "$cmd" in
  setup) setup ;;
  test) setup; exec "$VENV/bin/python" -m pytest -q -n 2 --dist loadfile "$@" ;;
  demo) setup; exec "$VENV/bin/python" -m pipelines.train_from_synthetic --preset tiny "$@" ;;
  quick) setup; exec "$VENV/bin/python" -m pipelines.demo "$@" ;;
  python) setup; exec "$VENV/bin/python" "$@" ;;
  *) sed -n '2,10p' "$0" | sed 's/^# \{0,1\}//'; [ -z "$cmd" ] && exit 0 || exit 2 ;;
esac
