"""Checks of the counts, seeds and output paths a command is given, run before any work starts.

A command that fails on its input after an hour of simulation, or after writing half its
outputs, loses the user's time; these raise a ValueError that names the option, the value
seen and the valid range, and write nothing.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

from .seeds import SEED_RANGE_WIDTH

# The largest count of episodes or trials a command accepts: each use of the testbed draws its
# env seeds from a range this wide (`runtime.seeds`), so more would run into the next range.
MAX_EPISODES = SEED_RANGE_WIDTH
# The largest count of gradient updates: 100 times the 1M of the reference IQL's runs.
MAX_UPDATES = 100_000_000
# The most worker processes or threads one command starts: more than a single host has CPUs.
MAX_WORKERS = 4096
# Seeds feed numpy's SeedSequence, gymnasium's reset and torch.manual_seed; 0..2**32-1 is
# the range every one of them accepts.
MAX_SEED = 2**32 - 1


def count(value: int, option: str, low: int = 1, high: int = MAX_EPISODES) -> int:
    """`value` if `low <= value <= high`; else a ValueError naming `option` (e.g. '--episodes')."""
    if not low <= value <= high:
        raise ValueError(f"{option} {value}: give a whole number from {low} to {high:,}.")
    return value


def workers(value: int, option: str = "--workers") -> int:
    """A worker count where 0 means the default (the CPUs this process may use)."""
    if not 0 <= value <= MAX_WORKERS:
        raise ValueError(f"{option} {value}: give 1 or more workers, or 0 for one per CPU this process may use.")
    return value


def seed(value: int, option: str = "--seed") -> int:
    if not 0 <= value <= MAX_SEED:
        raise ValueError(f"{option} {value}: give a seed from 0 to {MAX_SEED:,}.")
    return value


def named_fields(text: str, option: str, example: str, reserved: tuple[str, ...] = ()) -> tuple[str, dict]:
    """(NAME, fields) from 'NAME=JSON' (a study's variant of a dataclass's fields), or a ValueError
    naming `option`, the text and a correct `example`."""
    name, sep, fields = text.partition("=")
    try:
        value = json.loads(fields) if sep else None
    except json.JSONDecodeError as exc:
        raise ValueError(f"{option} {text!r}: the part after '=' is not JSON ({exc}); e.g. {example}") from None
    if not sep or not name or name in reserved or not isinstance(value, dict):
        taken = f" (NAME not {', '.join(map(repr, reserved))})" if reserved else ""
        raise ValueError(f"{option} {text!r}: write NAME=JSON{taken}, the JSON an object of fields; e.g. {example}")
    return name, value


def _first_existing(path: Path) -> Path:
    while not path.exists() and path != path.parent:
        path = path.parent
    return path


def output_file(path: str | os.PathLike | None, option: str) -> Path | None:
    """`path` if a file can be written there (its folder may not exist yet): not a folder, no
    file where a folder of it must go, and the nearest existing folder writable. None passes."""
    if path is None:
        return None
    p = Path(path).expanduser()
    if p.is_dir():
        raise ValueError(f"{option} {p}: is a folder; give a file name (e.g. {p / 'report.json'}).")
    return _writable_parent(p, option)


def output_folder(path: str | os.PathLike, option: str) -> Path:
    """`path` if it is, or can become, a writable folder (an existing one is resumed or filled)."""
    p = Path(path).expanduser()
    if p.exists() and not p.is_dir():
        raise ValueError(f"{option} {p}: is a file; give a folder (new or one this command made before).")
    if p.is_dir():
        if not os.access(p, os.W_OK | os.X_OK):
            raise ValueError(f"{option} {p}: the folder is not writable; give another folder or fix its "
                             "permissions.")
        return p
    return _writable_parent(p, option)


def _writable_parent(p: Path, option: str) -> Path:
    base = _first_existing(p.parent.absolute())
    if not base.is_dir():
        raise ValueError(f"{option} {p}: {base} is a file, so no folder can be made there; give another path.")
    if not os.access(base, os.W_OK | os.X_OK):
        raise ValueError(f"{option} {p}: {base} is not writable; give a path in a folder you may write to.")
    return p
