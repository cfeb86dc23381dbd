#!/usr/bin/env bash
# Set up (if needed) and run the linter and the test suite.
set -euo pipefail
cd "$(dirname "$0")/.."
./scripts/setup.sh
export MUJOCO_GL="${MUJOCO_GL:-egl}"
.venv/bin/ruff check src tests
.venv/bin/python -m pytest tests
