"""Jam rates the check-sim episodes would have had with a lower halt threshold.

Reads check-sim's per-episode log and, for each candidate threshold X, counts the
episodes whose peak contact force |F| = hypot(F_x, F_z) (tracked at 1 kHz) reached X.
Up to the first tick at X an episode is the same whatever the threshold, so this is the
jam rate a halt on |F| at X would give; the reflex halts on each component (F_x, F_z,
M_pitch), and |F| >= |F_z|, so for the force-z halt of a plunge it is an upper bound
(tight: a plunge's force is almost all F_z).

    python docs/results/halt-sweep/halt_sweep.py docs/results/halt-100N/check-sim-20ep.json.episodes.jsonl 70,75,80,85,90,100
"""

from __future__ import annotations

import json
import sys

TERRAINS = ("sand", "pea_pebbles", "marble_chips", "red_mulch", "wood_blocks", "fragmented_rocks")


def main(log: str, thresholds: list[float]) -> None:
    rows = [json.loads(line) for line in open(log) if line.strip().endswith("}")]
    print("| halt at (N) | " + " | ".join(f"{t} plunge / scripted" for t in TERRAINS) + " |")
    print("|---" * (len(TERRAINS) + 1) + "|")
    for x in thresholds:
        cells = []
        for t in TERRAINS:
            rate = {}
            for policy in ("vertical_downward", "scripted"):
                eps = [r for r in rows if r["terrain"] == t and r["policy"] == policy]
                rate[policy] = sum(r["max_contact_force_N"] >= x for r in eps) / max(len(eps), 1)
            n = sum(r["terrain"] == t and r["policy"] == "scripted" for r in rows)
            cells.append(f"{rate['vertical_downward']:.2f} / {rate['scripted']:.2f}" + (f" (n={n})" if n != 20 else ""))
        print(f"| {x:g} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main(sys.argv[1], [float(s) for s in sys.argv[2].split(",")])
