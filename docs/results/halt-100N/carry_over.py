"""Carry the 100 N log's random-action episodes into the 75 N check-sim log, or verify them.

Why this is exact, not an approximation: the only physics difference between the two logs
is the reflex's z threshold (checked below: each row's `sim_key` equals today's physics key
with `force_z_N` set back to 100). The env records `max_contact_force_N` as the largest
hypot(F_x, F_z) of the same estimated wrench the reflex tests on every 1 ms tick, so an
episode whose peak stayed below 75 N never had |F_z| above either threshold; the x and
pitch thresholds did not change. The halt then decided nothing in it, and the episode ran
tick for tick as it would at 75 N.

Seed 4000 of every terrain is not carried: check-sim runs it again at 75 N, and
`verify` compares those re-runs with the 100 N rows field by field.

    python docs/results/halt-100N/carry_over.py carry    # append to the 75 N log (idempotent)
    python docs/results/halt-100N/carry_over.py verify   # re-runs against 100 N rows
"""

import dataclasses
import json
import sys
from pathlib import Path

from excavrl.envs.config import PenetrationConfig, physics_key

HERE = Path(__file__).parent
OLD_LOG = HERE / "check-sim-20ep.json.episodes.jsonl"
NEW_LOG = HERE.parent / "check-sim-20ep.json.episodes.jsonl"
OLD_FORCE_Z_N = 100.0
VERIFY_SEED = 4000
# Fields that must agree between a re-run and its 100 N row (wall time and keys differ).
OUTCOME = ("steps", "episode_return", "success", "jammed", "unstable", "max_contact_force_N",
           "mean_contact_force_N", "final_depth_m", "sim_time_s", "mujoco_warnings", "bed",
           "contact_x_m", "n_dynamic_particles")


def _rows(path: Path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def _keys(terrain: str) -> tuple[str, str]:
    """(today's physics key, the key of today's physics with the 100 N z halt)."""
    cfg = PenetrationConfig(terrain=terrain)
    old = dataclasses.replace(cfg, reflex=dataclasses.replace(cfg.reflex, force_z_N=OLD_FORCE_Z_N))
    return physics_key(terrain, cfg), physics_key(terrain, old)


def carry() -> None:
    new_rows = _rows(NEW_LOG)
    have = {r["task_key"] for r in new_rows if r["sim_key"] == _keys(r["terrain"])[0]}
    halt = PenetrationConfig().reflex.force_z_N
    added = 0
    with NEW_LOG.open("a") as f:
        for row in _rows(OLD_LOG):
            if row["policy"] != "random" or row["seed"] == VERIFY_SEED:
                continue
            now, then = _keys(row["terrain"])
            if row["sim_key"] != then:
                raise SystemExit(f"{row['task_key']}: physics differ by more than the z halt; run it again")
            if not row["max_contact_force_N"] < halt:
                raise SystemExit(f"{row['task_key']}: peak {row['max_contact_force_N']:.1f} N reached the halt")
            if row["task_key"] in have:
                continue
            f.write(json.dumps({**row, "sim_key": now, "carried_over_from": "halt-100N"}) + "\n")
            added += 1
    print(f"carried {added} random-action episodes into {NEW_LOG}")


def verify() -> None:
    old = {r["task_key"]: r for r in _rows(OLD_LOG) if r["policy"] == "random"}
    checked = 0
    for row in _rows(NEW_LOG):
        if row["policy"] != "random" or row["seed"] != VERIFY_SEED or row["task_key"] not in old:
            continue
        if row["sim_key"] != _keys(row["terrain"])[0]:
            continue
        diff = [k for k in OUTCOME if row[k] != old[row["task_key"]][k]]
        print(f"{row['task_key']}: {'identical' if not diff else 'DIFFERS in ' + ', '.join(diff)}")
        checked += 1
    print(f"{checked} re-runs compared")


if __name__ == "__main__":
    {"carry": carry, "verify": verify}[sys.argv[1] if len(sys.argv) > 1 else "verify"]()
