"""Jam rate of the straight plunge at another speed, on check-sim's plunge seeds (1000 + i).

    python docs/results/vd-speed/vd_speed.py pea_pebbles,marble_chips 0.03 10 out.jsonl

Appends one JSON line per episode to the given file and prints the jams per terrain;
compare with the 0.02 m/s plunges of `docs/results/halt-100N/check-sim-20ep.json.episodes.jsonl`.
"""

import json
import sys
from collections import Counter
from multiprocessing import Pool

import excavrl  # noqa: F401  (registers the env)
from excavrl.policies.baselines import VerticalDownward
from excavrl.policies.rollout import run_episode
from excavrl.runtime.parallel import env_for


def one(task):
    terrain, speed, seed = task
    r = run_episode(env_for(terrain), VerticalDownward(speed), seed).to_dict()
    r.pop("depth_trace_m")
    return dict(r, speed_m_s=speed)


if __name__ == "__main__":
    terrains, speed, n, out = sys.argv[1].split(","), float(sys.argv[2]), int(sys.argv[3]), sys.argv[4]
    jams, runs = Counter(), Counter()
    with Pool(2) as pool, open(out, "a") as f:
        for r in pool.imap_unordered(one, [(t, speed, 1000 + s) for t in terrains for s in range(n)]):
            f.write(json.dumps(r) + "\n")
            jams[r["terrain"]] += r["jammed"]
            runs[r["terrain"]] += 1
    for t in terrains:
        print(f"{t}: {jams[t]}/{runs[t]} plunges at {speed} m/s jammed")
