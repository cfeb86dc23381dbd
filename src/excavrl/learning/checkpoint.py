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
previous one stays); the temporary folder it may leave (`.<name>.<pid>.<token>.tmp`) is
removed by the next run (`remove_leftovers`). Training runs keep theirs as
`checkpoints/step_<N>/`, the newest `keep` of them.

Every read is verified (`read_checkpoint`): meta.json parses; the sha256 of
model.safetensors is the `weights_sha256` meta.json records; its header reads; its
tensors have the names, dtypes and shapes meta.json lists (`tensors`); the observation
and action layout is consistent (dims, names, normalisation statistics). A damaged
checkpoint is a `DamagedCheckpointError` naming the file, what is wrong and the remedy;
a resumed run moves it aside (`<name>.corrupt`) and falls back to the newest intact one
(`resume_checkpoint`).
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import shutil
import uuid
import warnings
from pathlib import Path
from typing import Any

import torch
from safetensors import SafetensorError
from safetensors.torch import load as load_tensors
from safetensors.torch import save_file

from ..runtime import provenance
from ..runtime.files import fsync_dir, fsync_tree, move_aside

FORMAT_VERSION = 1
WEIGHTS_FILE = "model.safetensors"
META_FILE = "meta.json"
_STEP_DIR = re.compile(r"^step_(\d+)$")
_TMP_DIR = re.compile(r"^\.(?P<name>.+)\.(?P<pid>\d+)\.[0-9a-f]{8}\.tmp$")  # write_checkpoint's


class CheckpointError(ValueError):
    """A checkpoint is missing, unreadable, or not what the caller expects."""


class DamagedCheckpointError(CheckpointError):
    """A checkpoint's files are unreadable or disagree with each other (truncated, overwritten, edited)."""


class CheckpointWarning(UserWarning):
    """A damaged checkpoint was moved aside, or an unfinished write's leftover removed."""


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
    """Write the folder `path` atomically (temporary folder, fsync, rename).

    meta.json records the sha256 of model.safetensors (`weights_sha256`) and every
    tensor's dtype and shape (`tensors`), which `read_checkpoint` checks. A damaged
    checkpoint already at `path` is moved aside (`<name>.corrupt`), an intact one replaced.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    bad = [k for k, t in tensors.items() if t.is_floating_point() and not bool(torch.isfinite(t).all())]
    if bad:
        raise CheckpointError(f"{path}: refusing to write non-finite tensors ({', '.join(bad[:5])}).")
    tmp = path.parent / f".{path.name}.{os.getpid()}.{uuid.uuid4().hex[:8]}.tmp"
    tmp.mkdir()  # normal permissions (the umask applies; mkdtemp's 0700 would survive the rename)
    try:
        save_file(tensors, str(tmp / WEIGHTS_FILE))
        meta = {"format_version": FORMAT_VERSION, **meta, "versions": provenance.versions(),
                "weights_sha256": hashlib.sha256((tmp / WEIGHTS_FILE).read_bytes()).hexdigest(),
                "tensors": _manifest(tensors)}
        with open(tmp / META_FILE, "w") as f:
            json.dump(meta, f, indent=2)
            f.write("\n")
        fsync_tree(tmp)
        if path.exists():
            reason = checkpoint_damage(path)
            if reason is None:
                shutil.rmtree(path)
            else:
                aside = move_aside(path)
                warnings.warn(f"{path} was damaged ({reason}); moved it aside to {aside} and wrote a new one.",
                              CheckpointWarning, stacklevel=2)
        os.replace(tmp, path)
        fsync_dir(path.parent)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return path


def _manifest(tensors: dict[str, torch.Tensor]) -> dict[str, list]:
    """name -> [dtype, shape] of every tensor (what meta.json says model.safetensors holds)."""
    return {k: [str(t.dtype).removeprefix("torch."), list(t.shape)] for k, t in sorted(tensors.items())}


def read_checkpoint(path: str | Path) -> tuple[dict[str, torch.Tensor], dict]:
    """(tensors, meta) of a checkpoint folder, or of the newest checkpoint of a run folder.

    Verified on read (module docstring): a damaged checkpoint is a DamagedCheckpointError
    naming the file, what is wrong, and how to repair or avoid it.
    """
    path = Path(path)
    if not (path / META_FILE).exists():
        latest = latest_checkpoint(path)
        if latest is None:
            raise CheckpointError(f"{path}: no checkpoint here (expected {META_FILE} and {WEIGHTS_FILE}, "
                                  "or a run folder with checkpoints/step_<N>/).")
        path = latest
    try:
        tensors, meta = _read_verified(path)
    except DamagedCheckpointError as exc:
        raise DamagedCheckpointError(f"{exc} {_remedy(path)}") from exc
    meta["path"] = str(path)
    return tensors, meta


def _read_verified(path: Path) -> tuple[dict[str, torch.Tensor], dict]:
    meta_path, weights_path = path / META_FILE, path / WEIGHTS_FILE
    try:
        meta = json.loads(meta_path.read_text())
    except (OSError, ValueError) as exc:
        raise DamagedCheckpointError(f"{meta_path}: unreadable ({type(exc).__name__}: {exc}).") from exc
    if not isinstance(meta, dict):
        raise DamagedCheckpointError(f"{meta_path}: holds a JSON {type(meta).__name__}, expected an object.")
    if meta.get("format_version") != FORMAT_VERSION:
        raise CheckpointError(f"{path}: checkpoint format {meta.get('format_version')}, this excavrl reads "
                              f"{FORMAT_VERSION}.")
    try:
        raw = weights_path.read_bytes()
    except OSError as exc:
        raise DamagedCheckpointError(f"{weights_path}: unreadable ({type(exc).__name__}: {exc}).") from exc
    try:
        tensors = load_tensors(raw)
    except (SafetensorError, ValueError, OSError) as exc:
        raise DamagedCheckpointError(f"{weights_path}: unreadable safetensors ({type(exc).__name__}: "
                                     f"{exc}).") from exc
    recorded = meta.get("weights_sha256")
    if recorded is not None and hashlib.sha256(raw).hexdigest() != recorded:
        raise DamagedCheckpointError(f"{weights_path}: its sha256 is not the weights_sha256 {meta_path} records "
                                     f"({recorded[:16]}...): the file was damaged or replaced.")
    wrong = _layout_damage(meta, tensors)
    if wrong:
        raise DamagedCheckpointError(f"{path}: {meta_path.name} and {weights_path.name} disagree: "
                                     + "; ".join(wrong[:5]) + ("; ..." if len(wrong) > 5 else "") + ".")
    return tensors, meta


def _layout_damage(meta: dict, tensors: dict[str, torch.Tensor]) -> list[str]:
    """What in meta.json contradicts the tensors or itself (the layout fields present)."""
    wrong = []
    listed = meta.get("tensors")
    if isinstance(listed, dict):
        found = _manifest(tensors)
        for name in sorted(set(listed) | set(found)):
            if name not in found:
                wrong.append(f"tensor {name!r} is listed but missing")
            elif name not in listed:
                wrong.append(f"tensor {name!r} is not listed")
            elif list(listed[name]) != found[name]:
                wrong.append(f"tensor {name!r} is {found[name]}, listed as {listed[name]}")
    for dim, names, norm in (("obs_dim", "obs_names", "obs_norm"), ("act_dim", "act_names", "act_norm")):
        if dim in meta and names in meta and meta[dim] != len(meta[names]):
            wrong.append(f"field {dim!r} is {meta[dim]!r} but {names!r} names {len(meta[names])} channels")
        if isinstance(meta.get(norm), dict) and names in meta and len(meta[norm].get("mean", ())) != len(meta[names]):
            wrong.append(f"field {norm!r} holds {len(meta[norm].get('mean', ()))} means for "
                         f"{len(meta[names])} channels")
    return wrong


def _remedy(path: Path) -> str:
    """How to get past a damaged checkpoint at `path`: the run that wrote it, its intact checkpoints."""
    run = path.parent.parent if path.parent.name == "checkpoints" else path.parent
    intact = [str(p) for _, p in reversed(checkpoints(run)) if p != path and checkpoint_damage(p) is None]
    fix = (f"Rerun the command that trained {run} (`excavrl train` or `excavrl train-encoders`, the same options "
           f"and --out {run}): it moves the damaged checkpoint aside and resumes from the newest intact one")
    return fix + (f"; or load an intact checkpoint: {', '.join(intact)}." if intact else ".")


def checkpoint_damage(path: str | Path) -> str | None:
    """What is wrong with the checkpoint folder `path` (None: it reads and verifies)."""
    path = Path(path)
    if not (path / META_FILE).is_file() or not (path / WEIGHTS_FILE).is_file():
        return f"{path} lacks {META_FILE} or {WEIGHTS_FILE}"
    try:
        _read_verified(path)
    except CheckpointError as exc:
        return str(exc)
    return None


def step_dir(run_dir: str | Path, step: int) -> Path:
    return Path(run_dir) / "checkpoints" / f"step_{step:08d}"


def _step_dirs(run_dir: str | Path) -> list[tuple[int, Path]]:
    root = Path(run_dir) / "checkpoints"
    if not root.is_dir():
        return []
    return sorted((int(m.group(1)), p) for p in root.iterdir() if (m := _STEP_DIR.match(p.name)) and p.is_dir())


def checkpoints(run_dir: str | Path) -> list[tuple[int, Path]]:
    """Complete checkpoints of a run (both files present), oldest first."""
    return [(n, p) for n, p in _step_dirs(run_dir) if (p / META_FILE).is_file() and (p / WEIGHTS_FILE).is_file()]


def latest_checkpoint(run_dir: str | Path) -> Path | None:
    found = checkpoints(run_dir)
    return found[-1][1] if found else None


def resume_checkpoint(run_dir: str | Path) -> Path | None:
    """The newest intact checkpoint of a run (None: there is none), for a run to resume from.

    Removes the leftovers of killed writes first (`remove_leftovers`). Every kept
    checkpoint is verified: a damaged one (or one lacking a file) is moved aside to
    `step_<N>.corrupt`, kept, with a CheckpointWarning; the run then continues from the
    newest intact one and, training being deterministic, ends with the same weights. An
    older one is verified too: it is what a later damage would fall back to.
    """
    remove_leftovers(run_dir)
    newest = None
    for _, path in reversed(_step_dirs(run_dir)):
        reason = checkpoint_damage(path)
        if reason is None:
            newest = newest or path
            continue
        aside = move_aside(path)
        then = ("resuming from the newest intact checkpoint before it (or from the start if there is none)"
                if newest is None else f"the run goes on from {newest}")
        warnings.warn(f"The checkpoint {path} is damaged ({reason}); moved it aside to {aside}; {then}.",
                      CheckpointWarning, stacklevel=2)
    return newest


def remove_leftovers(run_dir: str | Path) -> list[Path]:
    """Delete the temporary folders of checkpoint writes that were killed, in `run_dir` and its
    `checkpoints/`; returns them. A write of another live process (its pid in the name) is left."""
    removed = []
    for folder in (Path(run_dir), Path(run_dir) / "checkpoints"):
        if not folder.is_dir():
            continue
        for p in sorted(folder.iterdir()):
            m = _TMP_DIR.match(p.name)
            if m and p.is_dir() and not _writer_alive(int(m.group("pid"))):
                shutil.rmtree(p, ignore_errors=True)
                removed.append(p)
                warnings.warn(f"Removed {p}: the unfinished write of a killed run (the checkpoints before it are "
                              "intact).", CheckpointWarning, stacklevel=2)
    return removed


def _writer_alive(pid: int) -> bool:
    """Whether another process `pid` may still be writing (this process writes nothing when it cleans up)."""
    if pid == os.getpid():
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except OSError:  # it exists, under another user
        return True
    return True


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
