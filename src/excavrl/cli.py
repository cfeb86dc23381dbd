"""The `excavrl` command line: each command parses its options, calls one public function and prints."""

from __future__ import annotations

import json
import os
from contextlib import contextmanager
from enum import Enum

# Headless rendering by default (MuJoCo reads this when it is first imported).
os.environ.setdefault("MUJOCO_GL", "egl")
from typing import Annotated

import typer
from rich.console import Console
from rich.markup import escape

from .checks import commands as checks
from .data.episodes import DEMO_SOURCES
from .pipeline import commands
from .pipeline.config import preset_names
from .policies.baselines import POLICIES
from .policies.render import STRIP_FRAMES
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
data_app = typer.Typer(help="Inspect datasets and check the data pipeline.", no_args_is_help=True)
app.add_typer(data_app, name="data")
console = Console()


def _opt(help: str, *names: str):
    return typer.Option(*names, help=help)


Terrains = Annotated[str, _opt("Terrain ids (comma list), 'training' (the training terrains) or 'all' (every terrain "
                               "`excavrl terrains` lists).")]
OneTerrain = Annotated[str, _opt("Terrain id (`excavrl terrains` lists them).")]
DataDir = Annotated[str | None, _opt("Data folder (default: $EXCAVRL_DATA_DIR, else the user data folder).")]
Workers = Annotated[int, _opt("Tasks at once (default: the CPUs this process may use; with --executor ray, the "
                              "cluster's CPUs).")]
Executor = Annotated[ExecutorKind | None, _opt("Where tasks run: local (worker processes here) | ray (needs "
                                                "excavrl\\[ray]). Default: $EXCAVRL_EXECUTOR, else local.",
                                                "--executor")]
Address = Annotated[str | None, _opt("With --executor ray: the head, HOST:PORT or 'auto'. Default: $RAY_ADDRESS, else "
                                     "a new local cluster.", "--address")]
JsonPath = Annotated[str | None, _opt("Write the report here.", "--json")]
SceneOverrides = Annotated[list[str] | None, _opt(
    "Override a scene field, FIELD=VALUE (repeatable), e.g. --scene timestep_s=0.001.")]
Policy = Annotated[PolicyName, _opt("The policy that drives the bucket.")]
Seed = Annotated[int, _opt("Episode seed.")]
CheckpointEvery = Annotated[int | None, _opt("Steps between checkpoints, what a kill can lose (0: only at the end). "
                                             "Default: the trainer's (IQL/BC 1000, encoders 200).")]


@contextmanager
def _errors():
    """An error the block raises ends the command with its message (exit status 2)."""
    from .data.store import DataError

    try:
        yield
    except (ValueError, OSError, RuntimeError, DataError) as exc:  # WorkerDied and ExecutorError among them
        console.print(f"[red]error:[/red] {escape(str(exc))}")  # a message's [brackets] are not markup
        raise typer.Exit(2) from None


@contextmanager
def _run(kind: ExecutorKind | None, address: str | None):
    """Run the block's tasks on the executor asked for, its errors ending the command with their message."""
    from .runtime.executor import make_executor, use_executor

    with _errors(), use_executor(make_executor(None if kind is None else kind.value, address), close=True) as ex:
        yield ex


def _show(*items, json_path: str | None = None) -> None:
    """Print each table or line (a list: each of its items), then where the report went."""
    for item in items:
        for x in item if isinstance(item, list) else [item]:
            console.print(x)
    if json_path:
        console.print(f"wrote {json_path}")


@app.callback()
def _user_terrains(spec: Annotated[str | None, _opt(
        "A TOML file with \\[terrains.<id>] tables (TerrainSpec's fields): the command, its workers included, can "
        "use those terrains, e.g. `excavrl --spec rocks.toml bench beds --terrain my_rocks`.", "--spec")] = None
) -> None:
    from .pipeline.config import register_terrain_file

    if spec is not None:
        with _errors():
            register_terrain_file(spec)


@app.command()
def terrains(spec: Annotated[str | None, _opt(
        "A TOML file with \\[terrains.<id>] tables: validate them and list them too.")] = None) -> None:
    """List the terrain specs."""
    with _errors():
        _show(commands.list_terrains(spec))


@app.command("check-sim")
def check_sim_cmd(
    episodes: Annotated[int, _opt("Episodes per policy per terrain.")] = 20,
    random_episodes: Annotated[int, _opt("Random-action episodes in total.")] = 200,
    terrain: Terrains = "all", workers: Workers = 0, executor: Executor = None, address: Address = None,
    json_path: JsonPath = None,
    compare: Annotated[str | None, _opt("An earlier check-sim --json report (its episode log beside it): print each "
                                        "phenomenon before and after, with 95% intervals.")] = None,
) -> None:
    """Measure the testbed's phenomena and stability per terrain."""
    with _run(executor, address):
        _, lines = checks.check_sim(terrain, episodes, random_episodes, workers, json_path, compare)
    _show(lines, json_path=json_path)


@bench_app.command("sim")
def bench_sim_cmd(
    episodes: Annotated[int, _opt("Scripted episodes per terrain.")] = 3, terrain: Terrains = "all",
    workers: Annotated[int, _opt("Terrains measured at once (1: each alone, the cleanest timing).")] = 1,
    executor: Executor = None, address: Address = None, json_path: JsonPath = None,
    compare: Annotated[str | None, _opt("An earlier `bench sim --json` report (same hardware): print its factors "
                                        "beside this run's.")] = None,
    scene: SceneOverrides = None,
) -> None:
    """Real-time factor per terrain on one core, time split and peak memory."""
    with _run(executor, address):
        _, lines = checks.bench_sim(terrain, episodes, workers, json_path, compare, scene)
    _show(lines, json_path=json_path)


@bench_app.command("beds")
def bench_beds_cmd(
    terrain: Annotated[str, _opt("Terrain ids (comma list), 'training' or 'all'; continua are skipped.")] = "all",
    scene: SceneOverrides = None,
    still_seconds: Annotated[float, _opt("Seconds the settled bed is left alone.")] = 0.5, json_path: JsonPath = None,
) -> None:
    """Settling cost per bed, and whether a settled bed stays at rest under the episode physics."""
    with _errors():
        _, lines = checks.bench_beds(terrain, scene, still_seconds, json_path)
    _show(lines, json_path=json_path)


@bench_app.command("train")
def bench_train_cmd(threads: Annotated[int, _opt("torch threads.")] = 2, json_path: JsonPath = None) -> None:
    """IQL gradient updates per second (batch 256) and GFLOP/s against the host's measured matmul peak."""
    with _errors():
        _, lines = checks.bench_train(threads, json_path)
    _show(lines, json_path=json_path)


@app.command()
def render(
    terrain: OneTerrain = "marble_chips", policy: Policy = PolicyName.scripted,
    out: Annotated[str, _opt(".png filmstrip, .mp4 video, or a folder of PNGs.")] = "penetration.png",
    seed: Seed = 0, steps: Annotated[int, _opt("Stop after this many agent steps (0: whole episode).")] = 0,
    frames: Annotated[int, _opt("Frames in a .png filmstrip.")] = STRIP_FRAMES,
) -> None:
    """Render one penetration."""
    with _errors():
        _show(commands.render(terrain, policy.value, out, seed, steps, frames))


@app.command()
def episode(terrain: OneTerrain = "sand", policy: Policy = PolicyName.scripted, seed: Seed = 0) -> None:
    """Run one episode and print its summary as JSON (the quickest smoke test)."""
    with _errors():
        result = commands.episode_summary(terrain, policy.value, seed)
    console.print_json(json.dumps(result))


@app.command()
def collect(
    terrain: Terrains = "training",
    source: Annotated[Source, _opt("The demonstrator: scripted, teleop (the simulated operator) or both.")]
    = Source.both,
    episodes: Annotated[int, _opt("Episodes per (terrain, source) dataset.")] = 20,
    preset: Annotated[CollectPreset | None, _opt("paper: the training terrains x (100 scripted + 20 teleop); "
                                                 "replaces --terrain, --source, --episodes.")] = None,
    workers: Workers = 0, executor: Executor = None, address: Address = None,
    seed: Annotated[int, _opt("Base seed (episode i of a dataset uses base + i).")] = 0,
    data_dir: DataDir = None, json_path: JsonPath = None,
) -> None:
    """Collect demonstrations into Minari datasets (resumable: rerun to finish)."""
    sources = DEMO_SOURCES if source is Source.both else (source.value,)
    with _run(executor, address):
        report = commands.collect_demonstrations(terrain, sources, episodes, preset is not None, seed, data_dir,
                                                 workers, json_path)
    _show(commands.collect_table(report), "datasets: " + ", ".join(report["datasets"]), json_path=json_path)


@app.command()
def teleop(terrain: OneTerrain = "sand", episodes: Annotated[int, _opt("Episodes to drive.")] = 1,
           data_dir: DataDir = None) -> None:
    """Drive the bucket yourself in the MuJoCo viewer (keys: see `excavrl.data.teleop`)."""
    from .data.teleop import __doc__ as keys_doc

    console.print(keys_doc.split("\n\n")[1])
    with _errors():
        _show(commands.teleop(terrain, episodes, data_dir))


@app.command("import")
def import_cmd(
    paths: Annotated[list[str], typer.Argument(help="CSV or NPZ robot logs (docs/data.md).")],
    terrain: Annotated[str, _opt("Terrain id the logs were recorded on.")],
    clip_params: Annotated[bool, _opt("Clip parameters outside Table 1 (warns) instead of failing.")] = False,
    data_dir: DataDir = None,
) -> None:
    """Import logs of a real robot into the datasets (validated first; nothing written on error)."""
    with _errors():
        _show(commands.import_robot_logs(paths, terrain, clip_params, data_dir))


@data_app.command("summary")
def data_summary(data_dir: DataDir = None, out: Annotated[str | None, _opt(
        "Where summary.json and the plots go (default: <data>/summary).")] = None) -> None:
    """Per-dataset statistics (JSON) and plots (PNG)."""
    with _errors():
        _show(commands.data_summary(data_dir, out, progress=lambda ds: console.print(f"reading {ds}")))


@data_app.command("check-extraction")
def data_check_extraction(
    terrain: Terrains = "sand,wood_blocks", episodes: Annotated[int, _opt("Simulated-operator episodes per terrain.")]
    = 20, workers: Workers = 0, executor: Executor = None, address: Address = None, json_path: JsonPath = None,
) -> None:
    """Replay extracted teleoperation actions on the same beds; report the bucket-path error."""
    with _run(executor, address):
        _, lines = checks.check_extraction(terrain, episodes, workers, json_path)
    _show(lines, json_path=json_path)


@data_app.command("compare-sources")
def data_compare_sources(
    terrain: Terrains = "sand,wood_blocks",
    episodes: Annotated[int, _opt("Shared seeds per terrain (each runs both demonstrators).")] = 24,
    workers: Workers = 0, executor: Executor = None, address: Address = None, json_path: JsonPath = None,
) -> None:
    """Scripted and simulated teleop demonstrators on the same beds: paired return difference."""
    with _run(executor, address):
        _, lines = checks.compare_sources(terrain, episodes, workers, json_path)
    _show(lines, json_path=json_path)


@app.command()
def reproduce(
    preset: Annotated[Preset, _opt("quick (minutes) | standard (more data, red mulch unseen) | paper (full scale, "
                                   "fragmented rocks unseen) | ablations (what the encoders and z_demo add, at "
                                   "the paper's scale) | tiny (CI)")] = Preset.quick,
    out: Annotated[str | None, _opt("Output folder (resumes a run of the same config). Default: runs/<preset>.")]
    = None,
    config: Annotated[str | None, _opt(
        "A TOML config file instead of --preset: ReproduceConfig's fields, and user terrains as [terrains.<id>] "
        "tables (start from a shipped preset: src/excavrl/pipeline/presets/).")] = None,
    set_: Annotated[list[str] | None, _opt("Override one field of the preset or config, KEY=VALUE in TOML syntax "
                                           "(repeatable), e.g. --set eval_trials=20.", "--set")] = None,
    workers: Workers = 0, executor: Executor = None, address: Address = None,
    plan: Annotated[bool, _opt("Run nothing: predict the wall time of the run in --out on 1, 2, 8, 32, 128 (and "
                               "--workers) workers from its stage records.", "--plan")] = False,
    summarize: Annotated[bool, _opt("Run nothing: the cell statistics of the trials the run in --out has evaluated "
                                    "so far (while it runs, or after it was cut short).", "--summarize")] = False,
    reuse_other_code: Annotated[bool, _opt(
        "Keep the stages in --out that another code version computed (the report lists every version behind its "
        "numbers) instead of computing them again.", "--reuse-other-code")] = False,
) -> None:
    """Reproduce the paper in simulation: datasets, encoders, BC/IQL, fine-tuning, evaluation, report."""
    with _errors():
        cfg, out = commands.reproduce_config(preset.value, config, set_, out, workers)
        if plan or summarize:
            return _show(commands.wall_time_plan(out, workers) if plan else commands.evaluation_summary(out))
    with _run(executor, address):
        _show(commands.reproduce(cfg, out, workers, reuse_other_code, log=console.print))


@app.command("train-encoders")
def train_encoders_cmd(
    out: Annotated[str, _opt("Run folder (resumes).")], terrain: Terrains = "training",
    steps: Annotated[int, _opt("Gradient steps of each VAE.")] = 2000, data_dir: DataDir = None,
    checkpoint_every: CheckpointEvery = None,
) -> None:
    """Train the two LSTM auto-encoders (z_t, z_demo), then freeze them."""
    with _errors():
        commands.train_encoders_run(terrain, steps, out, data_dir, checkpoint_every)
    console.print(f"encoders in {out}/encoders; diagnostics in {out}/diagnostics.json")


@app.command()
def train(
    out: Annotated[str, _opt("Run folder (resumes after a kill).")],
    encoders: Annotated[str, _opt("Frozen encoders folder (from train-encoders).")],
    algo: Annotated[Algo, _opt("iql (implicit Q-learning) or bc (behaviour cloning).")] = Algo.iql,
    terrain: Annotated[str, _opt("Terrain ids (comma list), 'training' or 'all'. More than one trains a general "
                                 "policy.")] = "training",
    steps: Annotated[int, _opt("Gradient updates.")] = 50_000,
    seed: Annotated[int, _opt("Training seed.")] = 0, data_dir: DataDir = None,
    checkpoint_every: CheckpointEvery = None,
) -> None:
    """Train an IQL or BC policy on the demonstrations of the terrains --terrain names."""
    with _errors():
        commands.train_policy(algo.value, terrain, steps, seed, encoders, out, data_dir, checkpoint_every)
    console.print(f"{algo.value} policy in {out} (curves.csv, curves.png, checkpoints/)")


@app.command()
def finetune(
    policy: Annotated[str, _opt("IQL run or checkpoint folder to start from.")],
    out: Annotated[str, _opt("New folder for the fine-tuned policy.")],
    terrain: Annotated[str, _opt("Terrain to fine-tune on (an unseen one is fine).")],
    rounds: Annotated[int, _opt("Online episodes (one per round; the paper: 20).")] = 20,
    demos: Annotated[int, _opt("Fresh scripted episodes for z_demo on a terrain the policy lacks.")] = 10,
    seed: Annotated[int, _opt("Seed of the online episodes and action noise.")] = 0, data_dir: DataDir = None,
) -> None:
    """Online fine-tuning: collect episodes with the current policy, append them, continue IQL."""
    with _errors():
        commands.finetune_policy(policy, out, terrain, rounds, demos, seed, data_dir)
    console.print(f"fine-tuned policy in {out}")


@app.command()
def evaluate(
    policy: Annotated[str, _opt(f"A checkpoint or run folder, or a baseline: {' | '.join(POLICIES)}.")],
    terrain: OneTerrain,
    episodes: Annotated[int, _opt("Trials (evaluation seeds shared by every method).")] = 10,
    workers: Workers = 0, executor: Executor = None, address: Address = None,
    data_dir: Annotated[str | None, _opt("Data folder with the terrain's scripted demos, for z_demo (default: "
                                         "$EXCAVRL_DATA_DIR, else the user data folder).")] = None,
    json_path: Annotated[str | None, _opt("Write the trials and statistics here.", "--json")] = None,
) -> None:
    """Evaluate a policy on the testbed: return, success, jams, duration, contact force."""
    with _run(executor, address):
        stats = commands.evaluate_policy(policy, terrain, episodes, workers, data_dir, json_path)
    console.print_json(commands.summary_json(stats))
    _show(json_path=json_path)


if __name__ == "__main__":  # pragma: no cover
    app()
