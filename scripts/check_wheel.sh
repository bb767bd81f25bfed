#!/usr/bin/env bash
# Build the wheel, install it alone in a fresh venv and run the main job from it, outside the checkout:
# the bundled maps, shipped actors, tuned parameters and both C kernels must be inside the package.
# `pip wheel --no-build-isolation` builds what `python -m build` would, without fetching a second setuptools.
set -euo pipefail
repo="$(cd "$(dirname "$0")/.." && pwd)"
tmp="$(mktemp -d)"
trap 'rm -rf "$tmp"' EXIT
python3 -m pip wheel "$repo" --no-deps --no-build-isolation --quiet --disable-pip-version-check -w "$tmp/dist"
python3 -m venv --system-site-packages "$tmp/venv"  # dependencies from this machine, the project from the wheel
"$tmp/venv/bin/pip" install --quiet --disable-pip-version-check --no-deps --no-index "$tmp"/dist/*.whl
cd "$tmp"
"$tmp/venv/bin/python" - "$tmp/venv" <<'PY'
import sys

import agents
import fleet
import world
from agents import _native  # noqa: F401  (raises ImportError when the C kernels are missing)
from world import _native as _world_native  # noqa: F401

for mod in (agents, fleet, world, _native, _world_native):
    assert mod.__file__.startswith(sys.argv[1]), f"{mod.__name__} imported from {mod.__file__}, not the wheel"
PY
"$tmp/venv/bin/fleet" up --out "$tmp/up" >"$tmp/up.log" 2>&1 || { cat "$tmp/up.log"; exit 1; }
test -s "$tmp/up/metrics.json" || { echo "check_wheel: fleet up wrote no metrics.json"; ls "$tmp/up"; exit 1; }
echo "check_wheel: $(basename "$tmp"/dist/*.whl) installs alone and runs fleet up ($(grep -o '"coverage": [0-9.]*' "$tmp/up/metrics.json"))"
