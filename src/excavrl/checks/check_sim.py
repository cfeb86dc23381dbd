"""`excavrl check-sim`: does the testbed show the paper's phenomena, stably?

Per terrain: vertical-downward jam rate, the scripted demonstrator's success, jam rate,
length and return spread, contact forces, real-time factor; across all terrains:
random-action episodes counted for instability and MuJoCo warnings; and whether one
fixed action sequence gives different outcomes on different beds.
"""

from __future__ import annotations

from functools import cache
from pathlib import Path

import numpy as np

from ..envs import PenetrationConfig
from ..envs.beds import prepare_beds
from ..envs.config import physics_key
from ..policies.baselines import POLICIES, make_policy
from ..policies.rollout import run_episode
from ..report.stats import bootstrap_ci, wilson_ci
from ..runtime.episode_log import read_log, run_resumable
from ..runtime.parallel import env_for, run_tasks
from ..runtime.provenance import versions, write_json_atomic
from ..terrains import get_terrain

FIXED_SEQUENCE_SEED = 12345  # the fixed action sequence of the distribution check


def _episode(task) -> dict:
    terrain, policy, seed, fixed = task
    env = env_for(terrain)
    actions = None
    if fixed:
        rng = np.random.default_rng(FIXED_SEQUENCE_SEED)
        actions = rng.uniform(-1, 1, size=(150, 8)).astype(np.float32)
        actions[:, 6] = rng.uniform(-1.0, -0.3, size=150)  # mostly downward
    r = run_episode(env, make_policy("scripted" if fixed else policy), seed, actions=actions)
    out = r.to_dict()
    out["policy"] = policy
    out["task_key"] = _task_key(task)
    out.pop("depth_trace_m")
    out["fixed"] = fixed
    out["sim_key"] = sim_key(terrain, policy)
    return out


_physics_key = cache(physics_key)


def sim_key(terrain: str, policy: str) -> str:
    """Names the physics an episode ran with (terrain spec and env config) and, for a
    versioned demonstrator, its rules: a resumed log reuses only the episodes of the
    physics and demonstrators it runs now."""
    version = getattr(POLICIES.get(policy), "version", None)
    return _physics_key(terrain) + (f"/v{version}" if version is not None else "")


def _task_key(task) -> str:
    terrain, policy, seed, fixed = task
    return f"{terrain}/{policy}/{seed}/{int(fixed)}"


def _run_resumable(tasks: list, workers: int, json_path: str | None) -> list[dict]:
    """Run the episodes, appending each finished one to `<json>.episodes.jsonl`
    (`runtime.episode_log`: a resumed run runs only what the log lacks for today's physics)."""
    def prepare(todo):
        prepare_beds({(t[0], t[2]) for t in todo}, workers)

    if not json_path:
        prepare(tasks)
        return run_tasks(_episode, tasks, workers, "check-sim episodes")
    return run_resumable(_episode, tasks, _task_key, Path(str(json_path) + ".episodes.jsonl"),
                         lambda row: row.get("sim_key") == sim_key(row["terrain"], row["policy"]),
                         workers, "check-sim episodes",
                         # a report rebuilt from a complete log settles nothing
                         before=prepare)


def _stats(rows: list[dict]) -> dict:
    ret = np.array([r["episode_return"] for r in rows])
    return {
        "n": len(rows),
        "success_rate": float(np.mean([r["success"] for r in rows])),
        "jam_rate": float(np.mean([r["jammed"] for r in rows])),
        "mean_steps": float(np.mean([r["steps"] for r in rows])),
        "return_mean": float(ret.mean()),
        "return_std": float(ret.std()),
        "mean_max_contact_force_N": float(np.mean([r["max_contact_force_N"] for r in rows])),
    }


def _ci95(values) -> list[float] | None:
    """95% percentile-bootstrap interval of the mean over episodes (is a near miss noise?);
    None below two episodes."""
    if len(values) < 2:
        return None
    low, high, _ = bootstrap_ci(values)
    return [low, high]


def _wilson95(flags) -> list[float] | None:
    """Wilson score interval of a rate (`stats.wilson_ci`), None for no episodes."""
    return None if not len(flags) else list(wilson_ci(int(np.sum(flags)), len(flags)))


def _ci_text(ci: list[float] | None, digits: int) -> str:
    return "" if ci is None else f", 95% CI [{ci[0]:.{digits}f}, {ci[1]:.{digits}f}]"


def _quantiles(values) -> list[float] | None:
    """5th, 50th and 95th percentiles, None for no values."""
    values = [v for v in values if v == v]  # NaN: an episode logged before the field existed
    return None if not values else [float(q) for q in np.quantile(values, [0.05, 0.5, 0.95])]


def terrain_row(mine: list[dict]) -> dict:
    """One terrain's row of the report from its logged episodes.

    The mean max contact force is over the plunges and scripted episodes, the two
    policies that penetrate: random-action episodes (the stability test) wander at a few
    newtons and would make the hardest-terrain target depend on how many were run.
    The `*_ci95` entries are 95% intervals: Wilson's for the jam rate, a bootstrap over
    episodes for the means.
    """
    vd_rows = [r for r in mine if r["policy"] == "vertical_downward"]
    sc_rows = [r for r in mine if r["policy"] == "scripted"]
    vd, sc = _stats(vd_rows), _stats(sc_rows)
    penetrating = [r["max_contact_force_N"] for r in vd_rows + sc_rows]
    fixed = [r for r in mine if r["fixed"]]
    rnd = [r for r in mine if r["policy"] == "random"]
    sim = sum(r["sim_time_s"] for r in mine)
    wall = sum(r["wall_time_s"] for r in mine)
    halted = [r for r in vd_rows if r["jammed"]]
    target = PenetrationConfig().target_depth_m
    return {
        "vertical_downward_jam_rate": vd["jam_rate"],
        # Where the plunge halts, and how far its teeth then are from the rigid bottom; and,
        # for every plunge, how much bed lies under the target plane (surface - target).
        "plunge_halt_depth_m_q05_50_95": _quantiles([r["final_depth_m"] for r in halted]),
        "plunge_halt_floor_distance_m_q05_50_95": _quantiles([r.get("final_teeth_height_m", np.nan)
                                                              for r in halted]),
        "target_floor_distance_m_q05_50_95": _quantiles([r.get("final_teeth_height_m", np.nan) + r["final_depth_m"]
                                                         - target for r in vd_rows]),
        "vertical_downward_jam_rate_ci95": _wilson95([r["jammed"] for r in vd_rows]),
        "vertical_downward_success_rate": vd["success_rate"],
        "vertical_downward_mean_max_contact_force_N": vd["mean_max_contact_force_N"],
        "scripted_success_rate": sc["success_rate"],
        "scripted_success_rate_ci95": _wilson95([r["success"] for r in sc_rows]),
        "scripted_jam_rate": sc["jam_rate"],
        "scripted_jam_rate_ci95": _wilson95([r["jammed"] for r in sc_rows]),
        "scripted_mean_steps": sc["mean_steps"],
        "scripted_mean_steps_ci95": _ci95([r["steps"] for r in sc_rows]),
        "scripted_return_mean": sc["return_mean"],
        "scripted_return_mean_ci95": _ci95([r["episode_return"] for r in sc_rows]),
        "scripted_mean_max_contact_force_N": sc["mean_max_contact_force_N"],
        "scripted_mean_max_contact_force_N_ci95": _ci95([r["max_contact_force_N"] for r in sc_rows]),
        "scripted_return_std": sc["return_std"],
        "scripted_return_std_over_abs_mean": sc["return_std"] / max(abs(sc["return_mean"]), 1e-9),
        "mean_max_contact_force_N": float(np.mean(penetrating)),
        "mean_max_contact_force_N_ci95": _ci95(penetrating),
        "fixed_sequence_final_depth_std_m": float(np.std([r["final_depth_m"] for r in fixed])),
        "fixed_sequence_return_std": float(np.std([r["episode_return"] for r in fixed])),
        "fixed_sequence_beds": sorted({r["bed"] for r in fixed}),
        "realtime_factor": sim / max(wall, 1e-9),
        "unstable_episodes": int(sum(r["unstable"] for r in mine)),
        "random_episodes": len(rnd),
        "random_unstable_episodes": int(sum(r["unstable"] for r in rnd)),
        "mujoco_warnings": int(sum(r["mujoco_warnings"] for r in mine)),
        "mean_dynamic_particles": float(np.mean([r["n_dynamic_particles"] for r in mine])),
    }


def check_sim(terrains: list[str], episodes: int, random_episodes: int, workers: int,
              json_path: str | None, compare_with: str | None = None) -> dict:
    before = report_from_log(compare_with) if compare_with else None  # a bad path fails before any episode
    tasks = []
    for t in terrains:
        tasks += [(t, "vertical_downward", 1000 + s, False) for s in range(episodes)]
        tasks += [(t, "scripted", 2000 + s, False) for s in range(episodes)]
        tasks += [(t, "actions", 3000 + s, True) for s in range(min(episodes, 5))]
    per = int(np.ceil(random_episodes / len(terrains)))
    # Seed-major, so a run stopped part-way has tested every terrain about equally.
    tasks += [(t, "random", 4000 + s, False) for s in range(per) for t in terrains]
    rows = _run_resumable(tasks, workers, json_path)
    report: dict = {"terrains": {}, "versions": versions(),
                    "config": {"episodes": episodes, "random_episodes": per * len(terrains),
                               "env": PenetrationConfig().to_dict()}}
    for t in terrains:
        report["terrains"][t] = terrain_row([r for r in rows if r["terrain"] == t])
        report["terrains"][t]["median_particle_size_m"] = get_terrain(t).mean_size_m
    report["unstable_reasons"] = sorted({r["unstable_reason"] for r in rows if r["unstable"]})
    report["targets"] = targets(report)
    if before is not None:
        report["compare"] = {"before": str(compare_with), "rows": compare(before, report["terrains"])}
    if json_path:
        write_json_atomic(json_path, report)
    return report


# The phenomena compared before and after a physics change (check-sim --compare): the
# report's key, its interval's key (None: quantiles), and how to print one value.
COMPARED = (
    ("plunge jam rate", "vertical_downward_jam_rate", "vertical_downward_jam_rate_ci95", "{:.2f}"),
    ("plunge halt depth (mm, median)", "plunge_halt_depth_m_q05_50_95", None, "mm"),
    ("scripted success rate", "scripted_success_rate", "scripted_success_rate_ci95", "{:.2f}"),
    ("scripted jam rate", "scripted_jam_rate", "scripted_jam_rate_ci95", "{:.2f}"),
    ("scripted steps", "scripted_mean_steps", "scripted_mean_steps_ci95", "{:.0f}"),
    ("scripted return", "scripted_return_mean", "scripted_return_mean_ci95", "{:.1f}"),
    ("scripted peak force (N)", "scripted_mean_max_contact_force_N", "scripted_mean_max_contact_force_N_ci95",
     "{:.1f}"),
)


def report_from_log(json_path: str | Path) -> dict[str, dict]:
    """Per-terrain rows rebuilt from a check-sim report's episode log (`<json>.episodes.jsonl`),
    so a report written before a field existed can still be compared on it. A task logged
    more than once (a resumed run under changed physics) counts with its last row, the one
    that report was written from."""
    log = Path(str(json_path) + ".episodes.jsonl")
    if not log.exists():
        raise FileNotFoundError(f"{log} not found: --compare takes a check-sim --json report whose "
                                "episode log (<report>.episodes.jsonl) lies beside it.")
    rows = list(read_log(log).values())
    out = {}
    for t in sorted({r["terrain"] for r in rows}):
        out[t] = terrain_row([r for r in rows if r["terrain"] == t])
    return out


def _value_text(row: dict, key: str, ci_key: str | None, fmt: str) -> str:
    v = row.get(key)
    if v is None:
        return "-"
    if fmt == "mm":  # quantiles: the median, and the 5th-95th percentile range
        return f"{1000 * v[1]:.0f} ({1000 * v[0]:.0f}-{1000 * v[2]:.0f})"
    ci = row.get(ci_key) if ci_key else None
    return fmt.format(v) + ("" if ci is None else f" [{fmt.format(ci[0])}, {fmt.format(ci[1])}]")


def compare(before: dict[str, dict], after: dict[str, dict]) -> list[dict]:
    """One row per terrain and phenomenon with its value and 95% interval before and after;
    `separated` says whether the two intervals are disjoint (None: no intervals)."""
    out = []
    for t in after:
        if t not in before:
            continue
        for name, key, ci_key, fmt in COMPARED:
            b, a = before[t].get(ci_key) if ci_key else None, after[t].get(ci_key) if ci_key else None
            separated = None if (b is None or a is None) else bool(b[1] < a[0] or a[1] < b[0])
            out.append({"terrain": t, "phenomenon": name, "before": _value_text(before[t], key, ci_key, fmt),
                        "after": _value_text(after[t], key, ci_key, fmt), "separated": separated})
    return out


# The acceptance targets for the testbed (docs/physics.md, 'check-sim').
PLUNGE_JAM_RATE = 0.8  # a straight plunge jams in >= 80% of episodes ...
PLUNGE_TERRAINS_OF_FIVE = 4  # ... on >= 4 of the 5 rigid-object terrains
# The demonstrator a dataset is built from must be safe and must succeed: a demonstrator
# that fails half the time is a terrain or demonstrator problem, not sub-optimality.
SCRIPTED_MAX_JAM_RATE = 0.1
SCRIPTED_MIN_SUCCESS_RATE = 0.8
SCRIPTED_STEPS = (40.0, 120.0)
SCRIPTED_MIN_RELATIVE_SPREAD = 0.15  # return std / |return mean|
MIN_RANDOM_EPISODES = 1000
FLOOR_CLEARANCE_SIZES = 1.0  # dynamic material under the target plane, in median particle lengths


def targets(report: dict) -> list[dict]:
    """Each acceptance target with what this run measured and whether it is met.

    A target whose terrains were not all run is judged on those that were (the
    plunge count scales: 4 of 5 rigid terrains becomes n - 1 of n).
    """
    rows = report["terrains"]
    rigid = [t for t in rows if get_terrain(t).model == "particles"]
    training = [t for t in rows if not get_terrain(t).held_out]
    out = []

    def add(name: str, measured: str, met: bool | None) -> None:
        out.append({"target": name, "measured": measured, "met": met})

    if rigid:
        need = PLUNGE_TERRAINS_OF_FIVE if len(rigid) >= 5 else max(1, len(rigid) - 1)
        jammy = [t for t in rigid if rows[t]["vertical_downward_jam_rate"] >= PLUNGE_JAM_RATE]
        rates = ", ".join(f"{t} {rows[t]['vertical_downward_jam_rate']:.2f}" for t in rigid)
        add(f"vertical plunge jams >= {PLUNGE_JAM_RATE:.0%} on >= {need} of {len(rigid)} rigid terrains",
            f"{len(jammy)} of {len(rigid)} ({rates})", len(jammy) >= need)
    for t in training:
        r = rows[t]
        fails = []
        if r["scripted_jam_rate"] > SCRIPTED_MAX_JAM_RATE:
            fails.append(f"jam rate {r['scripted_jam_rate']:.2f}")
        if r["scripted_success_rate"] < SCRIPTED_MIN_SUCCESS_RATE:
            fails.append(f"success {r['scripted_success_rate']:.2f}")
        if not SCRIPTED_STEPS[0] <= r["scripted_mean_steps"] <= SCRIPTED_STEPS[1]:
            fails.append(f"mean steps {r['scripted_mean_steps']:.0f}{_ci_text(r.get('scripted_mean_steps_ci95'), 0)}")
        if r["scripted_return_std_over_abs_mean"] < SCRIPTED_MIN_RELATIVE_SPREAD:
            fails.append(f"return spread {r['scripted_return_std_over_abs_mean']:.2f}")
        measured = (f"jam {r['scripted_jam_rate']:.2f}, success {r['scripted_success_rate']:.2f}, "
                    f"steps {r['scripted_mean_steps']:.0f}, spread {r['scripted_return_std_over_abs_mean']:.2f}")
        add(f"{t}: scripted safe but sub-optimal (jam <= {SCRIPTED_MAX_JAM_RATE}, success >= "
            f"{SCRIPTED_MIN_SUCCESS_RATE}, steps {SCRIPTED_STEPS[0]:.0f}-{SCRIPTED_STEPS[1]:.0f}, "
            f"spread >= {SCRIPTED_MIN_RELATIVE_SPREAD})",
            measured + ("" if not fails else " (misses: " + "; ".join(fails) + ")"), not fails)
    for t in rigid:
        r = rows[t]
        q = r.get("target_floor_distance_m_q05_50_95")
        need = FLOOR_CLEARANCE_SIZES * r["median_particle_size_m"]
        add(f"{t}: >= {FLOOR_CLEARANCE_SIZES:g} median particle ({need * 1000:.0f} mm) of bed under the target "
            "plane in 95% of plunges",
            "not measured" if q is None else f"5th percentile {q[0] * 1000:.0f} mm, median {q[1] * 1000:.0f} mm",
            None if q is None else q[0] >= need)
    if "fragmented_rocks" in rows and len(rows) > 1:
        ret = {t: r["scripted_return_mean"] for t, r in rows.items()}
        lowest = min(ret, key=ret.get)
        add("fragmented rocks are the hardest terrain for the scripted demonstrator (lowest mean return)",
            ", ".join(f"{t} {v:.1f}" for t, v in sorted(ret.items(), key=lambda kv: kv[1])),
            lowest == "fragmented_rocks")
        force = {t: r["mean_max_contact_force_N"] for t, r in rows.items()}
        first, second = sorted(force, key=force.get, reverse=True)[:2]
        ci = {t: rows[t].get("mean_max_contact_force_N_ci95") for t in (first, second)}
        # Met is the criterion (the highest mean); the text says whether the
        # intervals separate the first two, i.e. whether the ranking is more than noise.
        separated = None not in ci.values() and ci[first][0] > ci[second][1]
        add("fragmented rocks have the highest mean max contact force",
            f"highest {first} {force[first]:.1f} N{_ci_text(ci[first], 1)}, next {second} "
            f"{force[second]:.1f} N{_ci_text(ci[second], 1)}; the intervals "
            f"{'separate them' if separated else 'overlap'}", first == "fragmented_rocks")
    spread = {t: r["fixed_sequence_final_depth_std_m"] for t, r in rows.items()}
    add("one fixed action sequence gives different outcomes on different beds",
        ", ".join(f"{t} depth std {v * 1000:.2f} mm" for t, v in spread.items()),
        all(v > 0 for v in spread.values()))
    n_random = sum(r["random_episodes"] for r in rows.values())
    unstable = sum(r["unstable_episodes"] for r in rows.values())
    warnings = sum(r["mujoco_warnings"] for r in rows.values())
    add(f"0 unstable episodes over >= {MIN_RANDOM_EPISODES} random-action episodes",
        f"{unstable} unstable of all episodes, {n_random} random-action episodes, {warnings} MuJoCo warnings",
        (unstable == 0) if n_random >= MIN_RANDOM_EPISODES else None)
    return out
