#!/usr/bin/env bash
# Refresh the locked versions that scripts/setup.sh installs:
#   bash scripts/lock.sh            # re-resolve from pyproject.toml's ranges
# requirements/lock-py3.11.txt is resolved from pyproject.toml (with the test extras) under
# requirements/constraints.txt (the versions the committed results were made with) and
# without requirements/excludes.txt (what nothing imports); lock-py3.12.txt holds the same
# versions wherever they exist for 3.12, so both Pythons run the same code. Both are for
# Linux x86-64 (glibc >= 2.35) with sha256 hashes. After a refresh, run the suite and the
# demo (tests/test_readme.py compares the demo with the README) before committing.
set -euo pipefail
cd "$(dirname "$0")/.."
UV=${UV:-}
if [ -z "$UV" ]; then
  # uv resolves for another Python version and platform than this machine's
  [ -x .venv-lock/bin/uv ] || { python3 -m venv .venv-lock && .venv-lock/bin/python -m pip install -q uv==0.13.15; }
  UV=.venv-lock/bin/uv
fi
common=(pyproject.toml --extra test -c requirements/constraints.txt --excludes requirements/excludes.txt
        --python-platform x86_64-manylinux_2_35 --generate-hashes --no-header --quiet)
"$UV" pip compile "${common[@]}" --python-version 3.11 -o requirements/lock-py3.11.txt
pins=$(mktemp --suffix .txt); trap 'rm -f "$pins"' EXIT
grep -oE '^[A-Za-z0-9_.-]+==[^ ]+' requirements/lock-py3.11.txt > "$pins"
"$UV" pip compile "${common[@]}" --python-version 3.12 -c "$pins" -o requirements/lock-py3.12.txt
# name the 3.11 lock where uv wrote the temporary pin file, so a refresh diffs only what changed
sed -i "s|-c $pins|-c requirements/lock-py3.11.txt|" requirements/lock-py3.12.txt
for v in 3.11 3.12; do
  echo "requirements/lock-py$v.txt: $(grep -c '==' requirements/lock-py$v.txt) packages;" \
    "$(grep -oE '^(jax|mujoco|flax|optax|ott-jax)==[^ ]+' requirements/lock-py$v.txt | tr '\n' ' ')"
done
