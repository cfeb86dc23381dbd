"""One function per CLI command that checks or benchmarks the testbed. Each validates its
arguments before any work starts, runs, and returns its report with the lines to print; the
report goes to `json_path` when one is given.
"""

from __future__ import annotations

from ..runtime import arguments
from ..runtime.parallel import default_workers
from ..runtime.provenance import write_report_json
from ..terrains.select import select_terrains
from . import tables


def check_sim(terrain: str, episodes: int, random_episodes: int, workers: int, json_path: str | None,
              compare: str | None) -> tuple[dict, list]:
    """`excavrl check-sim`: the phenomena and stability per terrain (resumes from its episode log)."""
    from .check_sim import check_sim as run

    arguments.count(episodes, "--episodes")
    arguments.count(random_episodes, "--random-episodes", low=0)
    arguments.workers(workers)
    arguments.output_file(json_path, "--json")
    report = run(select_terrains(terrain), episodes, random_episodes, workers or default_workers(), json_path,
                 compare)
    return report, tables.check_sim_tables(report, episodes)


def bench_sim(terrain: str, episodes: int, workers: int, json_path: str | None, compare: str | None,
              scene: list[str] | None) -> tuple[dict, list]:
    """`excavrl bench sim`: real-time factor per terrain on one core (`scene`: FIELD=VALUE overrides)."""
    from .bench_beds import parse_overrides
    from .bench_sim import bench_sim as run

    arguments.count(episodes, "--episodes")
    arguments.count(workers, "--workers", high=arguments.MAX_WORKERS)
    arguments.output_file(json_path, "--json")
    report = run(select_terrains(terrain), episodes, json_path, workers, compare=compare,
                 scene_overrides=parse_overrides(scene))
    return report, tables.bench_sim_tables(report)


def bench_beds(terrain: str, scene: list[str] | None, still_seconds: float, json_path: str | None) -> tuple[dict, list]:
    """`excavrl bench beds`: settling cost per bed and whether the settled bed stays at rest."""
    from .bench_beds import bench_beds as run
    from .bench_beds import parse_overrides

    if not 0 < still_seconds <= 600:  # 10 min of simulated rest: 20x the default, far past a settled bed's drift
        raise ValueError(f"--still-seconds {still_seconds}: give a time in s, > 0 and at most 600.")
    arguments.output_file(json_path, "--json")
    report = run(select_terrains(terrain), json_path, parse_overrides(scene), still_seconds)
    return report, [tables.bench_beds_table(report, still_seconds)]


def bench_train(threads: int, json_path: str | None) -> tuple[dict, list]:
    """`excavrl bench train`: IQL updates per second and GFLOP/s against the measured matmul peak."""
    from .bench_train import bench_train as run

    arguments.count(threads, "--threads", high=arguments.MAX_WORKERS)
    arguments.output_file(json_path, "--json")
    report = run(threads=threads)
    if json_path:
        write_report_json(json_path, report)
    return report, tables.bench_train_lines(report, threads)


def compare_sources(terrain: str, episodes: int, workers: int, json_path: str | None) -> tuple[dict, list]:
    """`excavrl data compare-sources`: both demonstrators on shared seeds, paired per terrain."""
    from .demonstrators import compare_sources as run

    arguments.count(episodes, "--episodes")
    arguments.workers(workers)
    arguments.output_file(json_path, "--json")
    report = run(select_terrains(terrain), episodes, workers or default_workers(),
                 log_path=None if json_path is None else json_path + ".episodes.jsonl")
    if json_path:
        write_report_json(json_path, report)
    return report, [tables.compare_sources_table(report, episodes)]


def check_extraction(terrain: str, episodes: int, workers: int, json_path: str | None) -> tuple[dict, list]:
    """`excavrl data check-extraction`: replay extracted teleop actions on the same beds, path error."""
    from ..data.collect import check_extraction as run

    arguments.count(episodes, "--episodes")
    arguments.workers(workers)
    arguments.output_file(json_path, "--json")
    report = run(select_terrains(terrain), episodes, workers or default_workers())
    if json_path:
        write_report_json(json_path, report)
    return report, [tables.extraction_table(report)]
