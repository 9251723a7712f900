#!/usr/bin/env bash
# Quick start, first command: set up (if needed), then run the main job on the default scene.
set -euo pipefail
cd "$(dirname "$0")"
bash setup.sh
exec .venv/bin/cloudbench run fig4 "$@"
