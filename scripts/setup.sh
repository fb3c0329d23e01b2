#!/usr/bin/env bash
# Set up soijax on a fresh Debian/Ubuntu machine with Python 3.11 or 3.12 (Linux x86-64):
# the system libraries Open3D needs, then a virtual environment in .venv holding exactly
# the versions of requirements/lock-py3.X.txt (hash-checked; what the committed results
# were made with), and soijax in editable mode. Safe to run again: a second run removes
# whatever the lock does not hold. PYTHON=python3.12 picks the interpreter;
# scripts/lock.sh refreshes the lock.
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
PIP=(.venv/bin/python -m pip --disable-pip-version-check)
PYV=$(.venv/bin/python -c 'import sys; print(f"{sys.version_info[0]}.{sys.version_info[1]}")')
LOCK=requirements/lock-py$PYV.txt
if [ ! -f "$LOCK" ]; then
  echo "setup: no lock for Python $PYV (requirements/ has $(ls requirements | grep -o 'py3[.0-9]*' | tr '\n' ' '));" \
       "run with PYTHON=python3.11 or python3.12, or add one with scripts/lock.sh" >&2
  exit 2
fi
echo "setup: installing the locked versions of $LOCK into .venv (first time: a few minutes)"
"${PIP[@]}" install -q --require-hashes --no-deps -r "$LOCK"
# what an earlier set-up or a hand install left beside the lock goes: the venv is the lock
extra=$(.venv/bin/python - "$LOCK" <<'PY'
import importlib.metadata as md, re, sys
norm = lambda n: re.sub(r"[-_.]+", "-", n).lower()
locked = {norm(m.group(1)) for m in re.finditer(r"(?m)^([A-Za-z0-9_.-]+)==", open(sys.argv[1]).read())}
keep = locked | {"pip", "setuptools", "wheel", "soijax"}
print(" ".join(sorted({norm(d.metadata["Name"]) for d in md.distributions()} - keep)))
PY
)
if [ -n "$extra" ]; then
  echo "setup: removing what the lock does not hold: $extra"
  "${PIP[@]}" uninstall -q -y $extra
fi
# (the build backend's own chatter goes to the log unless the install fails)
"${PIP[@]}" install -q --no-deps -e . > .venv/soijax-install.log 2>&1 || { cat .venv/soijax-install.log >&2; exit 1; }
echo "setup: done ($(.venv/bin/python -c 'import jax, mujoco, open3d; print("jax", jax.__version__, "| mujoco", mujoco.__version__, "| open3d", open3d.__version__, "|", "'"$LOCK"'")' 2>/dev/null))"
