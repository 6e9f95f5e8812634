#!/usr/bin/env bash
# Set up t2s on a fresh Debian/Ubuntu machine: headless-GL system packages, a virtual
# environment in .venv, and t2s with its pinned dependencies. Safe to re-run.
set -euo pipefail
cd "$(dirname "$0")/.."

GL_PACKAGES=(libegl1 libegl-mesa0 libgl1-mesa-dri)
missing=()
if command -v dpkg >/dev/null 2>&1; then
  for pkg in "${GL_PACKAGES[@]}"; do
    dpkg -s "$pkg" >/dev/null 2>&1 || missing+=("$pkg")
  done
fi
if [ ${#missing[@]} -gt 0 ]; then
  if [ "$(id -u)" = 0 ]; then
    echo "[setup] installing headless rendering packages: ${missing[*]}"
    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "${missing[@]}" >/dev/null
  else
    echo "[setup] headless rendering needs: sudo apt-get install -y ${missing[*]}"
    echo "[setup] (or, for OSMesa instead of EGL: sudo apt-get install -y libosmesa6)"
    exit 1
  fi
fi

PYTHON=${PYTHON:-python3.11}
command -v "$PYTHON" >/dev/null 2>&1 || { echo "[setup] $PYTHON not found: t2s needs Python 3.11"; exit 1; }
[ -x .venv/bin/python ] || "$PYTHON" -m venv .venv
.venv/bin/python -m pip install -q -e ".[dev,cluster]" 2> >(grep -v "is ignored: it is neither a file nor a directory" >&2)
echo "[setup] ready: .venv/bin/t2s"
