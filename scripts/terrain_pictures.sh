#!/usr/bin/env bash
# Regenerate docs/img/<terrain>.png: three frames of a scripted penetration per terrain.
set -euo pipefail
cd "$(dirname "$0")/.."
export MUJOCO_GL="${MUJOCO_GL:-egl}"
mkdir -p docs/img
for t in sand pea_pebbles marble_chips red_mulch wood_blocks fragmented_rocks; do
  .venv/bin/excavrl render --terrain "$t" --policy scripted --seed 0 --steps 40 --frames 3 \
    --out "docs/img/$t.png"
done
