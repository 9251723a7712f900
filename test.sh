#!/usr/bin/env bash
# Quick start, second command: set up (if needed), then run the whole test suite.
set -euo pipefail
cd "$(dirname "$0")"
bash setup.sh --browser  # the site test needs a real browser; run.sh does not
# One pytest worker per core (pytest-xdist): most tests are renders that use one core's worth at a time. The Dask
# tests share one LocalCluster, so they stay on one worker (their xdist_group). The checks of the committed results
# site (marker `committed`: in chromium, and rebuilt on a fresh clone) test the results, not the code: CI runs them
# as a stage of their own, and `bash test.sh -m committed` here (a later -m replaces this one).
# The accuracy gate's planted faults (marker `gate`) and the Dask executor's tests (`dask`) run in CI's accuracy and
# Dask stages, and here with `bash test.sh -m gate` or `-m dask`: together they are two minutes of renders.
exec .venv/bin/python -m pytest -q -n auto --dist loadgroup -m "not committed and not gate and not dask" \
  --durations=15 "$@"
