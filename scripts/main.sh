#!/usr/bin/env bash
# Set up (if needed) and run the main job on its embedded defaults: the paper's
# reproduction at the quick preset (datasets, encoders, BC/IQL, fine-tuning,
# evaluation, tables, figures, report under runs/quick; resumable).
set -euo pipefail
cd "$(dirname "$0")/.."
./scripts/setup.sh
export MUJOCO_GL="${MUJOCO_GL:-egl}"
.venv/bin/excavrl reproduce --preset quick --out runs/quick
