"""A reproduction's settings: `ReproduceConfig`, the shipped presets, and config files
(`excavrl reproduce --config FILE.toml --set key=value`).

A config file holds the fields of `ReproduceConfig` at its top level, and optionally user
terrains as `[terrains.<id>]` tables with the fields of `TerrainSpec` (its `name` is the
table's id). The shipped presets are such files (`pipeline/presets/*.toml`), so a user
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
from dataclasses import dataclass
from pathlib import Path

from ..report.tables import METHODS
from ..terrains import TerrainSpec, get_terrain, register
from ..terrains.catalog import HELD_OUT_TERRAINS, TRAINING_TERRAINS

PRESETS_DIR = Path(__file__).resolve().parent / "presets"
TERRAINS_ENV = "EXCAVRL_TERRAINS"
BUILT_IN = TRAINING_TERRAINS + HELD_OUT_TERRAINS


@dataclass(frozen=True)
class ReproduceConfig:
    """Everything a reproduction depends on (saved as `<out>/config.json`)."""

    preset: str
    training_terrains: tuple[str, ...]
    held_out_terrains: tuple[str, ...]
    scripted_episodes: int  # per training terrain (paper: 100)
    teleop_episodes: int  # per training terrain (paper: 20)
    demo_k: int  # scripted demos combined into z_demo at test time (paper: 10)
    train_seeds: tuple[int, ...]  # one policy of each kind per seed (paper preset: 3)
    encoder_steps: int  # gradient steps of each VAE
    iql_steps: int  # offline IQL updates per policy
    bc_steps: int  # BC updates per policy
    finetune_rounds: int  # one online episode per round (paper: 20 episodes, ~1500 transitions)
    eval_trials: int  # trials per cell and training seed (paper: 10)
    filmstrips: bool = True
    data_seed: int = 0
    # Torch threads of each training and fine-tuning job. The weights depend on it (a
    # matmul split over more threads sums in another order), so it is a setting of the run,
    # not of the machine: the same on 2 cores or 128, on the local pool or Ray. One thread
    # per job is also the fastest use of the cores while jobs outnumber them.
    torch_threads: int = 1
    # The fixed-action baseline's grid search (pipeline.fixed_action): values per searched
    # parameter (levels^2 x 3 candidates) and episodes per candidate, on training beds.
    fixed_action_levels: int = 3
    fixed_action_episodes: int = 1
    # The demo encoder (learning.encoders): z_demo's size and what its decoder predicts
    # (DEMO_DECODERS); the paper's 5 and next context by default.
    z_demo_dim: int = 5
    demo_decoder: str = "next_context"
    # Policies retrained with one thing taken away (learning.ablations), evaluated beside the full ones.
    ablations: tuple[str, ...] = ()
    # The methods evaluated (METHODS). The stages compute only what these need (no fine-tuning
    # without a fine-tuned method, no search without "fixed_action"); a claim whose methods are
    # left out is "not measured".
    methods: tuple[str, ...] = METHODS
    # A data folder (docs/data.md's layout) whose staged episodes the data stage copies in
    # before simulating: those of this config's seeds recorded with the current physics and
    # demonstrators (a relative path in a config file is relative to that file's folder).
    demonstrations_from: str = ""

    def __post_init__(self) -> None:
        from ..learning.ablations import get_ablation
        from ..learning.encoders import DEMO_DECODERS

        for name in ("training_terrains", "held_out_terrains", "train_seeds", "ablations", "methods"):
            object.__setattr__(self, name, tuple(getattr(self, name)))
        for name in self.ablations:
            a = get_ablation(name)  # unknown names fail here, naming the valid ones
            if not a.trains and a.kind not in self.methods:
                raise ValueError(f"ReproduceConfig.ablations: {name!r} runs the {a.kind!r} policy's weights, "
                                 f"so methods must include {a.kind!r} (methods={list(self.methods)}).")
            if a.z_demo == "other_terrain" and len(self.training_terrains) < 2:
                raise ValueError(f"ReproduceConfig.ablations: {name!r} gives each terrain another training "
                                 f"terrain's z_demo, so it needs two or more training terrains "
                                 f"(training_terrains={list(self.training_terrains)}).")
        for t in self.training_terrains + self.held_out_terrains:
            get_terrain(t)  # unknown ids fail here, naming the valid ones
        if not self.training_terrains:
            raise ValueError("ReproduceConfig.training_terrains is empty: name at least one terrain.")
        bad = [m for m in self.methods if m not in METHODS]
        if bad or not self.methods:
            raise ValueError(f"ReproduceConfig.methods={list(self.methods)}: "
                             + (f"unknown method(s) {', '.join(map(repr, bad))}" if bad else "empty")
                             + f"; valid: {', '.join(METHODS)}.")
        if set(self.training_terrains) & set(self.held_out_terrains):
            raise ValueError("ReproduceConfig: a terrain cannot be both a training and a held-out terrain.")
        if self.demo_decoder not in DEMO_DECODERS:
            raise ValueError(f"ReproduceConfig.demo_decoder={self.demo_decoder!r}: valid: {', '.join(DEMO_DECODERS)}.")
        for name in ("scripted_episodes", "demo_k", "eval_trials", "finetune_rounds", "torch_threads",
                     "fixed_action_levels", "fixed_action_episodes", "z_demo_dim"):
            if getattr(self, name) < 1:
                raise ValueError(f"ReproduceConfig.{name}={getattr(self, name)} must be >= 1.")
        for name in ("teleop_episodes", "encoder_steps", "iql_steps", "bc_steps"):
            if getattr(self, name) < 0:
                raise ValueError(f"ReproduceConfig.{name}={getattr(self, name)} must be >= 0.")
        if not self.train_seeds or min(self.train_seeds) < 0:
            raise ValueError(f"ReproduceConfig.train_seeds={self.train_seeds}: give one or more seeds >= 0.")
        if self.demo_k > self.scripted_episodes:
            raise ValueError(f"ReproduceConfig.demo_k={self.demo_k} exceeds scripted_episodes="
                             f"{self.scripted_episodes}: z_demo needs that many scripted demos per terrain.")

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


def preset_names() -> tuple[str, ...]:
    """The shipped presets, one TOML file each in `pipeline/presets/`: the files a user copies."""
    return tuple(sorted(p.stem for p in PRESETS_DIR.glob("*.toml")))


def preset(name: str) -> ReproduceConfig:
    """The shipped preset `name` (`preset_names()`)."""
    if name not in preset_names():
        raise ValueError(f"Unknown preset {name!r}; valid: {', '.join(preset_names())}.")
    return load_config(preset_path(name))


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


def register_terrain_file(path: str | Path) -> list[str]:
    """Validate and register the `[terrains.<id>]` tables of a TOML file (`excavrl terrains --spec`);
    returns their ids. Errors name the file and the fix."""
    path = Path(path)
    try:
        tables = tomllib.loads(path.read_text()).get("terrains", {})
        if not tables:
            raise ValueError("it has no [terrains.<id>] table: write one per terrain, with the fields of "
                             "TerrainSpec (docs/physics.md, 'Terrains').")
        return register_user_terrains(tables)
    except FileNotFoundError:
        raise FileNotFoundError(f"{path}: no such terrain file.") from None
    except (ValueError, TypeError, tomllib.TOMLDecodeError) as exc:
        raise ValueError(f"{path}: {exc}") from None


def load_config(path: str | Path, overrides: list[str] | tuple[str, ...] = ()):
    """The ReproduceConfig a TOML file (plus `--set` overrides) describes, its user terrains
    registered first. Errors name the file, the key and the fix."""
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
    if isinstance(data.get("demonstrations_from"), str) and data["demonstrations_from"]:
        data["demonstrations_from"] = str((path.parent / data["demonstrations_from"]).resolve())
    try:
        return ReproduceConfig(**data)
    except TypeError as exc:  # a required key missing
        raise ValueError(f"{path}: {exc}; every key of ReproduceConfig without a default is required.") from None


def preset_path(name: str) -> Path:
    """The TOML file of the shipped preset `name`."""
    return PRESETS_DIR / f"{name}.toml"

