"""`excavrl reproduce --plan`: the wall time of a run on N workers, predicted from its own stage records.

Every stage record (`<out>/stages/<stage>.json`) holds the stage's wall time and, for each
map over tasks it ran (`runtime.executor.MapRecord`), every task's wall and CPU seconds
in submission order, the CPUs each task asked for and how many tasks it ran at once. The
model reads them as:

    stage(N)  = serial + sum over its maps of [overhead + schedule(tasks, N // cpus)]
    run(N)    = the stages in the pipeline's order, each waiting for the one before, except
                that the fixed-action search runs beside the encoders on the workers their
                training leaves: max(encoders(N), fixed_action(N - c)), c the encoders'
                CPUs, when N > c (`Pipeline._encoders_beside_fixed_action`)

`serial` is the stage's time outside any map (in the driver: the encoders' training,
dataset syncs, z_demo, the whole report); it does not shrink with N. `schedule` is the greedy list
schedule the executors follow: tasks start in submission order, each on the first free
worker, at most N // cpus at once. A task lasts its CPU seconds divided by the CPUs it
uses (`durations="cpu"`: a core of its own, the machine a cluster gives) or its measured
wall seconds (`"wall"`: as contended as the run that recorded it). `overhead` is what the
map took beyond its own schedule at the concurrency it ran at (starting workers,
imports, environments), measured, and counted only when the map runs more than one task
at once (one worker runs the tasks in the driver). As N grows the run tends to its
floor: serial time, overheads and each map's longest task.

A stage that resumed kept an earlier run's work, which its record does not time: the
plan says so and undercounts it. A run timed from scratch plans best.
"""

from __future__ import annotations

import heapq
import json
import math
from dataclasses import dataclass
from pathlib import Path

STAGE_ORDER = ("data", "fixed_action", "encoders", "policies", "ablations", "finetune", "evaluate", "filmstrips",
               "report")
DEFAULT_WORKERS = (1, 2, 8, 32, 128)


@dataclass(frozen=True)
class MapCost:
    """One map of a stage: its tasks' durations (submission order), CPUs per task, and its measured overhead."""

    description: str
    task_s: tuple[float, ...]
    cpus: float
    overhead_s: float

    def seconds(self, workers: int) -> float:
        slots = max(1, math.floor(workers / self.cpus))
        overhead = self.overhead_s if min(slots, len(self.task_s)) > 1 else 0.0
        return overhead + schedule(self.task_s, slots)


@dataclass(frozen=True)
class StageCost:
    name: str
    serial_s: float
    maps: tuple[MapCost, ...]
    measured_wall_s: float
    measured_workers: int | None
    resumed: bool

    @property
    def cpus(self) -> float:
        """The CPUs its work holds at once: its tasks' (one where it ran in the driver alone)."""
        return max((m.cpus for m in self.maps), default=1.0)

    def seconds(self, workers: int) -> float:
        return self.serial_s + sum(m.seconds(workers) for m in self.maps)

    def floor_s(self) -> float:
        return self.serial_s + sum(m.overhead_s + max(m.task_s, default=0.0) for m in self.maps)


def schedule(task_s, workers: int) -> float:
    """The makespan of tasks started in order, each on the first free of `workers` workers."""
    if workers < 1:
        raise ValueError(f"workers={workers} must be >= 1.")
    free = [0.0] * min(workers, max(1, len(task_s)))
    end = 0.0
    for d in task_s:
        start = heapq.heappop(free)
        end = max(end, start + d)
        heapq.heappush(free, start + d)
    return end


def stage_costs(out: str | Path, durations: str = "cpu") -> list[StageCost]:
    """The run's stages as costs, in the pipeline's order (the report last), from `<out>`'s records."""
    if durations not in ("cpu", "wall"):
        raise ValueError(f"durations={durations!r}: valid are 'cpu' (a core per worker) and 'wall' (as measured).")
    out = Path(out)
    stages_dir = out / "stages"
    if not stages_dir.is_dir():
        raise ValueError(f"{out} holds no stage records ({stages_dir} is missing): run `excavrl reproduce --out "
                         f"{out}` first, then plan from it.")
    costs = []
    for name in STAGE_ORDER:
        path = stages_dir / f"{name}.json"
        if not path.exists():
            continue
        rec = json.loads(path.read_text())
        if "maps" not in rec:
            raise ValueError(f"{path} was written before stage records timed their tasks: run the stage again "
                             f"(remove {path} and its folder) to plan from it.")
        maps = []
        for m in rec["maps"]:
            walls = [w or 0.0 for w in m["task_wall_s"]]
            cpus = float(m.get("cpus_per_task") or 1)
            if durations == "cpu":
                task_s = [(c or 0.0) / cpus for c in m["task_cpu_s"]]
            else:
                task_s = walls
            ran_on = max(1, m["workers"])  # how many of its tasks it ran at once (at most)
            in_process = min(ran_on, len(walls)) <= 1
            overhead = 0.0 if in_process else max(0.0, m["wall_s"] - schedule(walls, ran_on))
            maps.append(MapCost(m["description"], tuple(task_s), cpus, overhead))
        serial = max(0.0, rec["wall_s"] - sum(m["wall_s"] for m in rec["maps"]))
        costs.append(StageCost(name, serial, tuple(maps), rec["wall_s"], rec.get("workers"), bool(rec.get("resumed"))))
    if not costs:
        raise ValueError(f"{stages_dir} holds no stage records of {', '.join(STAGE_ORDER)}.")
    return costs


def _spare_beside_encoders(costs: list[StageCost], workers: int) -> int | None:
    """The workers the encoders' training leaves the fixed-action search in a run on `workers`;
    None where the two run one after the other (no encoders, no search, or no worker to spare)."""
    names = {c.name: c for c in costs}
    if "fixed_action" not in names or "encoders" not in names or workers <= names["encoders"].cpus:
        return None
    return max(1, math.floor(workers - names["encoders"].cpus))


def stage_workers(costs: list[StageCost], name: str, workers: int) -> int:
    """The workers stage `name` has in a run on `workers`: all of them, but for the fixed-action
    search beside the encoders, which has those their training leaves."""
    spare = _spare_beside_encoders(costs, workers) if name == "fixed_action" else None
    return workers if spare is None else spare


def run_seconds(costs: list[StageCost], workers: int) -> float:
    """The run's wall seconds on `workers`: its stages in order, the fixed-action search beside the encoders."""
    seconds = {c.name: c.seconds(stage_workers(costs, c.name, workers)) for c in costs}
    if _spare_beside_encoders(costs, workers) is not None:
        beside = max(seconds.pop("fixed_action"), seconds.pop("encoders"))
        return beside + sum(seconds.values())
    return sum(seconds.values())


def _maps(out: Path) -> list[dict]:
    return [m for name in STAGE_ORDER if (p := Path(out) / "stages" / f"{name}.json").exists()
            for m in json.loads(p.read_text()).get("maps", [])]


def plan_run(out: str | Path, workers: tuple[int, ...] = DEFAULT_WORKERS, durations: str = "cpu") -> dict:
    """Predicted wall seconds of the run at `out` on each worker count, per stage and in total.

    Beside each stage: what it measured (and on how many workers), its serial part, its
    task count and CPU seconds, and its floor (N unbounded).
    """
    if not workers or min(workers) < 1:
        raise ValueError(f"workers={workers}: give one or more worker counts >= 1.")
    costs = stage_costs(out, durations)
    stages = {}
    for c in costs:
        on = {str(n): stage_workers(costs, c.name, n) for n in workers}
        stages[c.name] = {
            "measured_s": c.measured_wall_s, "measured_workers": c.measured_workers, "resumed": c.resumed,
            "serial_s": c.serial_s, "tasks": sum(len(m.task_s) for m in c.maps),
            "task_s": sum(sum(m.task_s) for m in c.maps), "floor_s": c.floor_s(),
            "predicted_s": {str(n): c.seconds(on[str(n)]) for n in workers}}
    total = {str(n): run_seconds(costs, n) for n in workers}
    walls = sum(sum(w or 0.0 for w in m["task_wall_s"]) for m in _maps(out))
    cpus = sum(sum(c or 0.0 for c in m["task_cpu_s"]) for m in _maps(out))
    return {"out": str(out), "durations": durations, "workers": list(workers), "stages": stages,
            # 1 when every task had a core to itself; 2 when tasks ran at half speed (a busy machine)
            "task_wall_over_cpu": walls / cpus if cpus else None,
            "predicted_total_s": total, "measured_total_s": sum(s["measured_s"] for s in stages.values()),
            "floor_total_s": sum(s["floor_s"] for s in stages.values()),
            "resumed_stages": [n for n, s in stages.items() if s["resumed"]]}
