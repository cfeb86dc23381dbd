"""Versions and configs written beside every result, and atomic file writes."""

from __future__ import annotations

import json
import os
import platform
import subprocess
import uuid
from importlib import metadata
from pathlib import Path


def versions() -> dict:
    out = {"python": platform.python_version(), "platform": platform.platform()}
    for pkg in ("excavrl", "mujoco", "gymnasium", "numpy"):
        try:
            out[pkg] = metadata.version(pkg)
        except metadata.PackageNotFoundError:
            out[pkg] = None
    try:
        out["git_commit"] = subprocess.run(
            ["git", "rev-parse", "HEAD"], capture_output=True, text=True, timeout=5,
            cwd=Path(__file__).resolve().parent).stdout.strip() or None
    except (OSError, subprocess.SubprocessError):
        out["git_commit"] = None
    return out


def write_atomic(path: str | Path, data: str | bytes, fsync: bool = False) -> Path:
    """Write text or bytes to a unique temporary name beside `path`, then rename over it.

    A kill never leaves half a file under `path`. The temporary file is opened with
    normal permissions (the umask applies; mkstemp's 0600 would survive the rename).
    `fsync` forces the bytes to disk before the rename (committed episodes).
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.parent / f".{path.name}.{os.getpid()}.{uuid.uuid4().hex[:8]}.tmp"
    try:
        with open(tmp, "xb") as f:
            f.write(data.encode() if isinstance(data, str) else data)
            if fsync:
                f.flush()
                os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return path


def write_json_atomic(path: str | Path, payload: dict) -> Path:
    """Write JSON atomically (see `write_atomic`)."""
    return write_atomic(path, json.dumps(payload, indent=2, default=_default) + "\n")


def _default(obj):
    try:
        import numpy as np

        if isinstance(obj, np.generic):
            return obj.item()
        if isinstance(obj, np.ndarray):
            return obj.tolist()
    except ImportError:  # pragma: no cover
        pass
    raise TypeError(f"{type(obj).__name__} is not JSON serialisable")
