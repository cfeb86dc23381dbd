"""Policy specs: what a trial or a job runs, named so that worker processes build it themselves.

    {"kind": "baseline", "name": "vertical_downward" | "scripted"}
    {"kind": "demonstrator", "name": "scripted" | "teleop"}  (the datasets' demonstrators)
    {"kind": "checkpoint", "path": <checkpoint dir>, "z_demo": [floats] | None, "weights": sha256}
    {"kind": "fixed", "action": [8 floats in [-1, 1]]}  (one action held: pipeline.fixed_action)

`checkpoint_spec` builds a checkpoint's (the weights' hash keys logged trials to these
weights); `policy_spec` turns what a user names (a checkpoint or run folder, or a
baseline) into a spec, its z_demo from `learning.z_demo_for`, the one answer to which
z_demo a policy runs with on a terrain.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from ..runtime.files import short_hash

_POLICIES: dict[str, object] = {}


def checkpoint_spec(path: str | Path, z_demo) -> dict:
    """The spec of a policy checkpoint (a checkpoint or run folder), with the hash of its weights."""
    from ..learning.checkpoint import WEIGHTS_FILE, CheckpointError, latest_checkpoint

    path = Path(path).resolve()
    ckpt = path if (path / WEIGHTS_FILE).exists() else latest_checkpoint(path)
    if ckpt is None:
        raise CheckpointError(f"{path}: no checkpoint here (expected {WEIGHTS_FILE}, or a run folder with "
                              "checkpoints/step_<N>/).")
    digest = short_hash((ckpt / WEIGHTS_FILE).read_bytes())
    return {"kind": "checkpoint", "path": str(path), "z_demo": None if z_demo is None else list(z_demo),
            "weights": digest}


def build_policy(spec: dict):
    """The policy a spec names (cached per process: checkpoints load once per worker)."""
    key = json.dumps(spec, sort_keys=True)
    if key not in _POLICIES:
        if spec["kind"] == "baseline":
            from ..policies.baselines import make_policy

            _POLICIES[key] = make_policy(spec["name"])
        elif spec["kind"] == "demonstrator":
            from ..data.collect import make_source_policy

            _POLICIES[key] = make_source_policy(spec["name"])
        elif spec["kind"] == "fixed":
            from ..policies.baselines import FixedAction

            _POLICIES[key] = FixedAction(spec["action"])
        elif spec["kind"] == "checkpoint":
            from ..learning import load_policy

            z = None if spec.get("z_demo") is None else np.asarray(spec["z_demo"], np.float32)
            _POLICIES[key] = load_policy(spec["path"], z_demo=z)
        else:
            raise ValueError(f"Unknown policy spec kind {spec['kind']!r}: expected baseline, demonstrator, "
                             "fixed or checkpoint.")
    return _POLICIES[key]


def policy_spec(policy: str, terrain: str, data_dir=None) -> dict:
    """The spec of `policy` on `terrain`: a baseline's name, or a checkpoint or run folder (its
    z_demo: the one recorded for `terrain`, else from the terrain's scripted demos in the
    data folder `data_dir`, None: the default one)."""
    from ..policies.baselines import POLICIES, make_policy

    if not Path(policy).exists():
        if policy not in POLICIES:
            raise FileNotFoundError(f"--policy {policy}: no such checkpoint or run folder, and not a baseline "
                                    f"({', '.join(POLICIES)}). Give the folder `excavrl train --out` wrote, or a "
                                    "baseline's name.")
        make_policy(policy)
        return {"kind": "baseline", "name": policy}
    from ..data.store import as_data_dir, staged_episodes
    from ..learning import load_agent, z_demo_for
    from ..learning.train import recorded_z_demos

    _, enc, meta = load_agent(policy)
    demos = None
    if enc is not None and terrain not in recorded_z_demos(meta):
        dd = as_data_dir(data_dir)
        demos = staged_episodes(dd, terrain, "scripted")
        if not demos:
            raise ValueError(f"The policy has no z_demo for {terrain}: collect scripted demos first "
                             f"(excavrl collect --terrain {terrain} --source scripted --episodes 10"
                             f"{'' if data_dir is None else f' --data-dir {dd.root}'}).")
    z = z_demo_for(enc, meta, terrain, demos)
    return checkpoint_spec(policy, None if z is None else [float(v) for v in z])
