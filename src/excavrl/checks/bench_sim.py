"""`excavrl bench sim`: real-time factor per terrain on one core, where the time goes,
and the peak memory of one simulation process.

The real-time factor is given twice: over wall time (what a user waits) and over this
process's CPU time, which a shared virtual machine's stolen time or a busy neighbour
cannot lower (on 2026-12-14 pea pebbles ran at 0.58x real time per CPU second while
check-sim, beside other jobs on a host stealing CPU, had logged 0.11x of wall time).

Each terrain runs in a fresh process (so its peak RSS is its own), scripted episodes on
cached beds, on the current executor (`runtime.executor`: local processes or a Ray
cluster), one terrain at a time unless `workers` > 1. Time split: MuJoCo's own timers
(collision, constraint solver, rest of mj_step) versus everything else in the agent step
(Python control loop, RFT, wrench).
"""

from __future__ import annotations

import resource
import time

import numpy as np

from ..runtime.parallel import run_tasks
from ..runtime.provenance import CPUShare, hardware, versions, write_json_atomic


def _bench_one(terrain: str, episodes: int, scene_overrides: dict | None = None) -> dict:
    import mujoco

    from ..envs import PenetrationConfig, PenetrationEnv
    from ..policies.baselines import make_policy
    from .bench_beds import scene_config

    env = PenetrationEnv(config=PenetrationConfig(terrain=terrain, scene=scene_config(scene_overrides)))
    base = env
    policy = make_policy("scripted")
    sim = wall = cpu = step_s = coll_s = solver_s = 0.0
    physics_steps = 0
    contacts = []
    for ep in range(episodes):
        obs, info = env.reset(seed=5000 + ep)
        policy.reset(np.random.default_rng(ep))
        d = base.scene.data
        timers0 = [d.timer[i].duration for i in range(len(d.timer))]
        sim0 = d.time
        t0, c0 = time.perf_counter(), time.process_time()
        done = False
        while not done:
            obs, r, term, trunc, info = env.step(policy.act(obs))
            contacts.append(d.ncon)
            done = term or trunc
        wall += time.perf_counter() - t0
        cpu += time.process_time() - c0
        sim += d.time - sim0
        physics_steps += int(round((d.time - sim0) / base.scene.model.opt.timestep))
        T = mujoco.mjtTimer
        step_s += d.timer[T.mjTIMER_STEP].duration - timers0[T.mjTIMER_STEP]
        coll_s += d.timer[T.mjTIMER_POS_COLLISION].duration - timers0[T.mjTIMER_POS_COLLISION]
        solver_s += d.timer[T.mjTIMER_CONSTRAINT].duration - timers0[T.mjTIMER_CONSTRAINT]
    # MuJoCo timers are in ms only when the timer callback is set; fall back to wall split.
    return {
        "terrain": terrain,
        "realtime_factor": sim / wall,
        "realtime_factor_cpu": sim / max(cpu, 1e-9),
        "ms_per_physics_step": 1e3 * wall / max(physics_steps, 1),
        "mj_step_share": min(1.0, step_s / max(wall, 1e-9)) if step_s else None,
        "collision_share": coll_s / max(step_s, 1e-9) if step_s else None,
        "solver_share": solver_s / max(step_s, 1e-9) if step_s else None,
        "mean_contacts": float(np.mean(contacts)),
        "dynamic_particles": base.scene.n_dynamic_particles,
        "peak_rss_MB": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
        "episodes": episodes,
        "sim_seconds": sim,
    }


def _enable_timers() -> None:
    import mujoco

    mujoco.set_mjcb_time(time.perf_counter)


def _run(task: tuple) -> dict:
    terrain, episodes, scene_overrides = task
    _enable_timers()
    return _bench_one(terrain, episodes, scene_overrides)


GOAL_REALTIME_FACTOR_CPU = 1.0  # every particle terrain at least real time per CPU second


def load_reference(path: str) -> dict:
    """A `bench sim --json` report to compare against, with a clear error if it is not one."""
    import json
    from pathlib import Path

    try:
        ref = json.loads(Path(path).read_text())
        rows = ref["terrains"]
        {t: r["realtime_factor_cpu"] for t, r in rows.items()}
    except FileNotFoundError:
        raise ValueError(f"--compare {path}: no such file. Give a report written by "
                         "`excavrl bench sim --json FILE`.") from None
    except (ValueError, KeyError, TypeError, AttributeError) as exc:
        raise ValueError(f"--compare {path}: not a `bench sim --json` report ({type(exc).__name__}: {exc}).") from None
    return ref


def compare_rows(report: dict, reference: dict) -> dict:
    """Per terrain: the reference's and this run's real-time factor per CPU second and their ratio."""
    out = {}
    for t, row in report["terrains"].items():
        ref = reference["terrains"].get(t)
        before = None if ref is None else ref["realtime_factor_cpu"]
        out[t] = {"reference_realtime_factor_cpu": before, "realtime_factor_cpu": row["realtime_factor_cpu"],
                  "speedup": None if not before else row["realtime_factor_cpu"] / before}
    return out


def bench_sim(terrains: list[str], episodes: int, json_path: str | None, workers: int = 1,
              compare: str | None = None, scene_overrides: dict | None = None) -> dict:
    """Run the benchmark; with `compare`, also the side-by-side against that earlier report
    (the same machine gives comparable factors: the report records its hardware).
    `scene_overrides` (SceneConfig field -> value) measures another setting of a lever."""
    from .bench_beds import scene_config

    scene_config(scene_overrides)  # an unknown field fails before anything runs
    reference = load_reference(compare) if compare else None
    share = CPUShare()
    rows = run_tasks(_run, [(t, episodes, scene_overrides or {}) for t in terrains], workers, "bench sim",
                     start_method="spawn", fresh_process=True)
    report = {"terrains": {r["terrain"]: r for r in rows}, "versions": versions(), "hardware": hardware(),
              "goal_realtime_factor_cpu": GOAL_REALTIME_FACTOR_CPU, "goal_peak_rss_MB": 300.0,
              "cpu_share": share.result(), "scene_overrides": scene_overrides or {}}
    if reference is not None:
        report["compare"] = {"reference": str(compare), "reference_hardware": reference.get("hardware"),
                             "reference_versions": reference.get("versions"),
                             "terrains": compare_rows(report, reference)}
    if json_path:
        write_json_atomic(json_path, report)
    return report
