"""Checkpoints: tensors in safetensors, everything else in JSON; no pickle anywhere.

A checkpoint is a folder with two files:

* `model.safetensors`: network weights ("<module>.<param>"), optimiser state tensors
  ("optim.<name>.<param index>.<key>", e.g. exp_avg, exp_avg_sq, step) and extra
  tensors such as the batch sampler's RNG state ("rng.sampler").
* `meta.json`: format version, algorithm, observation/action layout (dims and channel
  names), normalisation statistics, step counters, the LR schedule and its state, the
  optimisers' hyperparameters (param_groups), the encoder fingerprint, configs and the
  package versions.

The folder is written under a temporary name, each file fsynced, then renamed into
place, so a killed process leaves either the complete checkpoint or none (and the
previous one stays). Training runs keep theirs as `checkpoints/step_<N>/`, the newest
`keep` of them.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import uuid
from importlib import metadata
from pathlib import Path
from typing import Any

import torch
from safetensors.torch import load_file, save_file

from ..runtime import provenance
from ..runtime.files import fsync_dir, fsync_tree

FORMAT_VERSION = 1
WEIGHTS_FILE = "model.safetensors"
META_FILE = "meta.json"
_STEP_DIR = re.compile(r"^step_(\d+)$")


class CheckpointError(ValueError):
    """A checkpoint is missing, unreadable, or not what the caller expects."""


def versions() -> dict:
    """The project's provenance versions plus the learning stack's."""
    out = provenance.versions()
    for pkg in ("torch", "safetensors"):
        try:
            out[pkg] = metadata.version(pkg)
        except metadata.PackageNotFoundError:
            out[pkg] = None
    return out


# --- module and optimiser state <-> flat tensors + JSON -------------------------------------

def module_tensors(modules: dict[str, torch.nn.Module]) -> dict[str, torch.Tensor]:
    return {f"{name}.{k}": v.detach().contiguous().clone() for name, m in modules.items()
            for k, v in m.state_dict().items()}


def load_modules(modules: dict[str, torch.nn.Module], tensors: dict[str, torch.Tensor], where: str) -> None:
    for name, m in modules.items():
        prefix = f"{name}."
        state = {k[len(prefix):]: v for k, v in tensors.items() if k.startswith(prefix)}
        try:
            m.load_state_dict(state, strict=True)
        except RuntimeError as exc:
            raise CheckpointError(f"{where}: the weights of {name!r} do not fit this network ({exc}).") from exc


def optimizer_state(optimizers: dict[str, torch.optim.Optimizer]) -> tuple[dict[str, torch.Tensor], dict]:
    """Optimiser state as tensors plus JSON (param_groups, and any non-tensor per-parameter state)."""
    tensors: dict[str, torch.Tensor] = {}
    groups: dict[str, Any] = {}
    for name, opt in optimizers.items():
        sd = opt.state_dict()
        scalars: dict[str, dict] = {}
        for idx, state in sd["state"].items():
            for key, value in state.items():
                if isinstance(value, torch.Tensor):
                    tensors[f"optim.{name}.{idx}.{key}"] = value.detach().contiguous().clone()
                else:
                    scalars.setdefault(str(idx), {})[key] = value
        groups[name] = {"param_groups": sd["param_groups"], "scalar_state": scalars}
    return tensors, json.loads(json.dumps(groups))  # tuples -> lists, as JSON will hold them


def load_optimizers(optimizers: dict[str, torch.optim.Optimizer], tensors: dict[str, torch.Tensor],
                    groups: dict, where: str) -> None:
    for name, opt in optimizers.items():
        if name not in groups:
            raise CheckpointError(f"{where}: no optimiser state for {name!r}.")
        state: dict[int, dict] = {}
        prefix = f"optim.{name}."
        for key, value in tensors.items():
            if key.startswith(prefix):
                idx, field = key[len(prefix):].split(".", 1)
                state.setdefault(int(idx), {})[field] = value
        for idx, scalars in groups[name]["scalar_state"].items():
            state.setdefault(int(idx), {}).update(scalars)
        param_groups = []
        for g in groups[name]["param_groups"]:
            g = dict(g)
            if "betas" in g:
                g["betas"] = tuple(g["betas"])
            param_groups.append(g)
        try:
            opt.load_state_dict({"state": state, "param_groups": param_groups})
        except (ValueError, KeyError) as exc:
            raise CheckpointError(f"{where}: the optimiser state of {name!r} does not fit ({exc}).") from exc


# --- files ----------------------------------------------------------------------------------

def write_checkpoint(path: str | Path, tensors: dict[str, torch.Tensor], meta: dict) -> Path:
    """Write the folder `path` atomically (temporary folder, fsync, rename)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    bad = [k for k, t in tensors.items() if t.is_floating_point() and not bool(torch.isfinite(t).all())]
    if bad:
        raise CheckpointError(f"{path}: refusing to write non-finite tensors ({', '.join(bad[:5])}).")
    meta = {"format_version": FORMAT_VERSION, **meta, "versions": versions()}
    tmp = path.parent / f".{path.name}.{os.getpid()}.{uuid.uuid4().hex[:8]}.tmp"
    tmp.mkdir()  # normal permissions (the umask applies; mkdtemp's 0700 would survive the rename)
    try:
        save_file(tensors, str(tmp / WEIGHTS_FILE))
        with open(tmp / META_FILE, "w") as f:
            json.dump(meta, f, indent=2)
            f.write("\n")
        fsync_tree(tmp)
        if path.exists():
            shutil.rmtree(path)
        os.replace(tmp, path)
        fsync_dir(path.parent)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return path


def read_checkpoint(path: str | Path) -> tuple[dict[str, torch.Tensor], dict]:
    """(tensors, meta) of a checkpoint folder, or of the newest checkpoint of a run folder."""
    path = Path(path)
    if not (path / META_FILE).exists():
        latest = latest_checkpoint(path)
        if latest is None:
            raise CheckpointError(f"{path}: no checkpoint here (expected {META_FILE} and {WEIGHTS_FILE}, "
                                  "or a run folder with checkpoints/step_<N>/).")
        path = latest
    try:
        with open(path / META_FILE) as f:
            meta = json.load(f)
        tensors = load_file(str(path / WEIGHTS_FILE))
    except (OSError, ValueError) as exc:
        raise CheckpointError(f"{path}: not a readable checkpoint ({exc}).") from exc
    if meta.get("format_version") != FORMAT_VERSION:
        raise CheckpointError(f"{path}: checkpoint format {meta.get('format_version')}, this excavrl reads "
                              f"{FORMAT_VERSION}.")
    meta["path"] = str(path)
    return tensors, meta


def step_dir(run_dir: str | Path, step: int) -> Path:
    return Path(run_dir) / "checkpoints" / f"step_{step:08d}"


def checkpoints(run_dir: str | Path) -> list[tuple[int, Path]]:
    """Complete checkpoints of a run, oldest first."""
    root = Path(run_dir) / "checkpoints"
    if not root.is_dir():
        return []
    found = []
    for p in root.iterdir():
        m = _STEP_DIR.match(p.name)
        if m and (p / META_FILE).is_file() and (p / WEIGHTS_FILE).is_file():
            found.append((int(m.group(1)), p))
    return sorted(found)


def latest_checkpoint(run_dir: str | Path) -> Path | None:
    found = checkpoints(run_dir)
    return found[-1][1] if found else None


def save_run_checkpoint(run_dir: str | Path, step: int, tensors: dict[str, torch.Tensor], meta: dict,
                        keep: int = 2) -> Path:
    """Write checkpoints/step_<step>/ and delete all but the newest `keep`."""
    path = write_checkpoint(step_dir(run_dir, step), tensors, meta)
    for _, old in checkpoints(run_dir)[:-keep]:
        shutil.rmtree(old, ignore_errors=True)
    return path


def check_layout(meta: dict, expected: dict[str, Any], where: str) -> None:
    """CheckpointError naming every field of `expected` whose checkpoint value differs."""
    wrong = []
    for field, want in expected.items():
        seen = meta.get(field)
        if isinstance(want, tuple):
            seen = tuple(seen) if isinstance(seen, list) else seen
        if seen != want:
            wrong.append(f"field {field!r} is {seen!r}, expected {want!r}")
    if wrong:
        raise CheckpointError(f"{where}: checkpoint layout differs: " + "; ".join(wrong) + ". Load it with the "
                              "encoders and data it was trained with, or train a new one.")
