#!/usr/bin/env bash
# Set up soijax on a fresh Debian/Ubuntu machine with Python >= 3.11:
# the system libraries Open3D needs, then a virtual environment in .venv with
# soijax and its test extras installed in editable mode. Safe to run again.
set -euo pipefail
cd "$(dirname "$0")/.."

need_libs=0
for lib in libusb-1.0.so.0 libGL.so.1 libEGL.so.1 libOSMesa.so; do
  ldconfig -p 2>/dev/null | grep -q "$lib" || need_libs=1
done
PY=${PYTHON:-python3}
$PY -c 'import venv, ensurepip' 2>/dev/null || need_libs=1
# the viewer's browser test drives a headless Chromium (playwright, pointed at the system browser)
need_browser=0
command -v chromium >/dev/null 2>&1 || command -v chromium-browser >/dev/null 2>&1 || need_browser=1
if [ "$need_libs" = 1 ] || [ "$need_browser" = 1 ]; then
  SUDO=""
  [ "$(id -u)" -ne 0 ] && SUDO=sudo
  $SUDO apt-get update -qq
fi
if [ "$need_libs" = 1 ]; then
  # Open3D needs libusb and libGL; MuJoCo's offscreen cameras render through EGL
  # (Mesa's software renderer without a GPU) or, failing that, OSMesa
  echo "setup: installing system packages (libusb-1.0-0 libgl1 libegl1 libegl-mesa0 libosmesa6 python3-venv)"
  $SUDO apt-get install -y -qq libusb-1.0-0 libgl1 libegl1 libegl-mesa0 libgl1-mesa-dri libosmesa6 >/dev/null
  $PY -c 'import venv, ensurepip' 2>/dev/null || $SUDO apt-get install -y -qq python3-venv >/dev/null
fi
if [ "$need_browser" = 1 ]; then
  # Debian names it chromium, Ubuntu chromium-browser (a snap there, which may not install headless)
  echo "setup: installing chromium (for the viewer's browser test)"
  $SUDO apt-get install -y -qq chromium >/dev/null 2>&1 || $SUDO apt-get install -y -qq chromium-browser >/dev/null 2>&1 \
    || echo "setup: could not install chromium; tests/test_viewer.py will skip its browser test"
fi

if [ ! -x .venv/bin/python ]; then
  echo "setup: creating .venv with $($PY --version)"
  $PY -m venv .venv
fi
.venv/bin/python -m pip install -q --disable-pip-version-check --upgrade pip >/dev/null
echo "setup: installing soijax and its dependencies into .venv (first time: a few minutes)"
.venv/bin/python -m pip install -q --disable-pip-version-check -e ".[test]"
echo "setup: done ($(.venv/bin/python -c 'import jax, mujoco, open3d; print("jax", jax.__version__, "| mujoco", mujoco.__version__, "| open3d", open3d.__version__)' 2>/dev/null))"
