#!/usr/bin/env bash
# The GPU timing run (gpu/timing.py) on a machine with python3, an EGL driver and no network.
#   bash gpu/run.sh --fetch-wheels   here: numpy, moderngl and glcontext wheels for this Python into gpu/wheels/
#   bash gpu/run.sh [--quick]        there: numpy and moderngl from the system or from gpu/wheels/, then the run
# The pack (results/gpu/pack/, from `python gpu/timing.py pack`) and gpu/wheels/ are not in git: carry both.
set -euo pipefail
cd "$(dirname "$0")/.."
if [[ ${1:-} == --fetch-wheels ]]; then
  python3 -m pip download -q -d gpu/wheels --only-binary=:all: numpy moderngl glcontext
  ls gpu/wheels
  exit 0
fi
python=python3
if ! python3 -c "import numpy, moderngl" 2>/dev/null; then
  venv="${TMPDIR:-/tmp}/cloudbench-gpu-venv"
  [[ -x $venv/bin/python ]] || python3 -m venv --system-site-packages "$venv"
  "$venv/bin/python" -m pip install -q --no-index --find-links gpu/wheels numpy moderngl
  python="$venv/bin/python"
fi
exec "$python" gpu/timing.py run "$@"
