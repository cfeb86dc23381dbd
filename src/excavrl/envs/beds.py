"""Settling the bed strips a batch of episodes needs before the episodes start."""

from __future__ import annotations

from collections.abc import Iterable

from ..runtime.parallel import run_tasks
from ..scene.beds import get_strip, strip_path
from ..terrains import get_terrain
from .config import PenetrationConfig


def _settle_strip(task: tuple) -> int:
    terrain, strip = task
    get_strip(get_terrain(terrain), PenetrationConfig(terrain=terrain).scene, strip)
    return strip


def uncached_strips(episodes: Iterable[tuple[str, int]], split: str = "training") -> list[tuple[str, int]]:
    """The (terrain, strip) pairs the (terrain, seed) episodes on `split` reset onto that
    are not cached yet, sorted; continuum terrains have none."""
    todo = set()
    for terrain, seed in episodes:
        spec = get_terrain(terrain)
        if spec.model != "particles":
            continue
        cfg = PenetrationConfig(terrain=terrain)
        strip = cfg.bed_for_seed(seed, split) // cfg.scene.strip_beds
        if not strip_path(spec, cfg.scene, strip).exists():
            todo.add((terrain, strip))
    return sorted(todo)


def settle_strips(strips: Iterable[tuple[str, int]]) -> None:
    """Settle (terrain, strip) pairs one after another in this process, without a progress
    bar: the target of a background process that settles beds while other work runs."""
    for task in strips:
        _settle_strip(task)


def prepare_beds(episodes: Iterable[tuple[str, int]], workers: int, split: str = "training",
                 start_method: str = "fork") -> int:
    """Settle the uncached strips that the (terrain, seed) episodes on `split` reset onto, one
    strip per task, before the episodes start; returns how many were settled.

    Without it, two workers whose first episodes share a strip meet at its lock: one
    settles it while the other waits, idle (tens of seconds per strip on a particle terrain).
    """
    todo = uncached_strips(episodes, split)
    run_tasks(_settle_strip, todo, workers, "settling bed strips", start_method=start_method)
    return len(todo)
