#!/usr/bin/env bash
# Set up (if needed) and run the linter and the test suite.
set -euo pipefail
cd "$(dirname "$0")/.."
./scripts/setup.sh
export MUJOCO_GL="${MUJOCO_GL:-egl}"
.venv/bin/ruff check src tests studies scripts
# One test process per core (EXCAVRL_TEST_WORKERS=0 runs them in this process);
# the slowest tests are listed so a creeping suite shows.
# --dist loadgroup keeps each xdist_group in one process (the Ray tests share one cluster).
.venv/bin/python -m pytest tests -n "${EXCAVRL_TEST_WORKERS:-auto}" --dist loadgroup --durations=15
