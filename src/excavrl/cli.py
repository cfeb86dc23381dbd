"""The `excavrl` command line."""

from __future__ import annotations

import errno
import json
import os
from contextlib import contextmanager
from enum import Enum
from pathlib import Path

# Headless rendering by default (MuJoCo reads this when it is first imported).
os.environ.setdefault("MUJOCO_GL", "egl")
from typing import Annotated

import typer
from rich.console import Console
from rich.markup import escape
from rich.table import Table

from .data.episodes import DEMO_SOURCES
from .pipeline.config import preset_names
from .policies.baselines import POLICIES
from .runtime.executor import EXECUTORS


def _choices(name: str, values) -> type[Enum]:
    """A str Enum of `values` (typer validates an Enum option and lists its values in --help)."""
    return Enum(name, {v: v for v in values}, type=str)


PolicyName = _choices("PolicyName", POLICIES)
Source = _choices("Source", (*DEMO_SOURCES, "both"))
Algo = _choices("Algo", ("iql", "bc"))
Preset = _choices("Preset", preset_names())
CollectPreset = _choices("CollectPreset", ("paper",))
ExecutorKind = _choices("ExecutorKind", EXECUTORS)

app = typer.Typer(help="excavrl: bucket penetration into terrains of rigid objects.",
                  no_args_is_help=True, add_completion=True)
bench_app = typer.Typer(help="Speed benchmarks (print a table, write JSON).", no_args_is_help=True)
app.add_typer(bench_app, name="bench")
console = Console()


TERRAINS_HELP = ("Terrain ids (comma list), 'training' (the training terrains) or 'all' (every terrain "
                 "`excavrl terrains` lists).")
TERRAIN_HELP = "Terrain id (`excavrl terrains` lists them)."
DATA_DIR_HELP = "Data folder (default: $EXCAVRL_DATA_DIR, else the user data folder)."


def _terrain_list(terrain: str) -> list[str]:
    """The terrains a --terrain value names: ids, 'training' or 'all' (the same in every command)."""
    from .terrains import TRAINING_TERRAINS, get_terrain, terrain_names

    if terrain == "all":
        return list(terrain_names())
    if terrain == "training":
        return list(TRAINING_TERRAINS)
    names = [t.strip() for t in terrain.split(",") if t.strip()]
    if not names:
        raise ValueError(f"--terrain {terrain!r} names no terrain; give ids, 'training' or 'all'.")
    for n in names:
        get_terrain(n)
    return names


def _one_terrain(terrain: str) -> str:
    """A --terrain value that must name exactly one terrain."""
    from .terrains import get_terrain

    if "," in terrain or terrain in ("all", "training"):
        raise ValueError(f"--terrain {terrain!r}: this command runs on one terrain; give one id "
                         "(`excavrl terrains` lists them).")
    get_terrain(terrain)
    return terrain


def _existing(path: str | Path, option: str, fix: str) -> Path:
    """`path` if it exists; else end the command with an error naming the option, the path and the fix."""
    p = Path(path).expanduser()
    if not p.exists():
        _fail(FileNotFoundError(f"{option} {p}: no such file or folder. {fix}"))
    return p


def _write_report(json_path: str | None, report: dict) -> None:
    """Write a command's JSON report with the versions that produced it (when --json was given)."""
    from .runtime.files import write_json_atomic
    from .runtime.provenance import versions

    if json_path:
        write_json_atomic(json_path, {**report, "versions": versions()})
        console.print(f"wrote {json_path}")


def _fail(exc: Exception) -> None:
    console.print(f"[red]error:[/red] {escape(str(exc))}")  # a message's [brackets] are not markup
    raise typer.Exit(2)


WORKERS_HELP = "Tasks at once (default: the CPUs this process may use; with --executor ray, the cluster's CPUs)."
ExecutorOption = Annotated[ExecutorKind | None, typer.Option(
    "--executor", help="Where the tasks run: local (worker processes here) | ray (a Ray cluster; needs "
                       "excavrl\\[ray]). Default: $EXCAVRL_EXECUTOR, else local.")]
AddressOption = Annotated[str | None, typer.Option(
    "--address", help="With --executor ray: the cluster's head, HOST:PORT, or 'auto' (this node's cluster). "
                      "Default: $RAY_ADDRESS, else a new cluster on the local machine.")]


@contextmanager
def _executor(kind: ExecutorKind | None, address: str | None):
    """Run the block's tasks on the executor asked for; a worker's death ends the command with its message."""
    from .runtime.executor import ExecutorError, WorkerDied, make_executor, use_executor

    try:
        ex = make_executor(None if kind is None else kind.value, address)
    except ExecutorError as exc:
        _fail(exc)
    try:
        with use_executor(ex, close=True):
            yield ex
    except WorkerDied as exc:
        _fail(exc)


@app.command()
def terrains(
    spec: Annotated[str | None, typer.Option(
        help="A TOML file with [terrains.<id>] tables (the fields of TerrainSpec, as in a reproduce "
             "--config): validate them and list them with the built-in terrains.")] = None,
) -> None:
    """List the terrain specs."""
    from .terrains import get_terrain, terrain_names

    if spec is not None:
        import tomllib

        from .pipeline.config import register_user_terrains

        path = Path(spec)
        try:
            tables = tomllib.loads(path.read_text()).get("terrains", {})
            if not tables:
                raise ValueError(f"{path} has no [terrains.<id>] table: write one per terrain, with the fields "
                                 "of TerrainSpec (docs/physics.md, 'Terrains').")
            names = register_user_terrains(tables)
        except FileNotFoundError:
            _fail(FileNotFoundError(f"{path}: no such terrain file."))
        except (ValueError, TypeError, tomllib.TOMLDecodeError) as exc:
            _fail(ValueError(f"{path}: {exc}"))
        console.print(f"{path}: {len(names)} valid terrain(s): {', '.join(names)}")

    table = Table(title="excavrl terrains")
    table.add_column("id", no_wrap=True)
    for col in ("model", "shape", "sim size (mm)", "real size (mm)", "density kg/m^3",
                "friction", "held out", "description"):
        table.add_column(col)
    for name in terrain_names():
        s = get_terrain(name)
        size = ("-" if s.model == "rft" else
                f"{1e3 * s.size_range_m[0]:.0f}-{1e3 * s.size_range_m[1]:.0f}")
        real = f"{1e3 * s.physical_size_range_m[0]:.2g}-{1e3 * s.physical_size_range_m[1]:.2g}"
        dens = "-" if s.model == "rft" else f"{s.density_kg_m3:.0f}"
        fric = f"RFT zeta={s.rft_scale}" if s.model == "rft" else f"{s.friction}"
        table.add_row(name, s.model, s.shape or "-", size, real, dens, fric,
                      "yes" if s.held_out else "", s.description)
    console.print(table)


@app.command("check-sim")
def check_sim_cmd(
    episodes: Annotated[int, typer.Option(help="Episodes per policy per terrain.")] = 20,
    random_episodes: Annotated[int, typer.Option(help="Random-action episodes in total.")] = 200,
    terrain: Annotated[str, typer.Option(help=TERRAINS_HELP)] = "all",
    workers: Annotated[int, typer.Option(help=WORKERS_HELP)] = 0,
    executor: ExecutorOption = None,
    address: AddressOption = None,
    json_path: Annotated[str | None, typer.Option("--json", help="Write the report here.")] = None,
    compare: Annotated[str | None, typer.Option(
        help="An earlier check-sim --json report (its episode log beside it): print each phenomenon "
             "before and after, with 95% intervals.")] = None,
) -> None:
    """Measure the testbed's phenomena and stability per terrain."""
    from .checks.check_sim import check_sim
    from .runtime.parallel import default_workers

    if episodes < 1 or random_episodes < 0:
        _fail(ValueError("--episodes must be >= 1 and --random-episodes >= 0."))
    try:
        names = _terrain_list(terrain)
    except ValueError as exc:
        _fail(exc)
    with _executor(executor, address):
        try:
            report = check_sim(names, episodes, random_episodes, workers or default_workers(), json_path, compare)
        except FileNotFoundError as exc:
            _fail(exc)
    table = Table(title=f"check-sim ({episodes} episodes per policy)")
    cols = ["vertical_downward_jam_rate", "scripted_success_rate", "scripted_jam_rate",
            "scripted_mean_steps", "scripted_return_mean", "scripted_return_std",
            "mean_max_contact_force_N", "realtime_factor", "unstable_episodes"]
    table.add_column("terrain")
    for c in cols:
        table.add_column(c.replace("_", " "))
    for t, row in report["terrains"].items():
        table.add_row(t, *[f"{row[c]:.3g}" if isinstance(row[c], float) else str(row[c])
                           for c in cols])
    console.print(table)
    halts = Table(title="where the plunge halts (mm; 5th / 50th / 95th percentile)")
    for c in ("terrain", "halt depth", "teeth to the rigid bottom at the halt", "bed under the target plane",
              "median particle"):
        halts.add_column(c)

    def _mm(q):
        return "-" if q is None else " / ".join(f"{1000 * v:.0f}" for v in q)

    for t, row in report["terrains"].items():
        halts.add_row(t, _mm(row["plunge_halt_depth_m_q05_50_95"]), _mm(row["plunge_halt_floor_distance_m_q05_50_95"]),
                      _mm(row["target_floor_distance_m_q05_50_95"]), f"{1000 * row['median_particle_size_m']:.0f}")
    console.print(halts)
    verdicts = Table(title="the testbed's acceptance targets")
    for c in ("target", "measured", "met"):
        verdicts.add_column(c)
    for row in report["targets"]:
        met = {True: "yes", False: "no", None: "not measured"}[row["met"]]
        verdicts.add_row(escape(row["target"]), escape(row["measured"]), met)
    console.print(verdicts)
    if "compare" in report:
        side = Table(title=f"before ({escape(report['compare']['before'])}) and after, 95% intervals")
        for c in ("terrain", "phenomenon", "before", "after", "intervals"):
            side.add_column(c)
        for row in report["compare"]["rows"]:
            gap = {True: "disjoint", False: "overlap", None: "-"}[row["separated"]]
            side.add_row(row["terrain"], row["phenomenon"], row["before"], row["after"], gap)
        console.print(side)
    if json_path:
        console.print(f"wrote {json_path}")


@bench_app.command("sim")
def bench_sim_cmd(
    episodes: Annotated[int, typer.Option(help="Scripted episodes per terrain.")] = 3,
    terrain: Annotated[str, typer.Option(help=TERRAINS_HELP)] = "all",
    workers: Annotated[int, typer.Option(help="Terrains measured at once (1: each alone, the cleanest timing).")]
    = 1,
    executor: ExecutorOption = None,
    address: AddressOption = None,
    json_path: Annotated[str | None, typer.Option("--json", help="Write the report here.")] = None,
    compare: Annotated[str | None, typer.Option(
        help="An earlier `bench sim --json` report (same hardware): print its factors beside this run's.")] = None,
    scene: Annotated[list[str] | None, typer.Option(
        help="Override a scene field, FIELD=VALUE (repeatable), e.g. --scene timestep_s=0.001.")] = None,
) -> None:
    """Real-time factor per terrain on one core, time split and peak memory."""
    from .checks.bench_beds import parse_overrides
    from .checks.bench_sim import bench_sim

    if workers < 1:
        _fail(ValueError(f"--workers {workers}: give 1 or more."))
    try:
        names = _terrain_list(terrain)
        overrides = parse_overrides(scene)
        with _executor(executor, address):
            report = bench_sim(names, episodes, json_path, workers, compare=compare, scene_overrides=overrides)
    except ValueError as exc:
        _fail(exc)
    table = Table(title="bench sim (one core)")
    cols = ["realtime_factor", "realtime_factor_cpu", "ms_per_physics_step", "mj_step_share", "collision_share",
            "solver_share", "mean_contacts", "dynamic_particles", "peak_rss_MB"]
    table.add_column("terrain")
    for c in cols:
        table.add_column(c.replace("_", " "))
    for t, row in report["terrains"].items():
        table.add_row(t, *["-" if row[c] is None else f"{row[c]:.3g}" for c in cols])
    console.print(table)
    if "compare" in report:
        cmp = report["compare"]
        ref_cpu = (cmp["reference_hardware"] or {}).get("cpu_model")
        note = ("" if ref_cpu == report["hardware"]["cpu_model"] else
                " (the reference does not name its hardware)" if ref_cpu is None else
                f" (the reference ran on {ref_cpu}: the factors are not comparable)")
        side = Table(title=f"real-time factor per CPU second: {escape(cmp['reference'])} against this run"
                           + escape(note))
        for c in ("terrain", "reference", "this run", "speedup"):
            side.add_column(c)
        for t, row in cmp["terrains"].items():
            side.add_row(t, *["-" if row[k] is None else f"{row[k]:.3g}"
                              for k in ("reference_realtime_factor_cpu", "realtime_factor_cpu", "speedup")])
        console.print(side)
    if json_path:
        console.print(f"wrote {json_path}")


@bench_app.command("beds")
def bench_beds_cmd(
    terrain: Annotated[str, typer.Option(help=TERRAINS_HELP + " The continua among them have no beds: skipped.")]
    = "all",
    scene: Annotated[list[str] | None, typer.Option(
        help="Override a scene field, FIELD=VALUE (repeatable), e.g. --scene timestep_s=0.001.")] = None,
    still_seconds: Annotated[float, typer.Option(help="Seconds the settled bed is left alone.")] = 0.5,
    json_path: Annotated[str | None, typer.Option("--json", help="Write the report here.")] = None,
) -> None:
    """Settling cost per bed, and whether a settled bed stays at rest under the episode physics."""
    from .checks.bench_beds import bench_beds, parse_overrides

    if not still_seconds > 0:
        _fail(ValueError(f"--still-seconds={still_seconds} is invalid: it must be > 0."))
    try:
        report = bench_beds(_terrain_list(terrain), json_path, parse_overrides(scene), still_seconds)
    except ValueError as exc:
        _fail(exc)
    table = Table(title=f"bench beds (still bed: {still_seconds:g} s untouched)")
    for c in ("terrain", "settle CPU s / bed", "particles / bed", "fill mm", "surface std mm",
              "linear speed mm/s q50/99/max", "angular rad/s q50/99/max", "drift mm q50/99/max"):
        table.add_column(c)
    for t, r in report["terrains"].items():
        table.add_row(t, f"{r['settle_cpu_s_per_bed']:.1f}", f"{r['particles_per_bed']:.0f}",
                      f"{1000 * r['fill_height_m']:.0f}", f"{1000 * r['surface_std_m']:.1f}",
                      " / ".join(f"{1000 * v:.1f}" for v in r["linear_speed_m_s_q50_99_max"]),
                      " / ".join(f"{v:.2f}" for v in r["angular_speed_rad_s_q50_99_max"]),
                      " / ".join(f"{1000 * v:.1f}" for v in r["drift_m_q50_99_max"]))
    console.print(table)
    if json_path:
        console.print(f"wrote {json_path}")


@app.command()
def render(
    terrain: Annotated[str, typer.Option(help=TERRAIN_HELP)] = "marble_chips",
    policy: Annotated[PolicyName, typer.Option(help="The policy that drives the bucket.")] = PolicyName.scripted,
    out: Annotated[str, typer.Option(help=".png filmstrip, .mp4 video, or a folder of PNGs.")] = "penetration.png",
    seed: Annotated[int, typer.Option(help="Episode seed.")] = 0,
    steps: Annotated[int, typer.Option(help="Stop after this many agent steps (0: whole episode).")] = 0,
    frames: Annotated[int, typer.Option(help="Frames in a .png filmstrip.")] = 6,
) -> None:
    """Render one penetration."""
    from .policies.render import render_episode

    if steps < 0 or frames < 1:
        _fail(ValueError("--steps must be >= 0 and --frames >= 1."))
    try:
        _one_terrain(terrain)
        result = render_episode(terrain, policy.value, out, seed, max_steps=steps or None, n_strip=frames)
    except (ValueError, RuntimeError) as exc:
        _fail(exc)
    console.print(f"wrote {result['out']} ({result['frames']} frames; "
                  f"success={result['success']} jammed={result['jammed']} "
                  f"steps={result['steps']})")


@app.command()
def episode(
    terrain: Annotated[str, typer.Option(help=TERRAIN_HELP)] = "sand",
    policy: Annotated[PolicyName, typer.Option(help="The policy that drives the bucket.")] = PolicyName.scripted,
    seed: Annotated[int, typer.Option(help="Episode seed.")] = 0,
) -> None:
    """Run one episode and print its summary as JSON (the quickest smoke test)."""
    import gymnasium as gym

    import excavrl  # noqa: F401

    from .policies.baselines import make_policy
    from .policies.rollout import run_episode

    try:
        _one_terrain(terrain)
        pol = make_policy(policy.value)
    except ValueError as exc:
        _fail(exc)
    env = gym.make("excavrl/Penetration-v0", terrain=terrain)
    result = run_episode(env, pol, seed).to_dict()
    result.pop("depth_trace_m")
    console.print_json(json.dumps(result))


def _data_dir(data_dir: str | None, *, must_exist: bool = False):
    """The data folder --data-dir names (None: the default); `must_exist` for commands that only read it."""
    from .data.store import as_data_dir

    dd = as_data_dir(data_dir)
    if must_exist:
        _existing(dd.root, "--data-dir" if data_dir is not None else "The data folder",
                  "Collect demonstrations into it first (`excavrl collect --data-dir DIR`), or give the "
                  "folder that holds the datasets with --data-dir.")
    return dd


@app.command()
def collect(
    terrain: Annotated[str, typer.Option(help=TERRAINS_HELP)] = "training",
    source: Annotated[Source, typer.Option(help="The demonstrator: scripted, teleop (the simulated operator) or both.")]
    = Source.both,
    episodes: Annotated[int, typer.Option(help="Episodes per (terrain, source) dataset.")] = 20,
    preset: Annotated[CollectPreset | None, typer.Option(
        help="paper: the training terrains x (100 scripted + 20 teleop); replaces --terrain, --source, --episodes.")]
    = None,
    workers: Annotated[int, typer.Option(help=WORKERS_HELP)] = 0,
    executor: ExecutorOption = None,
    address: AddressOption = None,
    seed: Annotated[int, typer.Option(help="Base seed (episode i of a dataset uses base + i).")] = 0,
    data_dir: Annotated[str | None, typer.Option(help=DATA_DIR_HELP)] = None,
    json_path: Annotated[str | None, typer.Option("--json", help="Write the collection report here.")] = None,
) -> None:
    """Collect demonstrations into Minari datasets (resumable: rerun to finish)."""
    import time

    from .data.collect import CollectionRequest, paper_requests
    from .data.collect import collect as run_collect
    from .data.store import DataError
    from .runtime.files import write_json_atomic
    from .runtime.provenance import CPUShare, versions

    try:
        if preset is not None:
            requests = paper_requests(seed)
        else:
            names = _terrain_list(terrain)
            sources = DEMO_SOURCES if source is Source.both else (source.value,)
            requests = [CollectionRequest(t, s, episodes, seed) for t in names for s in sources]
        t0, share = time.perf_counter(), CPUShare()
        with _executor(executor, address):
            report = run_collect(requests, _data_dir(data_dir), workers or None)
    except (ValueError, DataError) as exc:
        _fail(exc)
    wall = time.perf_counter() - t0
    table = Table(title=f"collected {report['collected']} new episodes in {wall:.0f} s")
    cols = ["episodes", "success_rate", "jam_rate", "return_mean", "return_std", "length_mean"]
    table.add_column("dataset")
    for c in cols:
        table.add_column(c.replace("_", " "))
    for name, row in report["stats"].items():
        table.add_row(name, *[f"{row.get(c, 0):.3g}" for c in cols])
    console.print(table)
    console.print("datasets: " + ", ".join(report["datasets"]))
    if json_path:
        transitions = sum(r.get("transitions", 0) for r in report["stats"].values())
        write_json_atomic(json_path, {**report, "wall_time_s": wall, "transitions_total": transitions,
                                      "transitions_per_s": transitions / max(wall, 1e-9), "cpu_share": share.result(),
                                      "requests": [r.__dict__ for r in requests], "versions": versions()})
        console.print(f"wrote {json_path}")


@app.command()
def teleop(
    terrain: Annotated[str, typer.Option(help=TERRAIN_HELP)] = "sand",
    episodes: Annotated[int, typer.Option(help="Episodes to drive.")] = 1,
    data_dir: Annotated[str | None, typer.Option(help=DATA_DIR_HELP)] = None,
) -> None:
    """Drive the bucket yourself in the MuJoCo viewer (keys: see `excavrl.data.teleop`)."""
    from .data.store import DataError
    from .data.teleop import __doc__ as keys_doc
    from .data.teleop import run_teleop

    console.print(keys_doc.split("\n\n")[1])
    try:
        _one_terrain(terrain)
        paths = run_teleop(terrain, episodes, _data_dir(data_dir))
    except (ValueError, RuntimeError, DataError) as exc:
        _fail(exc)
    console.print(f"saved {len(paths)} episodes; build the datasets with `excavrl collect --terrain {terrain} "
                  "--source teleop --episodes 0`")


@app.command("import")
def import_cmd(
    paths: Annotated[list[str], typer.Argument(help="CSV or NPZ robot logs (docs/data.md).")],
    terrain: Annotated[str, typer.Option(help="Terrain id the logs were recorded on.")],
    clip_params: Annotated[bool, typer.Option(help="Clip parameters outside Table 1 (warns) instead of failing.")]
    = False,
    data_dir: Annotated[str | None, typer.Option(help=DATA_DIR_HELP)] = None,
) -> None:
    """Import logs of a real robot into the datasets (validated first; nothing written on error)."""
    from .data.importer import import_logs
    from .data.store import DataError

    for path in paths:
        _existing(path, "LOG", "Give the CSV or NPZ files of the robot's logs (docs/data.md).")
    try:
        result = import_logs(paths, _one_terrain(terrain), _data_dir(data_dir), clip_params=clip_params)
    except (ValueError, DataError) as exc:
        _fail(exc)
    for w in result.warnings:
        console.print(f"[yellow]warning:[/yellow] {w}")
    console.print(f"imported {len(result.episodes)} episodes from {len(result.files)} files; "
                  f"datasets: {', '.join(result.datasets)}")


data_app = typer.Typer(help="Inspect datasets and check the data pipeline.", no_args_is_help=True)
app.add_typer(data_app, name="data")


@data_app.command("summary")
def data_summary(
    data_dir: Annotated[str | None, typer.Option(help=DATA_DIR_HELP)] = None,
    out: Annotated[str | None, typer.Option(help="Where summary.json and the plots go (default: <data>/summary).")]
    = None,
) -> None:
    """Per-dataset statistics (JSON) and plots (PNG)."""
    from .data.store import DataError
    from .data.summary import summarize, summary_table

    dd = _data_dir(data_dir, must_exist=True)
    try:
        report = summarize(dd, Path(out) if out else Path(dd.root) / "summary",
                           progress=lambda ds: console.print(f"reading {ds}"))
    except (ValueError, DataError) as exc:
        _fail(exc)
    console.print(summary_table(report))


@data_app.command("check-extraction")
def data_check_extraction(
    terrain: Annotated[str, typer.Option(help=TERRAINS_HELP)] = "sand,wood_blocks",
    episodes: Annotated[int, typer.Option(help="Simulated-operator episodes per terrain.")] = 20,
    workers: Annotated[int, typer.Option(help=WORKERS_HELP)] = 0,
    executor: ExecutorOption = None,
    address: AddressOption = None,
    json_path: Annotated[str | None, typer.Option("--json", help="Write the report here.")] = None,
) -> None:
    """Replay extracted teleoperation actions on the same beds; report the bucket-path error."""
    from .data.collect import check_extraction
    from .runtime.parallel import default_workers

    try:
        names = _terrain_list(terrain)
    except ValueError as exc:
        _fail(exc)
    with _executor(executor, address):
        report = check_extraction(names, episodes, workers or default_workers())
    table = Table(title="extraction replay error (mm)")
    for c in ("terrain", "episodes", "step median", "step p95", "episode max median", "episode max p95"):
        table.add_column(c)
    for name, r in {**report["per_terrain"], "all": report["all"]}.items():
        table.add_row(name, str(r["episodes"]), *[f"{1e3 * r[k]:.2f}" for k in (
            "step_position_error_median_m", "step_position_error_p95_m",
            "episode_max_position_error_median_m", "episode_max_position_error_p95_m")])
    console.print(table)
    _write_report(json_path, report)


@data_app.command("compare-sources")
def data_compare_sources(
    terrain: Annotated[str, typer.Option(help=TERRAINS_HELP)] = "sand,wood_blocks",
    episodes: Annotated[int, typer.Option(help="Shared seeds per terrain (each runs both demonstrators).")] = 24,
    workers: Annotated[int, typer.Option(help=WORKERS_HELP)] = 0,
    executor: ExecutorOption = None,
    address: AddressOption = None,
    json_path: Annotated[str | None, typer.Option("--json", help="Write the report here.")] = None,
) -> None:
    """Scripted and simulated teleop demonstrators on the same beds: paired return difference."""
    from .checks.demonstrators import compare_sources
    from .runtime.parallel import default_workers

    try:
        names = _terrain_list(terrain)
        log = None if json_path is None else json_path + ".episodes.jsonl"  # resumes a killed run
        with _executor(executor, address):
            report = compare_sources(names, episodes, workers or default_workers(), log_path=log)
    except ValueError as exc:
        _fail(exc)
    table = Table(title=f"demonstrators on {episodes} shared seeds (return: mean +- std)")
    for c in ("terrain", "scripted", "teleop", "success s / t", "teleop - scripted [95% CI]", "verdict"):
        table.add_column(c)
    for name, r in report["terrains"].items():
        sc, te = r["scripted"], r["teleop"]
        low, high = r["return_difference_ci95"]
        table.add_row(name, f"{sc['return_mean']:.1f} +- {sc['return_std']:.1f}",
                      f"{te['return_mean']:.1f} +- {te['return_std']:.1f}",
                      f"{sc['success_rate']:.2f} / {te['success_rate']:.2f}",
                      f"{r['return_difference_mean']:+.1f} [{low:+.1f}, {high:+.1f}]", r["verdict"])
    console.print(table)
    _write_report(json_path, report)


@app.command()
def reproduce(
    preset: Annotated[Preset, typer.Option(
        help="quick (minutes) | standard (more data, red mulch unseen) | paper (full scale, fragmented rocks "
             "unseen) | tiny (CI)")] = Preset.quick,
    out: Annotated[str | None, typer.Option(
        help="Output folder (resumes a run of the same config). Default: runs/<preset>.")] = None,
    config: Annotated[str | None, typer.Option(
        help="A TOML config file instead of --preset: ReproduceConfig's fields, and user terrains as "
             "[terrains.<id>] tables (start from a shipped preset: src/excavrl/pipeline/presets/).")] = None,
    set_: Annotated[list[str] | None, typer.Option(
        "--set", help="Override one field of the preset or config, KEY=VALUE in TOML syntax (repeatable), "
                      "e.g. --set eval_trials=20.")] = None,
    workers: Annotated[int, typer.Option(help=WORKERS_HELP)] = 0,
    executor: ExecutorOption = None,
    address: AddressOption = None,
    plan: Annotated[bool, typer.Option(
        "--plan", help="Run nothing: predict the wall time of the run in --out on 1, 2, 8, 32, 128 (and --workers) "
                       "workers from its stage records.")] = False,
    summarize: Annotated[bool, typer.Option(
        "--summarize", help="Run nothing: the cell statistics of the trials the run in --out has evaluated so far "
                            "(while it runs, or after it was cut short).")] = False,
    reuse_other_code: Annotated[bool, typer.Option(
        "--reuse-other-code", help="Keep the stages in --out that another code version computed (the report "
                                   "lists every version behind its numbers) instead of computing them again.")]
    = False,
) -> None:
    """Reproduce the paper in simulation: datasets, encoders, BC/IQL, fine-tuning, evaluation, report."""
    from .pipeline.config import load_config, preset_path
    from .pipeline.reproduce import Pipeline
    from .runtime.parallel import default_workers

    preset = preset.value
    try:
        cfg = load_config(config or preset_path(preset), set_ or ())
    except (FileNotFoundError, ValueError) as exc:
        _fail(exc)
    out = out or str(Path("runs") / cfg.preset)
    if plan or summarize:
        _existing(out, "--out", "Give the folder of a run started by `excavrl reproduce` (--out, "
                                "default runs/<preset>).")
    if plan:
        _print_plan(out, workers)
        return
    if summarize:
        _print_summary(out)
        return
    _torch_threads()
    try:
        with _executor(executor, address):
            pipe = Pipeline(cfg, Path(out), workers or default_workers(), log=console.print,
                            reuse_other_code=reuse_other_code)
            report = pipe.run()
    except OSError as exc:
        if exc.errno == errno.ENOSPC:
            _fail(f"{exc}. The disk holding {out} is full: free some space, then run the same command "
                  "again; the finished stages and jobs are kept, and nothing half-written is read back.")
        _fail(exc)
    except ValueError as exc:
        _fail(exc)
    table = Table(title=f"claims ({preset} preset)")
    for c in ("claim", "measured", "verdict"):
        table.add_column(c)
    for c in report["claims"]:
        table.add_row(c["claim"], c["measured"], c["verdict"])
    console.print(table)
    console.print(f"wall time {pipe.wall.get('total', 0):.0f} s; report: {Path(out) / 'report.html'}")


def _print_summary(out: str) -> None:
    """`reproduce --summarize`: the evaluation so far as a table, written to <out>/evaluation_summary.json too."""
    from .pipeline.reproduce import summarize_evaluation
    from .runtime.files import write_json_atomic

    try:
        summary = summarize_evaluation(out)
    except ValueError as exc:
        _fail(exc)
    table = Table(title=f"{out}: {summary['trials']} of {summary['trials_expected']} trials evaluated "
                        f"({summary['preset']} preset)")
    for c in ("terrain", "method", "n", "return mean +- std", "success", "jams", "duration (s)"):
        table.add_column(c)
    for terrain, row in summary["cells"].items():
        for method, st in row.items():
            dur = "-" if st["duration_mean_s"] is None else f"{st['duration_mean_s']:.1f}"
            table.add_row(terrain, method, str(st["n"]), f"{st['return_mean']:.1f} +- {st['return_std']:.1f}",
                          f"{st['success_rate']:.2f}", str(st["n_jammed"]), dur)
    console.print(table)
    path = Path(out) / "evaluation_summary.json"
    write_json_atomic(path, summary)
    console.print(f"wrote {path}")


def _print_plan(out: str, workers: int) -> None:
    """`reproduce --plan`: the predicted wall times as a table, written to <out>/plan.json too."""
    from .pipeline.plan import DEFAULT_WORKERS, plan_run
    from .runtime.files import write_json_atomic

    counts = tuple(sorted(set(DEFAULT_WORKERS) | ({workers} if workers > 0 else set())))
    try:
        cores = plan_run(out, counts, "cpu")
        contended = plan_run(out, counts, "wall")
    except ValueError as exc:
        _fail(exc)
    table = Table(title=f"{out}: wall time in minutes, measured and predicted on N workers (a core each)")
    table.add_column("stage", no_wrap=True)
    for c in ("tasks", "measured", *[f"N={n}" for n in counts], "floor"):
        table.add_column(c, justify="right")
    for name, st in cores["stages"].items():
        measured = f"{st['measured_s'] / 60:.1f}" + (f" ({st['measured_workers']})" if st["measured_workers"] else "")
        table.add_row(name + (" (resumed)" if st["resumed"] else ""), str(st["tasks"]), measured,
                      *[f"{st['predicted_s'][str(n)] / 60:.1f}" for n in counts], f"{st['floor_s'] / 60:.1f}")
    table.add_row("total", "", f"{cores['measured_total_s'] / 60:.1f}",
                  *[f"{cores['predicted_total_s'][str(n)] / 60:.1f}" for n in counts],
                  f"{cores['floor_total_s'] / 60:.1f}")
    table.add_row("as measured", "", "", *[f"{contended['predicted_total_s'][str(n)] / 60:.1f}" for n in counts],
                  f"{contended['floor_total_s'] / 60:.1f}")
    console.print(table)
    console.print("measured: the run's own time (its workers); floor: N unbounded; 'as measured': tasks as slow as "
                  "the run's instead of a core each. Per stage: <out>/plan.json.")
    ratio = cores["task_wall_over_cpu"]
    if ratio is not None and ratio > 1.15:
        console.print(f"[yellow]note:[/yellow] the run's tasks took {ratio:.2f}x their CPU time (a busy machine): "
                      "its measured times are longer than a core each would give.")
    if cores["resumed_stages"]:
        console.print(f"[yellow]note:[/yellow] {', '.join(cores['resumed_stages'])} resumed earlier work that "
                      "their records do not time: the plan undercounts them.")
    path = Path(out) / "plan.json"
    write_json_atomic(path, {"cores": cores, "as_measured": contended})
    console.print(f"wrote {path}")


def _torch_threads() -> None:
    """Training in this process runs alone (simulation workers are idle then): up to two threads
    (a 256-wide update gains little from more), within the CPUs this process may use."""
    import torch

    from .runtime.executor import usable_cpus

    torch.set_num_threads(int(os.environ.get("EXCAVRL_TORCH_THREADS", min(2, usable_cpus()))))


def _demonstrations(terrain: str, data_dir: str | None) -> list:
    """The scripted and teleop demonstrations of the terrains --terrain names, from the data folder."""
    from .data.store import staged_episodes

    names = _terrain_list(terrain)
    dd = _data_dir(data_dir, must_exist=True)
    eps = [ep for t in names for s in DEMO_SOURCES for ep in staged_episodes(dd, t, s)]
    if not eps:
        raise ValueError(f"No {' or '.join(DEMO_SOURCES)} episodes of {', '.join(names)} in {dd.root}; "
                         f"run `excavrl collect --terrain {terrain} --data-dir {dd.root}` first.")
    return eps


@app.command("train-encoders")
def train_encoders_cmd(
    out: Annotated[str, typer.Option(help="Run folder (resumes).")],
    terrain: Annotated[str, typer.Option(help=TERRAINS_HELP)] = "training",
    steps: Annotated[int, typer.Option(help="Gradient steps of each VAE.")] = 2000,
    data_dir: Annotated[str | None, typer.Option(help=DATA_DIR_HELP)] = None,
) -> None:
    """Train the two LSTM auto-encoders (z_t, z_demo), then freeze them."""
    from .learning import EncoderConfig, train_encoders

    _torch_threads()
    try:
        train_encoders(_demonstrations(terrain, data_dir), out, EncoderConfig(steps=steps),
                       progress=True)
    except ValueError as exc:
        _fail(exc)
    console.print(f"encoders in {out}/encoders; diagnostics in {out}/diagnostics.json")


@app.command()
def train(
    out: Annotated[str, typer.Option(help="Run folder (resumes after a kill).")],
    encoders: Annotated[str, typer.Option(help="Frozen encoders folder (from train-encoders).")],
    algo: Annotated[Algo, typer.Option(help="iql (implicit Q-learning) or bc (behaviour cloning).")] = Algo.iql,
    terrain: Annotated[str, typer.Option(
        help=TERRAINS_HELP + " More than one trains a general policy.")] = "training",
    steps: Annotated[int, typer.Option(help="Gradient updates.")] = 50_000,
    seed: Annotated[int, typer.Option(help="Training seed.")] = 0,
    data_dir: Annotated[str | None, typer.Option(help=DATA_DIR_HELP)] = None,
) -> None:
    """Train an IQL or BC policy on the demonstrations of the terrains --terrain names."""
    from .learning import BCConfig, IQLConfig, load_encoders, train_bc, train_iql

    _torch_threads()
    try:
        eps = _demonstrations(terrain, data_dir)
        enc = load_encoders(_existing(encoders, "--encoders", "Train them first (`excavrl train-encoders --out "
                                                              "RUN`) and give RUN or RUN/encoders."))
        if algo is Algo.iql:
            train_iql(eps, out, IQLConfig(steps=steps, seed=seed), encoders=enc, progress=True)
        else:
            train_bc(eps, out, BCConfig(steps=steps, seed=seed), encoders=enc, progress=True)
    except ValueError as exc:
        _fail(exc)
    console.print(f"{algo.value} policy in {out} (curves.csv, curves.png, checkpoints/)")


@app.command()
def finetune(
    policy: Annotated[str, typer.Option(help="IQL run or checkpoint folder to start from.")],
    out: Annotated[str, typer.Option(help="New folder for the fine-tuned policy.")],
    terrain: Annotated[str, typer.Option(help="Terrain to fine-tune on (an unseen one is fine).")],
    rounds: Annotated[int, typer.Option(help="Online episodes (one per round; the paper: 20).")] = 20,
    demos: Annotated[int, typer.Option(help="Fresh scripted episodes for z_demo on a terrain the policy lacks.")] = 10,
    seed: Annotated[int, typer.Option(help="Seed of the online episodes and action noise.")] = 0,
    data_dir: Annotated[str | None, typer.Option(help=DATA_DIR_HELP)] = None,
) -> None:
    """Online fine-tuning: collect episodes with the current policy, append them, continue IQL."""
    from .data.collect import CollectionRequest
    from .data.collect import collect as run_collect
    from .data.store import staged_episodes
    from .learning import FinetuneConfig, load_agent
    from .learning import finetune as run_finetune
    from .pipeline.jobs import online_collector

    _existing(policy, "--policy", "Give an IQL run or checkpoint folder (from `excavrl train --algo iql`).")
    try:
        _one_terrain(terrain)
        agent, enc, meta = load_agent(policy)
        known = set(meta.get("z_demo_by_terrain") or {})
        dd = _data_dir(data_dir)
        offline = [ep for t in sorted(known) for s in DEMO_SOURCES for ep in staged_episodes(dd, t, s)]
        if terrain not in known:
            run_collect([CollectionRequest(terrain, "scripted", demos)], dd)
            offline += staged_episodes(dd, terrain, "scripted")[:demos]
        _torch_threads()
        run_finetune(agent, online_collector(terrain, seed), offline, terrain, out,
                     FinetuneConfig(rounds=rounds, seed=seed), encoders=enc, progress=True)
    except ValueError as exc:
        _fail(exc)
    console.print(f"fine-tuned policy in {out}")


@app.command()
def evaluate(
    policy: Annotated[str, typer.Option(
        help=f"A checkpoint or run folder, or a baseline: {' | '.join(POLICIES)}.")],
    terrain: Annotated[str, typer.Option(help=TERRAIN_HELP)],
    episodes: Annotated[int, typer.Option(help="Trials (evaluation seeds shared by every method).")] = 10,
    workers: Annotated[int, typer.Option(help=WORKERS_HELP)] = 0,
    executor: ExecutorOption = None,
    address: AddressOption = None,
    data_dir: Annotated[str | None, typer.Option(
        help="Data folder with the terrain's scripted demos, for z_demo (default: $EXCAVRL_DATA_DIR, else the "
             "user data folder).")] = None,
    json_path: Annotated[str | None, typer.Option("--json", help="Write the trials and statistics here.")] = None,
) -> None:
    """Evaluate a policy on the testbed: return, success, jams, duration, contact force."""
    from .data.store import staged_episodes
    from .pipeline.evaluate import checkpoint_spec, eval_seeds
    from .pipeline.evaluate import evaluate as run_evaluate
    from .report.stats import cell_stats
    from .runtime.files import write_json_atomic
    from .runtime.parallel import default_workers
    from .runtime.provenance import versions

    if not Path(policy).exists() and policy not in POLICIES:
        _fail(FileNotFoundError(f"--policy {policy}: no such checkpoint or run folder, and not a baseline "
                                f"({', '.join(POLICIES)}). Give the folder `excavrl train --out` wrote, or a "
                                "baseline's name."))
    try:
        _one_terrain(terrain)
        if Path(policy).exists():
            from .learning import load_agent

            _, enc, meta = load_agent(policy)
            z = None
            if enc is not None and terrain not in (meta.get("z_demo_by_terrain") or {}):
                demos = staged_episodes(_data_dir(data_dir, must_exist=True), terrain, "scripted")[: enc.cfg.max_demos]
                if not demos:
                    raise ValueError(f"The policy has no z_demo for {terrain}: collect scripted demos first "
                                     f"(excavrl collect --terrain {terrain} --source scripted --episodes 10).")
                z = [float(v) for v in enc.z_demo(demos)]
            elif enc is not None:
                z = meta["z_demo_by_terrain"][terrain]["z_demo"]
            spec = checkpoint_spec(policy, z)
        else:
            from .policies.baselines import make_policy

            make_policy(policy)
            spec = {"kind": "baseline", "name": policy}
        with _executor(executor, address):
            trials = run_evaluate(terrain, spec, eval_seeds(episodes), workers or default_workers())
    except ValueError as exc:
        _fail(exc)
    stats = cell_stats(trials)
    console.print_json(json.dumps({k: v for k, v in stats.items() if not isinstance(v, list)}, default=str))
    if json_path:
        write_json_atomic(json_path, {"policy": policy, "terrain": terrain, "trials": trials, "stats": stats,
                                      "versions": versions()})
        console.print(f"wrote {json_path}")


@bench_app.command("train")
def bench_train_cmd(
    threads: Annotated[int, typer.Option(help="torch threads.")] = 2,
    json_path: Annotated[str | None, typer.Option("--json", help="Write the report here.")] = None,
) -> None:
    """IQL gradient updates per second (batch 256) and GFLOP/s against the host's measured matmul peak."""
    from .checks.bench_train import bench_train, summary_rows

    report = bench_train(threads=threads)
    table = Table(title=f"bench train ({threads} threads, batch 256; matmul peak "
                        f"{report['matmul_peak_gflops']:.0f} GFLOP/s)")
    for c in ("variant", "agent-updates/s", "how"):
        table.add_column(c)
    for name, rate, how in summary_rows(report):
        table.add_row(name, f"{rate:.1f}", how)
    console.print(table)
    goal = report["goal"]
    console.print(f"goal >= {goal['updates_per_s']} updates/s: "
                  + (f"met by {', '.join(goal['met_by'])}" if goal["met_by"] else "not met by any variant"))
    _write_report(json_path, report)


if __name__ == "__main__":  # pragma: no cover
    app()
