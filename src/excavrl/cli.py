"""The `excavrl` command line."""

from __future__ import annotations

import json
from typing import Annotated

import typer
from rich.console import Console
from rich.table import Table

app = typer.Typer(help="excavrl: bucket penetration into terrains of rigid objects.",
                  no_args_is_help=True, add_completion=False)
bench_app = typer.Typer(help="Speed benchmarks (print a table, write JSON).", no_args_is_help=True)
app.add_typer(bench_app, name="bench")
console = Console()


def _terrain_list(terrain: str) -> list[str]:
    from .terrains import get_terrain, terrain_names

    if terrain == "all":
        return list(terrain_names())
    names = [t.strip() for t in terrain.split(",") if t.strip()]
    for n in names:
        get_terrain(n)
    return names


def _fail(exc: Exception) -> None:
    console.print(f"[red]error:[/red] {exc}")
    raise typer.Exit(2)


@app.command()
def terrains() -> None:
    """List the terrain specs."""
    from .terrains import get_terrain, terrain_names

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
    terrain: Annotated[str, typer.Option(help="Terrain id, comma list, or 'all'.")] = "all",
    workers: Annotated[int, typer.Option(help="Worker processes (default: CPU cores).")] = 0,
    json_path: Annotated[str | None, typer.Option("--json", help="Write the report here.")] = None,
) -> None:
    """Measure the testbed's phenomena and stability per terrain."""
    from .experiments.check_sim import check_sim
    from .runtime.parallel import default_workers

    if episodes < 1 or random_episodes < 0:
        _fail(ValueError("--episodes must be >= 1 and --random-episodes >= 0."))
    try:
        names = _terrain_list(terrain)
    except ValueError as exc:
        _fail(exc)
    report = check_sim(names, episodes, random_episodes, workers or default_workers(), json_path)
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
    if json_path:
        console.print(f"wrote {json_path}")


@bench_app.command("sim")
def bench_sim_cmd(
    episodes: Annotated[int, typer.Option(help="Scripted episodes per terrain.")] = 3,
    terrain: Annotated[str, typer.Option(help="Terrain id, comma list, or 'all'.")] = "all",
    json_path: Annotated[str | None, typer.Option("--json", help="Write the report here.")] = None,
) -> None:
    """Real-time factor per terrain on one core, time split and peak memory."""
    from .experiments.bench_sim import bench_sim

    try:
        names = _terrain_list(terrain)
    except ValueError as exc:
        _fail(exc)
    report = bench_sim(names, episodes, json_path)
    table = Table(title="bench sim (one core)")
    cols = ["realtime_factor", "ms_per_physics_step", "mj_step_share", "collision_share",
            "solver_share", "mean_contacts", "dynamic_particles", "peak_rss_MB"]
    table.add_column("terrain")
    for c in cols:
        table.add_column(c.replace("_", " "))
    for t, row in report["terrains"].items():
        table.add_row(t, *["-" if row[c] is None else f"{row[c]:.3g}" for c in cols])
    console.print(table)
    if json_path:
        console.print(f"wrote {json_path}")


@app.command()
def render(
    terrain: Annotated[str, typer.Option(help="Terrain id.")] = "marble_chips",
    policy: Annotated[str, typer.Option(help="vertical_downward | scripted | random")] = "scripted",
    out: Annotated[str, typer.Option(help=".png filmstrip, .mp4 video, or a folder of PNGs.")] = "penetration.png",
    seed: Annotated[int, typer.Option(help="Episode seed.")] = 0,
    steps: Annotated[int, typer.Option(help="Stop after this many agent steps (0: whole episode).")] = 0,
    frames: Annotated[int, typer.Option(help="Frames in a .png filmstrip.")] = 6,
) -> None:
    """Render one penetration."""
    from .experiments.render import render_episode

    if steps < 0 or frames < 1:
        _fail(ValueError("--steps must be >= 0 and --frames >= 1."))
    try:
        _terrain_list(terrain)
        result = render_episode(terrain, policy, out, seed, max_steps=steps or None, n_strip=frames)
    except (ValueError, RuntimeError) as exc:
        _fail(exc)
    console.print(f"wrote {result['out']} ({result['frames']} frames; "
                  f"success={result['success']} jammed={result['jammed']} "
                  f"steps={result['steps']})")


@app.command()
def episode(
    terrain: Annotated[str, typer.Option(help="Terrain id.")] = "sand",
    policy: Annotated[str, typer.Option(help="vertical_downward | scripted | random")] = "scripted",
    seed: Annotated[int, typer.Option(help="Episode seed.")] = 0,
) -> None:
    """Run one episode and print its summary as JSON (the quickest smoke test)."""
    import gymnasium as gym

    import excavrl  # noqa: F401

    from .policies.baselines import make_policy
    from .policies.rollout import run_episode

    try:
        _terrain_list(terrain)
        pol = make_policy(policy)
    except ValueError as exc:
        _fail(exc)
    env = gym.make("excavrl/Penetration-v0", terrain=terrain)
    result = run_episode(env, pol, seed).to_dict()
    result.pop("depth_trace_m")
    console.print_json(json.dumps(result))


def _data_dir(data_dir: str | None):
    from .data.store import as_data_dir

    return as_data_dir(data_dir)


@app.command()
def collect(
    terrain: Annotated[str, typer.Option(help="Terrain id, comma list, or 'all' (training terrains).")] = "all",
    source: Annotated[str, typer.Option(help="scripted | teleop (the simulated operator) | both")] = "both",
    episodes: Annotated[int, typer.Option(help="Episodes per (terrain, source) dataset.")] = 20,
    preset: Annotated[str | None, typer.Option(help="'paper': 5 terrains x (100 scripted + 20 teleop).")] = None,
    workers: Annotated[int, typer.Option(help="Worker processes (default: CPU cores).")] = 0,
    seed: Annotated[int, typer.Option(help="Base seed (episode i of a dataset uses base + i).")] = 0,
    data_dir: Annotated[str | None, typer.Option(help="Data folder (default: user data folder).")] = None,
    json_path: Annotated[str | None, typer.Option("--json", help="Write the collection report here.")] = None,
) -> None:
    """Collect demonstrations into Minari datasets (resumable: rerun to finish)."""
    import time

    from .data.collect import COLLECT_SOURCES, CollectionRequest, paper_requests
    from .data.collect import collect as run_collect
    from .data.store import DataError
    from .runtime.provenance import versions, write_json_atomic
    from .terrains import TRAINING_TERRAINS

    try:
        if preset is not None:
            if preset != "paper":
                raise ValueError(f"Unknown preset {preset!r}; valid: paper.")
            requests = paper_requests(seed)
        else:
            names = list(TRAINING_TERRAINS) if terrain == "all" else _terrain_list(terrain)
            sources = COLLECT_SOURCES if source == "both" else (source,)
            requests = [CollectionRequest(t, s, episodes, seed) for t in names for s in sources]
        t0 = time.perf_counter()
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
        new_steps = sum(r["transitions"] for r in report["stats"].values() if "transitions" in r)
        write_json_atomic(json_path, {**report, "wall_time_s": wall, "transitions_total": new_steps,
                                      "requests": [r.__dict__ for r in requests], "versions": versions()})
        console.print(f"wrote {json_path}")


@app.command()
def teleop(
    terrain: Annotated[str, typer.Option(help="Terrain id.")] = "sand",
    episodes: Annotated[int, typer.Option(help="Episodes to drive.")] = 1,
    data_dir: Annotated[str | None, typer.Option(help="Data folder (default: user data folder).")] = None,
) -> None:
    """Drive the bucket yourself in the MuJoCo viewer (keys: see `excavrl.data.teleop`)."""
    from .data.store import DataError
    from .data.teleop import __doc__ as keys_doc
    from .data.teleop import run_teleop

    console.print(keys_doc.split("\n\n")[1])
    try:
        _terrain_list(terrain)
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
    data_dir: Annotated[str | None, typer.Option(help="Data folder (default: user data folder).")] = None,
) -> None:
    """Import logs of a real robot into the datasets (validated first; nothing written on error)."""
    from .data.importer import import_logs
    from .data.store import DataError

    try:
        result = import_logs(paths, terrain, _data_dir(data_dir), clip_params=clip_params)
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
    data_dir: Annotated[str | None, typer.Argument(help="Data folder (default: user data folder).")] = None,
    out: Annotated[str | None, typer.Option(help="Where summary.json and the plots go (default: <data>/summary).")]
    = None,
) -> None:
    """Per-dataset statistics (JSON) and plots (PNG)."""
    from pathlib import Path

    from .data.store import DataError
    from .data.summary import summarize, summary_table

    try:
        dd = _data_dir(data_dir)
        report = summarize(dd, Path(out) if out else Path(dd.root) / "summary",
                           progress=lambda ds: console.print(f"reading {ds}"))
    except (ValueError, DataError) as exc:
        _fail(exc)
    console.print(summary_table(report))


@data_app.command("check-extraction")
def data_check_extraction(
    terrain: Annotated[str, typer.Option(help="Terrain id, comma list, or 'all'.")] = "sand,wood_blocks",
    episodes: Annotated[int, typer.Option(help="Simulated-operator episodes per terrain.")] = 20,
    workers: Annotated[int, typer.Option(help="Worker processes (default: CPU cores).")] = 0,
    json_path: Annotated[str | None, typer.Option("--json", help="Write the report here.")] = None,
) -> None:
    """Replay extracted teleoperation actions on the same beds; report the bucket-path error."""
    from .data.collect import check_extraction
    from .runtime.parallel import default_workers
    from .runtime.provenance import versions, write_json_atomic

    try:
        names = _terrain_list(terrain)
    except ValueError as exc:
        _fail(exc)
    report = check_extraction(names, episodes, workers or default_workers())
    table = Table(title="extraction replay error (mm)")
    for c in ("terrain", "episodes", "step median", "step p95", "episode max median", "episode max p95"):
        table.add_column(c)
    for name, r in {**report["per_terrain"], "all": report["all"]}.items():
        table.add_row(name, str(r["episodes"]), *[f"{1e3 * r[k]:.2f}" for k in (
            "step_position_error_median_m", "step_position_error_p95_m",
            "episode_max_position_error_median_m", "episode_max_position_error_p95_m")])
    console.print(table)
    if json_path:
        write_json_atomic(json_path, {**report, "versions": versions()})
        console.print(f"wrote {json_path}")


if __name__ == "__main__":  # pragma: no cover
    app()
