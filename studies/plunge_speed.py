"""Jam rate of the straight plunge at other speeds, on check-sim's plunge seeds (1000 + i).

    python studies/plunge_speed.py --scale full --out studies/plunge_speed

The vertical-downward baseline (`VerticalDownward(speed_m_s)`, check-sim's runs at
0.02 m/s) at each speed on the same seeds, so the speeds compare paired: per terrain and
speed the jam and success rates, steps and peak contact force. Writes OUT/plunge_speed.json.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from excavrl.policies.baselines import VerticalDownward
from excavrl.policies.rollout import run_episode
from excavrl.runtime.files import write_json_atomic
from excavrl.runtime.parallel import default_workers, env_for, run_tasks
from excavrl.terrains import HELD_OUT_TERRAINS, TRAINING_TERRAINS

SCALES = {  # terrains, episodes per speed, speeds (m/s)
    "tiny": (("sand",), 1, (0.02, 0.03)),
    "full": ((*TRAINING_TERRAINS, *HELD_OUT_TERRAINS), 20, (0.01, 0.02, 0.03)),
}
SEED_BASE = 1000  # check-sim's plunge seeds


def episode(task: tuple) -> dict:
    terrain, speed, seed = task
    r = run_episode(env_for(terrain), VerticalDownward(speed), seed)
    return {"terrain": terrain, "speed_m_s": speed, "seed": seed, "jammed": r.jammed, "success": r.success,
            "steps": r.steps, "max_contact_force_N": r.max_contact_force_N}


def main(scale: str, out: Path, workers: int) -> dict:
    terrains, n, speeds = SCALES[scale]
    rows = run_tasks(episode, [(t, v, SEED_BASE + i) for t in terrains for v in speeds for i in range(n)], workers,
                     "plunges")
    cells = []
    for t in terrains:
        for v in speeds:
            mine = [r for r in rows if r["terrain"] == t and r["speed_m_s"] == v]
            cells.append({"terrain": t, "speed_m_s": v, "n": len(mine),
                          **{f"{k}_rate": float(np.mean([r[k] for r in mine])) for k in ("jammed", "success")},
                          "mean_steps": float(np.mean([r["steps"] for r in mine])),
                          "mean_max_contact_force_N": float(np.mean([r["max_contact_force_N"] for r in mine]))})
    report = {"scale": scale, "cells": cells, "episodes": rows}
    write_json_atomic(out / "plunge_speed.json", report)
    for c in cells:
        print(f"{c['terrain']:18s} {c['speed_m_s']:.3f} m/s: jams {c['jammed_rate']:.2f}, success "
              f"{c['success_rate']:.2f}, peak force {c['mean_max_contact_force_N']:.1f} N (n={c['n']})")
    return report


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scale", choices=sorted(SCALES), default="full")
    ap.add_argument("--out", type=Path, default=Path(__file__).with_suffix(""))
    ap.add_argument("--workers", type=int, default=0, help="tasks at once (0: the CPUs this process may use)")
    a = ap.parse_args()
    main(a.scale, a.out, a.workers or default_workers())
