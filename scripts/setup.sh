#!/usr/bin/env bash
# Installs what the project needs on a fresh machine, and nothing twice:
#   - `just` (PyPI package rust-just, pinned) and Blender's Python module `bpy`
#     (pinned, Python 3.11) into the project's virtual environment .venv/
#   - the Khronos glTF validator (npm, pinned in package.json) into node_modules/
#   - a headless Chromium (Debian's chromium-headless-shell) for the live view's test
#   - the release build of `neft`
# Options: --no-blender skips bpy (the built-in renderer is used instead);
#          --no-build skips the cargo build.
set -euo pipefail
cd "$(dirname "$0")/.."

want_blender=1
want_build=1
for a in "$@"; do
  case "$a" in
    --no-blender) want_blender=0 ;;
    --no-build) want_build=0 ;;
    *) echo "setup.sh: unknown option $a" >&2; exit 2 ;;
  esac
done

JUST_VERSION=1.59.0
PY=${PYTHON:-python3.11}
command -v "$PY" >/dev/null 2>&1 || PY=python3
if ! "$PY" -c 'import sys; assert sys.version_info[:2] == (3, 11)' 2>/dev/null; then
  echo "setup.sh: Python 3.11 is needed (bpy's wheels are built for it); found $("$PY" --version 2>&1)" >&2
  exit 1
fi

if [ ! -x .venv/bin/python ]; then
  echo "setup: creating .venv"
  "$PY" -m venv .venv
fi
if ! .venv/bin/just --version 2>/dev/null | grep -q "$JUST_VERSION"; then
  echo "setup: installing just $JUST_VERSION"
  .venv/bin/pip install --disable-pip-version-check -q "rust-just==$JUST_VERSION"
fi
if [ "$want_blender" = 1 ]; then
  if ! .venv/bin/python - <<'PY' 2>/dev/null
import re, sys
want = dict(l.strip().split("==") for l in open("blender_scripts/requirements.txt") if "==" in l)
import bpy, numpy
assert bpy.app.version_string.split()[0] == want["bpy"], bpy.app.version_string
assert numpy.__version__ == want["numpy"]
PY
  then
    echo "setup: installing Blender's bpy module (large download)"
    .venv/bin/pip install --disable-pip-version-check -q -r blender_scripts/requirements.txt
  fi
fi

if [ -f package.json ]; then
  if ! node -e "require('./node_modules/gltf-validator')" 2>/dev/null; then
    echo "setup: installing the glTF validator (npm)"
    npm ci --no-audit --no-fund --loglevel=error
  fi
fi

# A headless Chromium, for the live view's browser test (Debian's package).
if ! command -v chromium-headless-shell >/dev/null 2>&1 && ! command -v chromium >/dev/null 2>&1; then
  if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then
    echo "setup: installing chromium-headless-shell (apt)"
    if ! { apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium-headless-shell >/dev/null; }; then
      echo "setup: installing chromium-headless-shell failed: the live view's browser test is skipped (and fails under CI=true)" >&2
    fi
  else
    echo "setup: no headless Chromium, and no apt-get as root to install one: the live view's browser test is skipped (and fails under CI=true)" >&2
  fi
fi

if [ "$want_build" = 1 ]; then
  echo "setup: building neft (release)"
  cargo build --release --locked -p pipeline
fi
echo "setup: done"
