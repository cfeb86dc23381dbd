"""Atomic file writes, damaged files kept aside, short content hashes: the one implementation
every layer uses.

A write goes to a unique temporary name in the target's folder, is flushed to disk
(fsync), then renamed over the target (`os.replace`): a kill or a full disk never leaves
half a file under the target's name, and a reader sees the old file or the new one. The
temporary file is created with normal permissions (the umask applies): `tempfile.mkstemp`
would create it 0600, and the mode would survive the rename.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import uuid
from collections.abc import Iterator
from pathlib import Path
from typing import BinaryIO

SHORT_HASH_CHARS = 16  # hex digits of a short hash (64 bits: no collision among a project's keys)


@contextlib.contextmanager
def atomic_open(path: str | Path) -> Iterator[BinaryIO]:
    """Open a binary file to write `path` atomically: on a clean exit the bytes are fsynced and
    renamed over `path`; on an exception the temporary file is removed and `path` is untouched.

    For writers that need a file object (`np.savez(f, ...)`); `write_atomic` for bytes in hand.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.parent / f".{path.name}.{os.getpid()}.{uuid.uuid4().hex[:8]}.tmp"
    try:
        with open(tmp, "xb") as f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    fsync_dir(path.parent)


def write_atomic(path: str | Path, data: str | bytes) -> Path:
    """Write text (UTF-8) or bytes to `path` atomically (see the module docstring); returns `path`."""
    if not isinstance(data, str | bytes):
        raise TypeError(f"write_atomic writes str or bytes, not {type(data).__name__}.")
    path = Path(path)
    with atomic_open(path) as f:
        f.write(data.encode() if isinstance(data, str) else data)
    return path


def write_json_atomic(path: str | Path, payload: dict) -> Path:
    """Write `payload` as indented JSON atomically (numpy scalars and arrays become numbers and lists)."""
    return write_atomic(path, json.dumps(payload, indent=2, default=_json_default) + "\n")


def fsync_dir(folder: str | Path) -> None:
    """Flush a folder's entries (a rename in it) to disk; a no-op where folders cannot be opened."""
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:  # pragma: no cover - e.g. Windows
        return
    try:
        os.fsync(fd)
    except OSError:  # pragma: no cover - a filesystem without directory fsync
        pass
    finally:
        os.close(fd)


def fsync_tree(folder: str | Path) -> None:
    """Flush every file directly in `folder`, then the folder itself."""
    for path in Path(folder).iterdir():
        if path.is_file():
            with open(path, "rb") as f:
                os.fsync(f.fileno())
    fsync_dir(folder)


def move_aside(path: str | Path, name: str | None = None) -> Path:
    """Rename a damaged file or folder to `<name>.corrupt` beside it (`<name>.corrupt-2`, -3, ...
    when taken: an earlier one is never overwritten); `name` defaults to the path's own. Returns
    the new path. Damaged files are kept for inspection this way, never deleted."""
    path = Path(path)
    base = path.parent / f"{name or path.name}.corrupt"
    aside, n = base, 1
    while aside.exists() or aside.is_symlink():
        n += 1
        aside = base.with_name(f"{base.name}-{n}")
    os.rename(path, aside)
    fsync_dir(path.parent)
    return aside


class DamagedFileWarning(UserWarning):
    """A file excavrl reads back was unreadable; it was set aside and what it recorded is redone."""


def read_json_record(path: str | Path, keep_aside: bool = True,
                     warning: type[Warning] = DamagedFileWarning) -> dict | None:
    """The JSON object in `path`; None when it is missing, or damaged (truncated, not JSON, not an
    object): then a `warning` names it and, with `keep_aside`, it is moved to `<name>.corrupt`.
    For records whose loss only means redoing what they record."""
    import warnings

    path = Path(path)
    if not path.exists():
        return None
    try:
        record = json.loads(path.read_bytes())
        if not isinstance(record, dict):
            raise ValueError(f"a JSON {type(record).__name__}, expected an object")
    except (OSError, ValueError) as exc:
        where = f"; moved it aside to {move_aside(path)}" if keep_aside else ""
        warnings.warn(f"{path} is unreadable ({type(exc).__name__}: {exc}){where}; what it recorded is done "
                      "again.", warning, stacklevel=2)
        return None
    return record


def short_hash(*parts: str | bytes) -> str:
    """The first 16 hex digits of the sha256 of the parts in order (text as UTF-8).

    Equal to `hashlib.sha256(b"".join(parts)).hexdigest()[:16]`: names a config, a dataset
    or a set of weights in cache keys, job keys and fingerprints.
    """
    h = hashlib.sha256()
    for p in parts:
        h.update(p.encode() if isinstance(p, str) else p)
    return h.hexdigest()[:SHORT_HASH_CHARS]


def _json_default(obj):
    try:
        import numpy as np

        if isinstance(obj, np.generic):
            return obj.item()
        if isinstance(obj, np.ndarray):
            return obj.tolist()
    except ImportError:  # pragma: no cover
        pass
    raise TypeError(f"{type(obj).__name__} is not JSON serialisable")


def require_path(path: str | Path, option: str, fix: str) -> Path:
    """`path` if it exists; else a FileNotFoundError naming the option, the path and the fix."""
    p = Path(path).expanduser()
    if not p.exists():
        raise FileNotFoundError(f"{option} {p}: no such file or folder. {fix}")
    return p
