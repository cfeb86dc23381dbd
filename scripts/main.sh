#!/usr/bin/env bash
# Set up (if needed) and run the main job on its embedded defaults.
# Until the full pipeline lands (issue 5), the main job is the testbed check.
set -euo pipefail
cd "$(dirname "$0")/.."
./scripts/setup.sh
export MUJOCO_GL="${MUJOCO_GL:-egl}"
mkdir -p runs
.venv/bin/excavrl check-sim --episodes 5 --random-episodes 30 --json runs/check-sim.json
