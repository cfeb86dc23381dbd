"""Reproductions as config files: `excavrl reproduce --config FILE.toml --set key=value`.

A config file holds the fields of `ReproduceConfig` at its top level, and optionally user
terrains as `[terrains.<id>]` tables with the fields of `TerrainSpec` (its `name` is the
table's id). The shipped presets are such files (`experiments/presets/*.toml`), so a user
copies one and edits it. `--set key=value` overrides a top-level field, the value written
as in TOML (`--set eval_trials=20`, `--set 'held_out_terrains=["red_mulch"]'`); a bare
word is a string.

User terrains are registered here and named in the environment variable
`EXCAVRL_TERRAINS` (JSON), which `excavrl.terrains` reads on import: worker processes,
however started (fork, forkserver, Ray on this machine), know them too.
"""

from __future__ import annotations

import dataclasses
import json
import os
import tomllib
from pathlib import Path

from ..terrains import TerrainSpec, register
from ..terrains.catalog import HELD_OUT_TERRAINS, TRAINING_TERRAINS

PRESETS_DIR = Path(__file__).resolve().parent / "presets"
TERRAINS_ENV = "EXCAVRL_TERRAINS"
BUILT_IN = TRAINING_TERRAINS + HELD_OUT_TERRAINS


def _field_names(cls) -> list[str]:
    return [f.name for f in dataclasses.fields(cls)]


def parse_override(text: str) -> tuple[str, object]:
    """`key=value` with value in TOML syntax (a bare word is a string)."""
    key, sep, value = text.partition("=")
    key = key.strip()
    if not sep or not key:
        raise ValueError(f"--set {text!r}: write it as KEY=VALUE, e.g. --set eval_trials=20.")
    try:
        return key, tomllib.loads(f"v = {value}")["v"]
    except tomllib.TOMLDecodeError:
        return key, value.strip()


def register_user_terrains(tables: dict) -> list[str]:
    """Register `[terrains.<id>]` tables as TerrainSpecs here and, through EXCAVRL_TERRAINS, in
    every worker process; returns their ids."""
    known = _field_names(TerrainSpec)
    specs = []
    for name, fields in tables.items():
        if name in BUILT_IN:
            raise ValueError(f"[terrains.{name}]: {name!r} is a built-in terrain; give yours another id "
                             f"(built in: {', '.join(BUILT_IN)}).")
        bad = sorted(set(fields) - set(known) - {"name"})
        if bad:
            raise ValueError(f"[terrains.{name}]: unknown field(s) {', '.join(bad)}; a terrain takes the fields "
                             f"of TerrainSpec: {', '.join(known)}.")
        values = {k: tuple(v) if isinstance(v, list) else v for k, v in fields.items()}
        values["name"] = name
        specs.append(TerrainSpec(**values))  # validates, naming the field at fault
    current = json.loads(os.environ.get(TERRAINS_ENV, "[]"))
    ours = {s.name for s in specs}
    os.environ[TERRAINS_ENV] = json.dumps([d for d in current if d["name"] not in ours]
                                          + [dataclasses.asdict(s) for s in specs])
    for s in specs:
        register(s, replace=True)
    return [s.name for s in specs]


def load_config(path: str | Path, overrides: list[str] | tuple[str, ...] = ()):
    """The ReproduceConfig a TOML file (plus `--set` overrides) describes, its user terrains
    registered first. Errors name the file, the key and the fix."""
    from .reproduce import ReproduceConfig

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such config file. Start from a shipped preset: "
                                f"{', '.join(str(p) for p in sorted(PRESETS_DIR.glob('*.toml')))}.")
    try:
        data = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise ValueError(f"{path}: not valid TOML ({exc}).") from None
    register_user_terrains(data.pop("terrains", {}))
    for text in overrides:
        key, value = parse_override(text)
        data[key] = value
    known = _field_names(ReproduceConfig)
    bad = sorted(set(data) - set(known))
    if bad:
        raise ValueError(f"{path}: unknown key(s) {', '.join(bad)}; valid keys: {', '.join(known)}, "
                         "and [terrains.<id>] tables.")
    try:
        return ReproduceConfig(**data)
    except TypeError as exc:  # a required key missing
        raise ValueError(f"{path}: {exc}; every key of ReproduceConfig without a default is required.") from None


def preset_path(name: str) -> Path:
    return PRESETS_DIR / f"{name}.toml"
