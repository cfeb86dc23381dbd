"""One function per command of the CLI that runs the pipeline's parts (collect, train, fine-tune,
evaluate, reproduce), and the tables those commands print. The CLI parses, calls one of these
and prints what it returns; a study calls them the same way.
"""

from __future__ import annotations

import errno
import json
import os
import time
from pathlib import Path

from ..data.episodes import DEMO_SOURCES
from ..runtime import arguments
from ..runtime.files import require_path, write_json_atomic
from ..runtime.parallel import default_workers
from ..runtime.provenance import CPUShare, versions
from ..runtime.seeds import ONLINE_SEEDS_PER_TRAINING_SEED
from ..runtime.tables import text_table
from ..terrains.select import one_terrain, select_terrains


def set_torch_threads() -> None:
    """Training in this process runs alone (simulation workers are idle then): up to two threads
    (a 256-wide update gains little from more), within the CPUs this process may use
    ($EXCAVRL_TORCH_THREADS overrides)."""
    import torch

    from ..runtime.executor import usable_cpus

    torch.set_num_threads(int(os.environ.get("EXCAVRL_TORCH_THREADS", min(2, usable_cpus()))))


def data_folder(data_dir: str | None, must_exist: bool = False):
    """The data folder --data-dir names (None: the default); `must_exist` for commands that only read it."""
    from ..data.store import as_data_dir

    dd = as_data_dir(data_dir)
    if must_exist:
        require_path(dd.root, "--data-dir" if data_dir is not None else "The data folder",
                     "Collect demonstrations into it first (`excavrl collect --data-dir DIR`), or give the "
                     "folder that holds the datasets with --data-dir.")
    return dd


def demonstrations(terrain: str, data_dir: str | None) -> list:
    """The scripted and teleop demonstrations of the terrains --terrain names, from the data folder."""
    from ..data.store import staged_episodes

    names = select_terrains(terrain)
    dd = data_folder(data_dir, must_exist=True)
    eps = [ep for t in names for s in DEMO_SOURCES for ep in staged_episodes(dd, t, s)]
    if not eps:
        raise ValueError(f"No {' or '.join(DEMO_SOURCES)} episodes of {', '.join(names)} in {dd.root}; "
                         f"run `excavrl collect --terrain {terrain} --data-dir {dd.root}` first.")
    return eps


def collect_demonstrations(terrain: str, sources: tuple[str, ...], episodes: int, paper: bool, seed: int,
                           data_dir: str | None, workers: int, json_path: str | None) -> dict:
    """`excavrl collect`: the datasets asked for (`paper`: the paper's), resumable; the report
    (with `wall_time_s`) is written to `json_path` with throughput and versions."""
    from ..data.collect import CollectionRequest, collect, paper_requests

    arguments.count(episodes, "--episodes", low=0)
    arguments.workers(workers)
    arguments.output_file(json_path, "--json")
    requests = (paper_requests(seed) if paper else
                [CollectionRequest(t, s, episodes, seed) for t in select_terrains(terrain) for s in sources])
    t0, share = time.perf_counter(), CPUShare()
    report = collect(requests, data_folder(data_dir), workers or None)
    wall = time.perf_counter() - t0
    if json_path:
        transitions = report["collected_transitions"]
        write_json_atomic(json_path, {**report, "wall_time_s": wall, "transitions_total": transitions,
                                      "transitions_per_s": transitions / max(wall, 1e-9), "cpu_share": share.result(),
                                      "requests": [r.__dict__ for r in requests], "versions": versions()})
    return {**report, "wall_time_s": wall}


def collect_table(report: dict):
    cols = ["episodes", "success_rate", "jam_rate", "return_mean", "return_std", "length_mean"]
    return text_table(f"collected {report['collected']} new episodes in {report['wall_time_s']:.0f} s",
                      ["dataset", *[c.replace("_", " ") for c in cols]],
                      [(name, *[f"{row.get(c, 0):.3g}" for c in cols]) for name, row in report["stats"].items()])


def train_encoders_run(terrain: str, steps: int, out: str, data_dir: str | None,
                       checkpoint_every: int | None = None) -> None:
    """`excavrl train-encoders`: the two LSTM VAEs on the demonstrations of `terrain`, then frozen
    (`checkpoint_every` steps between checkpoints; None: the config's default)."""
    from ..learning import EncoderConfig, train_encoders

    arguments.count(steps, "--steps", high=arguments.MAX_UPDATES)
    cadence = _cadence(checkpoint_every)
    arguments.output_folder(out, "--out")
    set_torch_threads()
    train_encoders(demonstrations(terrain, data_dir), out, EncoderConfig(steps=steps, **cadence), progress=True)


def _cadence(checkpoint_every: int | None) -> dict:
    if checkpoint_every is None:
        return {}
    return {"checkpoint_every": arguments.count(checkpoint_every, "--checkpoint-every", low=0,
                                                high=arguments.MAX_UPDATES)}


def train_policy(algo: str, terrain: str, steps: int, seed: int, encoders: str, out: str,
                 data_dir: str | None, checkpoint_every: int | None = None) -> None:
    """`excavrl train`: IQL or BC on the demonstrations of the terrains `terrain` names
    (`checkpoint_every` updates between checkpoints; None: the config's default)."""
    from ..learning import BCConfig, IQLConfig, load_encoders, train_bc, train_iql

    arguments.count(steps, "--steps", high=arguments.MAX_UPDATES)
    arguments.seed(seed)
    cadence = _cadence(checkpoint_every)
    arguments.output_folder(out, "--out")
    set_torch_threads()
    eps = demonstrations(terrain, data_dir)
    enc = load_encoders(require_path(encoders, "--encoders", "Train them first (`excavrl train-encoders --out RUN`) "
                                                             "and give RUN or RUN/encoders."))
    if algo == "iql":
        train_iql(eps, out, IQLConfig(steps=steps, seed=seed, **cadence), encoders=enc, progress=True)
    else:
        train_bc(eps, out, BCConfig(steps=steps, seed=seed, **cadence), encoders=enc, progress=True)


def finetune_policy(policy: str, out: str, terrain: str, rounds: int, demos: int, seed: int,
                    data_dir: str | None) -> None:
    """`excavrl finetune`: online IQL from `policy` on `terrain` (`demos` fresh scripted episodes
    give its z_demo on a terrain the policy lacks)."""
    from ..data.collect import CollectionRequest, collect
    from ..data.store import staged_episodes
    from ..learning import FinetuneConfig, finetune, load_agent
    from .jobs import online_collector

    require_path(policy, "--policy", "Give an IQL run or checkpoint folder (from `excavrl train --algo iql`).")
    one_terrain(terrain)
    # One online episode per round, seeded from a range of ONLINE_SEEDS_PER_TRAINING_SEED (runtime.seeds).
    arguments.count(rounds, "--rounds", high=ONLINE_SEEDS_PER_TRAINING_SEED)
    arguments.count(demos, "--demos")
    arguments.seed(seed)
    arguments.output_folder(out, "--out")
    agent, enc, meta = load_agent(policy)
    known = set(meta.get("z_demo_by_terrain") or {})
    dd = data_folder(data_dir)
    offline = [ep for t in sorted(known) for s in DEMO_SOURCES for ep in staged_episodes(dd, t, s)]
    if terrain not in known:
        collect([CollectionRequest(terrain, "scripted", demos)], dd)
        offline += staged_episodes(dd, terrain, "scripted")[:demos]
    set_torch_threads()
    finetune(agent, online_collector(terrain, seed), offline, terrain, out, FinetuneConfig(rounds=rounds, seed=seed),
             encoders=enc, progress=True)


def evaluate_policy(policy: str, terrain: str, episodes: int, workers: int, data_dir: str | None,
                    json_path: str | None) -> dict:
    """`excavrl evaluate`: `policy` (a checkpoint or run folder, or a baseline) on the evaluation
    seeds of `terrain`; returns the cell statistics, and writes the trials to `json_path`."""
    from ..report.stats import cell_stats
    from .evaluate import eval_seeds, evaluate
    from .policies import policy_spec

    one_terrain(terrain)
    arguments.count(episodes, "--episodes")
    arguments.workers(workers)
    arguments.output_file(json_path, "--json")
    spec = policy_spec(policy, terrain, data_dir)
    trials = evaluate(terrain, spec, eval_seeds(episodes), workers or default_workers())
    stats = cell_stats(trials)
    if json_path:
        write_json_atomic(json_path, {"policy": policy, "terrain": terrain, "trials": trials, "stats": stats,
                                      "versions": versions()})
    return stats


def episode_summary(terrain: str, policy: str, seed: int) -> dict:
    """`excavrl episode`: one episode of `policy` on `terrain`, its summary without the depth trace."""
    import gymnasium as gym

    import excavrl  # noqa: F401  (registers the env)

    from ..policies.baselines import make_policy
    from ..policies.rollout import run_episode

    one_terrain(terrain)
    arguments.seed(seed)
    pol = make_policy(policy)
    result = run_episode(gym.make("excavrl/Penetration-v0", terrain=terrain), pol, seed).to_dict()
    result.pop("depth_trace_m")
    return result


def reproduce_config(preset: str, config: str | None, overrides, out: str | None, workers: int):
    """`excavrl reproduce`'s config (a shipped preset, or a TOML file, with KEY=VALUE overrides)
    and run folder (default runs/<preset>), checked before anything runs: (config, out)."""
    from .config import load_config, preset_path

    cfg = load_config(config or preset_path(preset), overrides or ())
    arguments.workers(workers)
    return cfg, str(arguments.output_folder(out or Path("runs") / cfg.preset, "--out"))


def reproduce(cfg, out: str, workers: int, reuse_other_code: bool, log) -> list:
    """`excavrl reproduce`: the run of `cfg` in `out` (resumes); its claims table and wall time."""
    from .reproduce import Pipeline

    set_torch_threads()
    try:
        pipe = Pipeline(cfg, Path(out), workers or default_workers(), log=log, reuse_other_code=reuse_other_code)
        report = pipe.run()
        return [claims_table(report, cfg.preset),
                f"wall time {pipe.wall.get('total', 0):.0f} s; report: {Path(out) / 'report.html'}"]
    except OSError as exc:
        if exc.errno == errno.ENOSPC:
            raise OSError(f"{exc}. The disk holding {out} is full: free some space, then run the same command "
                          "again; the finished stages and jobs are kept, and nothing half-written is read "
                          "back.") from exc
        raise


def claims_table(report: dict, preset: str):
    return text_table(f"claims ({preset} preset)", ("claim", "measured", "verdict"),
                      [(c["claim"], c["measured"], c["verdict"]) for c in report["claims"]])


def _run_folder(out: str) -> None:
    require_path(out, "--out", "Give the folder of a run started by `excavrl reproduce` (--out, default "
                               "runs/<preset>).")


def evaluation_summary(out: str) -> list:
    """`reproduce --summarize`: the evaluation so far as a table, written to <out>/evaluation_summary.json too."""
    from .reproduce import summarize_evaluation

    _run_folder(out)
    summary = summarize_evaluation(out)
    rows = []
    for terrain, row in summary["cells"].items():
        for method, st in row.items():
            dur = "-" if st["duration_mean_s"] is None else f"{st['duration_mean_s']:.1f}"
            rows.append((terrain, method, str(st["n"]), f"{st['return_mean']:.1f} +- {st['return_std']:.1f}",
                         f"{st['success_rate']:.2f}", str(st["n_jammed"]), dur))
    table = text_table(f"{out}: {summary['trials']} of {summary['trials_expected']} trials evaluated "
                       f"({summary['preset']} preset)",
                       ("terrain", "method", "n", "return mean +- std", "success", "jams", "duration (s)"), rows)
    path = write_json_atomic(Path(out) / "evaluation_summary.json", summary)
    return [table, f"wrote {path}"]


def wall_time_plan(out: str, workers: int) -> list:
    """`reproduce --plan`: the predicted wall times as a table and notes, written to <out>/plan.json too."""
    from .plan import DEFAULT_WORKERS, plan_run

    _run_folder(out)
    counts = tuple(sorted(set(DEFAULT_WORKERS) | ({workers} if workers > 0 else set())))
    cores, contended = plan_run(out, counts, "cpu"), plan_run(out, counts, "wall")

    def minutes(seconds: float) -> str:
        return f"{seconds / 60:.1f}"

    rows = []
    for name, st in cores["stages"].items():
        measured = minutes(st["measured_s"]) + (f" ({st['measured_workers']})" if st["measured_workers"] else "")
        rows.append((name + (" (resumed)" if st["resumed"] else ""), str(st["tasks"]), measured,
                     *[minutes(st["predicted_s"][str(n)]) for n in counts], minutes(st["floor_s"])))
    rows.append(("total", "", minutes(cores["measured_total_s"]),
                 *[minutes(cores["predicted_total_s"][str(n)]) for n in counts], minutes(cores["floor_total_s"])))
    rows.append(("as measured", "", "", *[minutes(contended["predicted_total_s"][str(n)]) for n in counts],
                 minutes(contended["floor_total_s"])))
    lines = [text_table(f"{out}: wall time in minutes, measured and predicted on N workers (a core each)",
                        ("stage", "tasks", "measured", *[f"N={n}" for n in counts], "floor"), rows,
                        justify="right", no_wrap_first=True),
             "measured: the run's own time (its workers); floor: N unbounded; 'as measured': tasks as slow as "
             "the run's instead of a core each. Per stage: <out>/plan.json."]
    ratio = cores["task_wall_over_cpu"]
    if ratio is not None and ratio > 1.15:
        lines.append(f"[yellow]note:[/yellow] the run's tasks took {ratio:.2f}x their CPU time (a busy machine): "
                     "its measured times are longer than a core each would give.")
    if cores["resumed_stages"]:
        lines.append(f"[yellow]note:[/yellow] {', '.join(cores['resumed_stages'])} resumed earlier work that "
                     "their records do not time: the plan undercounts them.")
    path = write_json_atomic(Path(out) / "plan.json", {"cores": cores, "as_measured": contended})
    return [*lines, f"wrote {path}"]


def summary_json(report: dict) -> str:
    """A report's scalars as JSON (what `excavrl evaluate` prints)."""
    return json.dumps({k: v for k, v in report.items() if not isinstance(v, list)}, default=str)


def list_terrains(spec: str | None) -> list:
    """`excavrl terrains`: the terrain table, with the user terrains of `spec` (validated) in it."""
    from ..terrains.select import terrain_table
    from .config import register_terrain_file

    lines = []
    if spec is not None:
        names = register_terrain_file(spec)
        lines.append(f"{spec}: {len(names)} valid terrain(s): {', '.join(names)}")
    return [*lines, terrain_table()]


def render(terrain: str, policy: str, out: str, seed: int, steps: int, frames: int) -> str:
    """`excavrl render`: one penetration as a .png filmstrip, an .mp4 or a folder of PNGs."""
    from ..policies.render import render_episode

    one_terrain(terrain)
    arguments.seed(seed)
    arguments.count(steps, "--steps", low=0)
    arguments.count(frames, "--frames", high=1000)  # a filmstrip of more frames is no longer a picture
    if Path(out).suffix.lower() in (".png", ".mp4"):
        arguments.output_file(out, "--out")
    else:
        arguments.output_folder(out, "--out")
    r = render_episode(terrain, policy, out, seed, max_steps=steps or None, n_strip=frames)
    return (f"wrote {r['out']} ({r['frames']} frames; success={r['success']} jammed={r['jammed']} "
            f"steps={r['steps']})")


def teleop(terrain: str, episodes: int, data_dir: str | None) -> str:
    """`excavrl teleop`: drive `episodes` episodes in the MuJoCo viewer, staged as teleop demos."""
    from ..data.teleop import run_teleop

    one_terrain(terrain)
    arguments.count(episodes, "--episodes")
    paths = run_teleop(terrain, episodes, data_folder(data_dir))
    return (f"saved {len(paths)} episodes; build the datasets with `excavrl collect --terrain {terrain} "
            "--source teleop --episodes 0`")


def import_robot_logs(paths: list[str], terrain: str, clip_params: bool, data_dir: str | None) -> list:
    """`excavrl import`: robot logs into the datasets (every log validated before anything is written)."""
    from ..data.importer import import_logs

    one_terrain(terrain)
    if not paths:
        raise ValueError("Give one or more CSV or NPZ robot logs (docs/data.md).")
    for path in paths:
        require_path(path, "LOG", "Give the CSV or NPZ files of the robot's logs (docs/data.md).")
    result = import_logs(paths, terrain, data_folder(data_dir), clip_params=clip_params)
    return [*[f"[yellow]warning:[/yellow] {w}" for w in result.warnings],
            f"imported {len(result.episodes)} episodes from {len(result.files)} files; "
            f"datasets: {', '.join(result.datasets)}"]


def data_summary(data_dir: str | None, out: str | None, progress=None):
    """`excavrl data summary`: per-dataset statistics (summary.json) and plots, as a table."""
    from ..data.summary import summarize, summary_table

    dd = data_folder(data_dir, must_exist=True)
    folder = arguments.output_folder(out if out else Path(dd.root) / "summary", "--out")
    return summary_table(summarize(dd, folder, progress=progress))
