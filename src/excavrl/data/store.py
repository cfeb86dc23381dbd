"""Minari storage of excavrl episodes: the data folder, dataset ids, crash-safe (re)builds.

Layout of a data folder (`default_data_dir()`: `$EXCAVRL_DATA_DIR`, else the user data
folder)::

    <data_dir>/staging/<terrain>/<source>/ep_<key>.npz    committed episodes: the truth
    <data_dir>/minari/                                    a Minari datasets root
        excavrl/<terrain>/<source>-v0/data -> .data-...   one terrain, one source
        excavrl/<terrain>/all-v0/                         every source of a terrain
        excavrl/training/all-v0/                          every source of the training terrains

`MINARI_DATASETS_PATH=<data_dir>/minari` then `minari.load_dataset("excavrl/sand/scripted-v0")`
loads a dataset with plain Minari; `minari.MinariDataset("<data_dir>/minari/<id>/data")`
does without the variable. The key of an episode is its env seed, or for an imported log
`meta["log_key"]`. Episodes are stored in canonical order: terrain (registration order),
source (`SOURCES` order), then key (numbers ascending, then names).

Crash safety: a dataset is written into a hidden sibling folder `.data-<stamp>-<token>`,
flushed, checked, and published by atomically replacing the symbolic link `data` (one
rename): at every instant `data` resolves to a complete dataset, the old one or the new
one. Builders of one dataset exclude each other with a lock file; a build killed midway
leaves a hidden folder that the next build deletes. On a filesystem without symbolic
links `data` is a real folder and the swap takes two renames (for that instant the
dataset is missing, never half-written). An incremental update (`sync_dataset`) copies
the current files into a new hidden folder, appends there and publishes the same way.

Damage: every read checks a dataset's files against its metadata.json (`dataset_damage`).
`sync_dataset` moves a damaged dataset aside to `<id>/data.corrupt` (kept) and rebuilds it
from staging (a DatasetRepairWarning); `open_dataset` and `load_episodes` raise
DamagedDatasetError naming the file and the command that rebuilds it. A staged file that
does not read as an episode is moved aside to `<name>.corrupt` (StagingWarning).

The schema (every field, shape, dtype and unit) is in docs/data.md; changing it bumps
`SCHEMA_VERSION`, which every reader checks.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import os
import secrets
import shutil
import tempfile
import time
import warnings
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import platformdirs

from ..runtime.files import fsync_dir, fsync_tree, move_aside
from ..terrains import TRAINING_TERRAINS, TerrainSpec, get_terrain, terrain_names
from .episodes import (
    ACT_DIM,
    DEMO_SOURCES,
    OBS_DIM,
    OBS_NAMES,
    SOURCES,
    Episode,
    EpisodeError,
    load_npz,
    save_npz,
)

SCHEMA_VERSION = 1  # bump when a stored field, its shape, dtype or meaning changes
NAMESPACE = "excavrl"
DATASET_VERSION = 0  # the -vN of every dataset id
ALL = "all"  # the dataset name of every-source datasets
TRAINING = "training"  # the terrain group of excavrl/training/all-v0
DATA_DIR_ENV = "EXCAVRL_DATA_DIR"
TRAINING_DATASET_ID = f"{NAMESPACE}/{TRAINING}/{ALL}-v{DATASET_VERSION}"
_LINK = "data"  # what Minari opens: <root>/<dataset id>/data
_BUILD_PREFIX = ".data-"
_LINK_PREFIX = ".link-"
_LOCK = ".lock"


class DataError(Exception):
    """Base of the data layer's errors (the CLI prints the message and exits)."""


class DatasetError(DataError, ValueError):
    """A dataset is missing, malformed, of another schema version, or cannot hold the episodes."""


class DamagedDatasetError(DatasetError):
    """A dataset's files are unreadable, or hold other episodes than its metadata.json lists."""


class DataDirError(DataError, PermissionError):
    """The data folder cannot be created or written."""


class StagingWarning(UserWarning):
    """A staged file was skipped: a `*.tmp` leftover, a corrupt episode (moved aside), a misplaced one."""


class DatasetRepairWarning(UserWarning):
    """A damaged dataset was moved aside (`data.corrupt`) and rebuilt from staging."""


# --------------------------------------------------------------------------- layout


def default_data_dir() -> Path:
    """$EXCAVRL_DATA_DIR, else the user data folder of excavrl (platformdirs)."""
    env = os.environ.get(DATA_DIR_ENV)
    return Path(env).expanduser() if env else Path(platformdirs.user_data_dir("excavrl"))


@dataclass(frozen=True)
class DataDir:
    """The folders of one data folder (nothing is created until something is written)."""

    root: Path  # the data folder

    def __post_init__(self) -> None:
        # Absolute: the dataset links and Minari's paths must not depend on the working folder.
        object.__setattr__(self, "root", Path(self.root).expanduser().absolute())

    @property
    def staging(self) -> Path:
        """Committed episodes, one npz each: staging/<terrain>/<source>/ep_<key>.npz."""
        return self.root / "staging"

    @property
    def minari_root(self) -> Path:
        """The Minari datasets root (the value for MINARI_DATASETS_PATH)."""
        return self.root / "minari"

    def staging_dir(self, terrain: str, source: str) -> Path:
        _check_terrain_source(terrain, source)
        return self.staging / terrain / source

    def episode_path(self, terrain: str, source: str, key: int | str) -> Path:
        """Where the episode with this key is committed."""
        return self.staging_dir(terrain, source) / f"ep_{_check_key(key)}.npz"

    def path_for(self, ep: Episode) -> Path:
        return self.episode_path(ep.terrain, ep.source, episode_key(ep))

    def dataset_path(self, dataset_id: str) -> Path:
        """The folder Minari names by the id; its `data` entry is what Minari opens."""
        parse_dataset_id(dataset_id)
        return self.minari_root.joinpath(*dataset_id.split("/"))

    def check_writable(self) -> Path:
        """Create the data folder if needed and prove it writable (DataDirError if not)."""
        return check_writable(self.root)


DataDirLike = DataDir | str | os.PathLike


def as_data_dir(data_dir: DataDirLike | None) -> DataDir:
    """A DataDir from a DataDir, a path, or None (the default data folder)."""
    if isinstance(data_dir, DataDir):
        return data_dir
    return DataDir(Path(data_dir) if data_dir is not None else default_data_dir())


def check_writable(folder: str | os.PathLike) -> Path:
    """Create `folder` (and parents) and write a probe file in it; DataDirError naming it if not.

    Call it before any work: a collection must not simulate for an hour, then fail to save.
    """
    folder = Path(folder).expanduser()
    try:
        folder.mkdir(parents=True, exist_ok=True)
        if not os.access(folder, os.W_OK | os.X_OK):
            raise PermissionError(f"no write permission on {folder}")
        fd, probe = tempfile.mkstemp(dir=folder, prefix=".write-probe-")
        os.close(fd)
        os.unlink(probe)
    except OSError as exc:
        raise DataDirError(f"The data folder {folder} is not writable ({exc}). Choose a writable folder "
                           f"with --data-dir or ${DATA_DIR_ENV}, or fix the folder's permissions.") from exc
    return folder


def episode_key(ep: Episode) -> str:
    """The episode's name in its staging folder: the env seed, or an imported log's `meta['log_key']`."""
    if ep.seed >= 0:
        return str(int(ep.seed))
    key = ep.meta.get("log_key")
    if key is None:
        raise DatasetError(f"A {ep.terrain}/{ep.source} episode with seed {ep.seed} has no meta['log_key']; "
                           "episodes without an env seed (imported logs) need one to be stored.")
    return _check_key(key)


def commit_episode(ep: Episode, data_dir: DataDirLike) -> Path:
    """Write one finished episode into staging (atomically; replaces one with the same key)."""
    return save_npz(ep, as_data_dir(data_dir).path_for(ep))


def _check_key(key: int | str) -> str:
    key = str(key)
    if not key or not all(c.isascii() and (c.isalnum() or c in "-_") for c in key):
        raise ValueError(f"Episode key {key!r} is invalid: use ASCII letters, digits, '-' and '_'.")
    return key


def _check_terrain_source(terrain: str, source: str) -> None:
    get_terrain(terrain)  # raises with the valid ids
    if source not in SOURCES:
        raise ValueError(f"Unknown source {source!r}. Valid sources: {', '.join(SOURCES)}.")


def _terrain_order(terrain: str) -> tuple:
    names = terrain_names()
    return (names.index(terrain) if terrain in names else len(names), terrain)


def _order(terrain: str, source: str, key: str) -> tuple:
    """Canonical position of an episode in a dataset: terrain, source, then key (numbers first)."""
    k = (0, int(key), "") if key.lstrip("-").isdigit() else (1, 0, key)
    return (*_terrain_order(terrain), SOURCES.index(source), k)


def _default_description(terrains: Sequence[str], sources: Sequence[str]) -> str:
    return (f"excavrl bucket-penetration episodes; terrains: {', '.join(terrains)}; sources: "
            f"{', '.join(sources)}. Schema: excavrl docs/data.md.")


# --------------------------------------------------------------------------- dataset ids


def dataset_id(terrain: str, source: str) -> str:
    """`excavrl/<terrain>/<source>-v0`: one terrain, one source."""
    _check_terrain_source(terrain, source)
    return f"{NAMESPACE}/{terrain}/{source}-v{DATASET_VERSION}"


def terrain_dataset_id(terrain: str) -> str:
    """`excavrl/<terrain>/all-v0`: every source of one terrain."""
    get_terrain(terrain)
    return f"{NAMESPACE}/{terrain}/{ALL}-v{DATASET_VERSION}"


def parse_dataset_id(dataset_id: str) -> tuple[tuple[str, ...], tuple[str, ...]]:
    """The (terrains, sources) an excavrl dataset id selects; DatasetError if it is not one."""
    expected = (f"expected {NAMESPACE}/<terrain>/<source>-v{DATASET_VERSION}, "
                f"{NAMESPACE}/<terrain>/{ALL}-v{DATASET_VERSION} or {TRAINING_DATASET_ID} "
                f"(sources: {', '.join(SOURCES)})")
    parts = dataset_id.split("/")
    suffix = f"-v{DATASET_VERSION}"
    if len(parts) != 3 or parts[0] != NAMESPACE or not parts[2].endswith(suffix):
        raise DatasetError(f"Dataset id {dataset_id!r} is not an excavrl dataset id: {expected}.")
    group, name = parts[1], parts[2][: -len(suffix)]
    if group == TRAINING and name == ALL:
        return tuple(TRAINING_TERRAINS), tuple(SOURCES)
    try:
        get_terrain(group)
    except ValueError as exc:
        raise DatasetError(f"Dataset id {dataset_id!r}: {exc}") from None
    if name == ALL:
        return (group,), tuple(SOURCES)
    if name not in SOURCES:
        raise DatasetError(f"Dataset id {dataset_id!r} names source {name!r}: {expected}.")
    return (group,), (name,)


def affected_dataset_ids(terrain: str, source: str) -> list[str]:
    """The datasets holding episodes of (terrain, source), narrowest first."""
    ids = [dataset_id(terrain, source), terrain_dataset_id(terrain)]
    if terrain in TRAINING_TERRAINS:
        ids.append(TRAINING_DATASET_ID)
    return ids


# --------------------------------------------------------------------------- staging


@dataclass(frozen=True)
class StagingScan:
    """What a staging folder holds: the readable episodes and the files that were skipped."""

    episodes: list[Episode]  # canonical order
    leftovers: list[Path]  # `*.tmp` files of interrupted (or still running) writes
    corrupt: list[Path]  # unreadable episodes, now at `<name>.corrupt`
    misplaced: list[Path]  # readable episodes whose terrain, source or key is not their file's


def _staged_files(dd: DataDir, terrain: str, source: str) -> dict[str, Path]:
    """key -> committed file (listing only; nothing is read)."""
    folder = dd.staging_dir(terrain, source)
    if not folder.is_dir():
        return {}
    return {p.name[3:-4]: p for p in folder.iterdir() if p.name.startswith("ep_") and p.name.endswith(".npz")}


def scan_staging(data_dir: DataDirLike, terrain: str, source: str) -> StagingScan:
    """Read every committed episode of (terrain, source).

    A `*.tmp` file is a write that was killed or is still under way: skipped, not
    deleted. A file that does not read as an episode is renamed `<name>.corrupt` (kept
    for inspection, never deleted) and skipped. Each skip is a StagingWarning naming the file.
    """
    dd = as_data_dir(data_dir)
    folder = dd.staging_dir(terrain, source)
    leftovers = sorted(folder.glob("*.tmp")) if folder.is_dir() else []
    for path in leftovers:
        warnings.warn(f"Skipping {path}: the temporary file of an interrupted or running write; delete it "
                      "once no collection is running.", StagingWarning, stacklevel=2)
    episodes, corrupt, misplaced = _read_staged(_staged_files(dd, terrain, source), terrain, source)
    return StagingScan(episodes, leftovers, corrupt, misplaced)


def staged_episodes(data_dir: DataDirLike, terrain: str, source: str) -> list[Episode]:
    """The committed episodes of (terrain, source), canonical order (`scan_staging` says what is skipped)."""
    return scan_staging(data_dir, terrain, source).episodes


def _read_staged(files: dict[str, Path], terrain: str, source: str):
    episodes, corrupt, misplaced = [], [], []
    for key, path in files.items():
        try:
            ep = load_npz(path)
        except EpisodeError as exc:
            aside = move_aside(path)
            corrupt.append(aside)
            warnings.warn(f"Moved the corrupt episode {path} aside to {aside} ({exc}); the next `excavrl "
                          "collect` of its seed records it again (an imported log: `excavrl import` it again).",
                          StagingWarning, stacklevel=3)
            continue
        try:
            ok = (ep.terrain, ep.source, episode_key(ep)) == (terrain, source, key)
        except DatasetError:
            ok = False
        if not ok:
            misplaced.append(path)
            warnings.warn(f"Skipping {path}: it holds a {ep.terrain}/{ep.source} episode with seed {ep.seed}, "
                          f"which belongs at {terrain}/{source}/ep_<key>.npz only under its own key; move it "
                          "with excavrl.data.store.commit_episode.", StagingWarning, stacklevel=3)
            continue
        episodes.append(ep)
    episodes.sort(key=lambda e: _order(e.terrain, e.source, episode_key(e)))
    return episodes, corrupt, misplaced


# --------------------------------------------------------------------------- build


def observation_space():
    """The env's observation space: Box(-OBS_HIGH, OBS_HIGH) float32, OBS_HIGH of excavrl.envs.penetration."""
    import gymnasium as gym

    from ..envs.penetration import OBS_HIGH

    return gym.spaces.Box(-OBS_HIGH, OBS_HIGH, dtype=np.float32)


def action_space():
    """The env's action space: the normalised primitive parameters, Box(-1, 1, (8,)) float32."""
    import gymnasium as gym

    return gym.spaces.Box(-1.0, 1.0, shape=(ACT_DIM,), dtype=np.float32)


def build_dataset(episodes: Sequence[Episode], dataset_id: str, data_dir: DataDirLike,
                  *, description: str | None = None) -> Path:
    """Write `episodes` (stored in canonical order) as the Minari dataset `dataset_id`.

    Replaces an existing dataset of that id atomically (module docstring): whatever
    happens during the build, the old one stays loadable. The episodes must belong to
    the id's terrains and sources and have distinct keys. `description` defaults to one
    naming the terrains and sources (rebuilds from staging write the default). Returns
    the dataset folder, `<data_dir>/minari/<dataset_id>`.
    """
    dd = as_data_dir(data_dir)
    check_writable(dd.root)
    episodes = _checked(list(episodes), dataset_id)
    ds_dir = _prepare(dd, dataset_id)
    with _build_lock(ds_dir):
        _publish_new(ds_dir, lambda build: _write_new(build, episodes, dataset_id, description), episodes)
    return ds_dir


def rebuild_from_staging(data_dir: DataDirLike, dataset_id: str) -> Path | None:
    """Rebuild `dataset_id` from every staged episode it selects (None, nothing written, if none)."""
    dd = as_data_dir(data_dir)
    episodes = _all_staged(dd, dataset_id)
    return build_dataset(episodes, dataset_id, dd) if episodes else None


def sync_dataset(data_dir: DataDirLike, dataset_id: str) -> Path | None:
    """Bring `dataset_id` up to date with staging, appending when that gives the rebuild's result.

    Appending (copy the current files into a new hidden folder, add the new episodes
    there, publish atomically) costs a file copy plus the new episodes. It is used when
    the dataset holds a subset of the staged keys and every new episode sorts after all
    of them (a collection committing seeds in increasing order); otherwise the dataset is
    rebuilt from staging. Either way the result equals `rebuild_from_staging`'s, except
    that a staged file changed after it entered the dataset goes unnoticed (rebuild then).
    A damaged dataset (`dataset_damage`) is first moved aside to `data.corrupt` and rebuilt.
    Returns the dataset folder, or None (nothing written) when nothing is staged.
    """
    dd = as_data_dir(data_dir)
    check_writable(dd.root)
    terrains, sources = parse_dataset_id(dataset_id)
    if not any(_staged_files(dd, t, s) for t in terrains for s in sources):
        return None
    ds_dir = _prepare(dd, dataset_id)
    with _build_lock(ds_dir):
        _set_aside_if_damaged(ds_dir, dataset_id)
        staged = {(t, s, k): p for t in terrains for s in sources for k, p in _staged_files(dd, t, s).items()}
        episodes = _appendable(dd, dataset_id, staged)
        if episodes is None:  # rebuild in full
            episodes = _all_staged(dd, dataset_id)
            if not episodes:  # every staged file was unreadable (each reported)
                return None
            episodes = _checked(episodes, dataset_id)
            _publish_new(ds_dir, lambda build: _write_new(build, episodes, dataset_id, None), episodes)
        elif episodes:
            current = _resolved_data(ds_dir)
            _publish_new(ds_dir, lambda build: _write_appended(build, current, episodes), None)
    return ds_dir


def _set_aside_if_damaged(ds_dir: Path, dataset_id: str) -> Path | None:
    """Rename a damaged `data` to `data.corrupt` (kept, never deleted) so that it is
    rebuilt from staging; a DatasetRepairWarning says so. Call with the build lock held."""
    link = ds_dir / _LINK
    if link.is_symlink() and not link.exists():  # the folder it names is gone: nothing to keep
        link.unlink()
        warnings.warn(f"The dataset {dataset_id} at {link} named a missing folder; rebuilding it from staging.",
                      DatasetRepairWarning, stacklevel=3)
        return None
    if not link.exists():
        return None
    reason = dataset_damage(link)
    if reason is None:
        return None
    aside = move_aside(link.resolve(), _LINK)
    if link.is_symlink():
        link.unlink()
        fsync_dir(ds_dir)
    warnings.warn(f"The dataset {dataset_id} at {link} was damaged ({reason}); moved its files aside to {aside} "
                  "and rebuilding it from the staged episodes.", DatasetRepairWarning, stacklevel=3)
    return aside


def _all_staged(dd: DataDir, dataset_id: str) -> list[Episode]:
    terrains, sources = parse_dataset_id(dataset_id)
    return [ep for t in terrains for s in sources for ep in staged_episodes(dd, t, s)]


def _appendable(dd: DataDir, dataset_id: str, staged: dict) -> list[Episode] | None:
    """The staged episodes to append to the current dataset ([] if up to date), or None to rebuild."""
    try:
        meta = read_metadata(dataset_id, dd)
        present = [tuple(k.split("/", 2)) for k in meta["excavrl_episode_keys"]]
    except (DatasetError, KeyError):
        return None
    if _resolved_data(dd.dataset_path(dataset_id)) is None or set(present) - set(staged):
        return None
    new = sorted(set(staged) - set(present), key=lambda tsk: _order(*tsk))
    if new and present and _order(*new[0]) <= _order(*present[-1]):
        return None
    episodes = []
    for t, s in {(t, s): None for t, s, _ in new}:
        read, corrupt, misplaced = _read_staged({k: staged[(t, s, k)] for t2, s2, k in new if (t2, s2) == (t, s)},
                                                t, s)
        if corrupt or misplaced:
            return None
        episodes.extend(read)
    return _checked(episodes, dataset_id) if episodes else []


def rebuild_datasets(data_dir: DataDirLike, terrain: str, source: str, *, combined: bool = True,
                     incremental: bool = True) -> list[str]:
    """Update the datasets holding (terrain, source) from staging; the ids written (or up to date).

    The (terrain, source) dataset always; with `combined`, also the terrain's `all`
    dataset and, for a training terrain, `excavrl/training/all-v0`. `incremental` uses
    `sync_dataset` (appends where it can), else every dataset is rebuilt in full.
    """
    dd = as_data_dir(data_dir)
    check_writable(dd.root)
    ids = affected_dataset_ids(terrain, source)
    update = sync_dataset if incremental else rebuild_from_staging
    return [ds_id for ds_id in (ids if combined else ids[:1]) if update(dd, ds_id) is not None]


def _checked(episodes: list[Episode], dataset_id: str) -> list[Episode]:
    terrains, sources = parse_dataset_id(dataset_id)
    if not episodes:
        raise DatasetError(f"No episodes to write into {dataset_id}; collect or import some first.")
    tails0 = {k: np.asarray(v).shape[1:] for k, v in episodes[0].infos.items()}
    seen = {}
    for i, ep in enumerate(episodes):
        name = f"episode {i} ({ep.terrain}/{ep.source}, seed {ep.seed})"
        if ep.terrain not in terrains or ep.source not in sources:
            raise DatasetError(f"{name} does not belong in {dataset_id} (terrains {', '.join(terrains)}; "
                               f"sources {', '.join(sources)}).")
        tails = {k: np.asarray(v).shape[1:] for k, v in ep.infos.items()}
        if tails != tails0:
            raise DatasetError(f"{name} has infos {tails}; episode 0 has {tails0}. Every episode of a "
                               "dataset needs the same info fields and shapes.")
        for k, v in ep.infos.items():
            if np.asarray(v).dtype.kind not in "biufU":
                raise DatasetError(f"{name}: infos[{k!r}] has dtype {np.asarray(v).dtype}; expected numbers, "
                                   "booleans or text.")
        full_key = (ep.terrain, ep.source, episode_key(ep))
        if full_key in seen:
            raise DatasetError(f"{name} has the key {'/'.join(full_key)} of episode {seen[full_key]}; keys "
                               "(seeds) must be distinct within a dataset.")
        seen[full_key] = i
    return sorted(episodes, key=lambda e: _order(e.terrain, e.source, episode_key(e)))


def dataset_metadata(episodes: Sequence[Episode], dataset_id: str, description: str | None = None) -> dict:
    """The dataset-level metadata excavrl writes (Minari's keys and the `excavrl_*` ones)."""
    from ..primitives import PARAMETER_HIGH, PARAMETER_LOW, PARAMETER_NAMES, PARAMETER_UNITS
    from ..runtime.provenance import versions

    terrains = sorted({ep.terrain for ep in episodes}, key=_terrain_order)
    sources = [s for s in SOURCES if any(ep.source == s for ep in episodes)]
    ver = versions()
    return {
        "description": description or _default_description(terrains, sources),
        "algorithm_name": "+".join(sources),
        "author": {"excavrl"},
        "requirements": [f"mujoco=={ver['mujoco']}"] if ver.get("mujoco") else [],
        "excavrl_schema_version": SCHEMA_VERSION,
        "excavrl_terrains": terrains,
        "excavrl_sources": sources,
        "excavrl_terrain_specs": {t: get_terrain(t).to_dict() for t in terrains},
        "excavrl_env_configs": _env_configs(terrains),
        "excavrl_seeds": [int(ep.seed) for ep in episodes],
        "excavrl_episode_keys": ["/".join((ep.terrain, ep.source, episode_key(ep))) for ep in episodes],
        "excavrl_versions": ver,
        "excavrl_observation_names": list(OBS_NAMES),
        "excavrl_action_parameters": [
            {"name": n, "unit": u, "low": float(lo), "high": float(hi)}
            for n, u, lo, hi in zip(PARAMETER_NAMES, PARAMETER_UNITS, PARAMETER_LOW, PARAMETER_HIGH, strict=True)],
        "excavrl_info_fields": {k: list(np.asarray(v).shape[1:]) for k, v in episodes[0].infos.items()},
    }


def _buffers(episodes: list[Episode], first_id: int):
    from minari.data_collector import EpisodeBuffer

    return [EpisodeBuffer(
        id=first_id + i,
        seed=int(ep.seed) if ep.seed >= 0 else None,
        observations=np.asarray(ep.observations, dtype=np.float32),
        actions=np.asarray(ep.actions, dtype=np.float32),
        rewards=np.asarray(ep.rewards, dtype=np.float64),
        terminations=np.asarray(ep.terminations, dtype=bool),
        truncations=np.asarray(ep.truncations, dtype=bool),
        infos={k: _encode_info(v) for k, v in ep.infos.items()},
    ) for i, ep in enumerate(episodes)]


def _episode_attrs(ep: Episode) -> dict:
    """HDF5 attributes of an episode group (Minari's episode metadata)."""
    record = {"terrain": ep.terrain, "source": ep.source, "seed": int(ep.seed), "key": episode_key(ep),
              "meta": ep.meta}
    return {"terrain": ep.terrain, "source": ep.source, "excavrl_json": json.dumps(record)}


def _encode_info(value) -> np.ndarray:
    arr = np.asarray(value)
    if arr.dtype.kind == "U":  # h5py writes text as variable-length UTF-8 from Python strings
        return np.array(arr.tolist(), dtype=object)
    return arr


def _write_new(build: Path, episodes: list[Episode], dataset_id: str, description: str | None) -> None:
    import minari
    from minari.dataset.minari_storage import MinariStorage

    metadata = dataset_metadata(episodes, dataset_id, description)
    storage = MinariStorage.new(build, observation_space=observation_space(), action_space=action_space(),
                                env_spec=_env_spec(metadata["excavrl_terrains"]), data_format="hdf5",
                                jpeg_encoding=False)
    storage.update_metadata({"dataset_id": dataset_id, "minari_version": minari.__version__, **metadata})
    storage.update_episodes(_buffers(episodes, 0))
    storage.update_episode_metadata([_episode_attrs(ep) for ep in episodes], range(len(episodes)))


def _write_appended(build: Path, current: Path, episodes: list[Episode]) -> None:
    from minari.dataset.minari_storage import MinariStorage

    build.mkdir()
    for f in current.iterdir():
        if f.is_file():
            shutil.copyfile(f, build / f.name)
    storage = MinariStorage.read(build)
    old = MinariStorage.read_raw_metadata(build)
    n = int(old["total_episodes"])
    storage.update_episodes(_buffers(episodes, n))
    storage.update_episode_metadata([_episode_attrs(ep) for ep in episodes], range(n, n + len(episodes)))
    # The dataset-level fields, as a rebuild over old + new episodes would write them.
    fresh = dataset_metadata(episodes, old["dataset_id"])
    if fresh["excavrl_info_fields"] != old["excavrl_info_fields"]:
        raise DatasetError(f"{current}: the new episodes have infos {fresh['excavrl_info_fields']}, the dataset "
                           f"{old['excavrl_info_fields']}; every episode needs the same info fields.")
    terrains = sorted(set(old["excavrl_terrains"]) | set(fresh["excavrl_terrains"]), key=_terrain_order)
    sources = [s for s in SOURCES if s in old["excavrl_sources"] or s in fresh["excavrl_sources"]]
    fresh.update(
        description=_default_description(terrains, sources),
        algorithm_name="+".join(sources),
        excavrl_terrains=terrains,
        excavrl_sources=sources,
        excavrl_terrain_specs={t: get_terrain(t).to_dict() for t in terrains},
        excavrl_env_configs=_env_configs(terrains),
        excavrl_seeds=old["excavrl_seeds"] + fresh["excavrl_seeds"],
        excavrl_episode_keys=old["excavrl_episode_keys"] + fresh["excavrl_episode_keys"],
    )
    storage.update_metadata(fresh)
    steps = int(old["total_steps"]) + sum(ep.length for ep in episodes)
    if MinariStorage.read_raw_metadata(build)["total_steps"] != steps:
        raise DatasetError(f"The appended build {build} does not hold {steps} steps; the old dataset was kept.")


def _env_configs(terrains: list[str]) -> dict:
    """Per terrain, the env config (halt thresholds, reward, controller) its episodes were
    recorded or rescored with: `collect` refuses episodes of other physics."""
    from ..envs import PenetrationConfig

    return {t: PenetrationConfig(terrain=t).to_dict() for t in terrains}


def _env_spec(terrains: list[str]):
    """The spec `MinariDataset.recover_environment()` makes (single-terrain datasets only)."""
    if len(terrains) != 1:
        return None
    import gymnasium as gym

    import excavrl  # noqa: F401  (registers excavrl/Penetration-v0)

    return dataclasses.replace(gym.spec("excavrl/Penetration-v0"), kwargs={"terrain": terrains[0]})


def _prepare(dd: DataDir, dataset_id: str) -> Path:
    ds_dir = dd.dataset_path(dataset_id)
    ds_dir.mkdir(parents=True, exist_ok=True)
    _write_namespace_metadata(dd.minari_root, dataset_id)
    return ds_dir


def _publish_new(ds_dir: Path, write, episodes: list[Episode] | None) -> None:
    """Write a new build with `write(build)`, check it, flush it and make it `data` (lock held)."""
    _remove_stale_builds(ds_dir)
    build = ds_dir / f"{_BUILD_PREFIX}{time.strftime('%Y%m%dT%H%M%S')}-{secrets.token_hex(4)}"
    try:
        write(build)
        _verify_build(build, episodes)
        fsync_tree(build)
        _swap(ds_dir, build)
    except BaseException:
        shutil.rmtree(build, ignore_errors=True)
        raise
    _remove_stale_builds(ds_dir)


def _verify_build(build: Path, episodes: list[Episode] | None) -> None:
    """Counts and keys agree with what was written; the file opens with Minari."""
    from minari import MinariDataset
    from minari.dataset.minari_storage import MinariStorage

    meta = MinariStorage.read_raw_metadata(build)
    keys = meta.get("excavrl_episode_keys", [])
    expected = len(episodes) if episodes is not None else len(keys)
    if meta.get("total_episodes") != expected or len(keys) != expected:
        raise DatasetError(f"The new build {build} holds {meta.get('total_episodes')} episodes and "
                           f"{len(keys)} keys, expected {expected}; the old dataset was kept.")
    if episodes is not None and meta.get("total_steps") != sum(ep.length for ep in episodes):
        raise DatasetError(f"The new build {build} holds {meta.get('total_steps')} steps, expected "
                           f"{sum(ep.length for ep in episodes)}; the old dataset was kept.")
    if len(MinariDataset(build)) != expected:
        raise DatasetError(f"The new build {build} does not open with Minari; the old dataset was kept.")
    reason = dataset_damage(build)
    if reason is not None:
        raise DatasetError(f"The new build {build} is not whole ({reason}); the old dataset was kept.")


def _swap(ds_dir: Path, build: Path) -> None:
    """Point `<ds_dir>/data` at `build`: one atomic rename (two where links are unsupported)."""
    link = ds_dir / _LINK
    if link.exists() and not link.is_symlink():  # a real folder (plain Minari, or no links here)
        os.rename(link, ds_dir / f"{_BUILD_PREFIX}replaced-{secrets.token_hex(4)}")
    tmp_link = ds_dir / f"{_LINK_PREFIX}{secrets.token_hex(4)}"
    try:
        os.symlink(build.name, tmp_link, target_is_directory=True)
    except OSError:  # no symbolic links on this filesystem
        os.rename(build, link)
    else:
        os.replace(tmp_link, link)
    fsync_dir(ds_dir)


def _resolved_data(ds_dir: Path) -> Path | None:
    link = ds_dir / _LINK
    return link.resolve() if (link / "metadata.json").is_file() else None


def _remove_stale_builds(ds_dir: Path) -> None:
    """Delete hidden builds and links that `data` does not use (call with the lock held)."""
    link = ds_dir / _LINK
    current = os.readlink(link) if link.is_symlink() else None
    for entry in ds_dir.iterdir():
        if entry.name.startswith(_BUILD_PREFIX) and entry.name != current:
            shutil.rmtree(entry, ignore_errors=True)
        elif entry.name.startswith(_LINK_PREFIX):
            entry.unlink(missing_ok=True)


@contextlib.contextmanager
def _build_lock(ds_dir: Path) -> Iterator[None]:
    """One builder per dataset at a time (an OS file lock, released if the process dies; any OS)."""
    from filelock import FileLock

    with FileLock(ds_dir / _LOCK):
        yield


def _write_namespace_metadata(root: Path, dataset_id: str) -> None:
    """Minari's `namespace_metadata.json` files, so `minari list local` groups the datasets."""
    from ..runtime.files import write_json_atomic

    parts = dataset_id.split("/")[:-1]
    for depth in range(1, len(parts) + 1):
        path = root.joinpath(*parts[:depth], "namespace_metadata.json")
        if not path.exists():
            text = ("excavrl bucket-penetration datasets (excavrl docs/data.md)" if depth == 1
                    else f"excavrl datasets: {parts[depth - 1]}")
            write_json_atomic(path, {"description": text})


# --------------------------------------------------------------------------- load


def dataset_data_path(dataset_id: str, data_dir: DataDirLike) -> Path:
    """`<data_dir>/minari/<dataset_id>/data`: the folder `minari.MinariDataset` opens."""
    return as_data_dir(data_dir).dataset_path(dataset_id) / _LINK


def read_metadata(dataset_id: str, data_dir: DataDirLike) -> dict:
    """The raw metadata.json of a dataset, checked to be an excavrl dataset of this schema."""
    path = dataset_data_path(dataset_id, data_dir)
    meta_path = path / "metadata.json"
    if not meta_path.is_file():
        raise DatasetError(f"No dataset {dataset_id} at {path.parent} (no {meta_path}); build it with "
                           "`excavrl collect` or `excavrl import`, or check the data folder.")
    try:
        meta = json.loads(meta_path.read_text())
    except (OSError, ValueError) as exc:
        raise DatasetError(f"{meta_path}: unreadable metadata ({exc}); rebuild the dataset from staging.") from exc
    found = meta.get("excavrl_schema_version")
    if found != SCHEMA_VERSION:
        raise DatasetError(f"{path}: field 'excavrl_schema_version' is {found!r}, expected {SCHEMA_VERSION} (the "
                           "schema this excavrl reads); rebuild it from staging "
                           "(excavrl.data.store.rebuild_from_staging) or use the excavrl that wrote it.")
    return meta


def open_dataset(dataset_id: str, data_dir: DataDirLike):
    """The `minari.MinariDataset` of an excavrl dataset, with schema, spaces and names checked."""
    from minari import MinariDataset

    meta = read_metadata(dataset_id, data_dir)
    path = dataset_data_path(dataset_id, data_dir)
    reason = dataset_damage(path)
    if reason is not None:
        raise DamagedDatasetError(f"The dataset {dataset_id} at {path} is damaged: {reason}. "
                                  f"{_repair_hint(dataset_id, as_data_dir(data_dir))}")
    try:
        ds = MinariDataset(path)
    except (ValueError, OSError, KeyError) as exc:
        raise DamagedDatasetError(f"{path}: Minari cannot open it ({exc}). "
                                  f"{_repair_hint(dataset_id, as_data_dir(data_dir))}") from exc
    for field, space, dim in (("observation_space", ds.observation_space, OBS_DIM),
                              ("action_space", ds.action_space, ACT_DIM)):
        if getattr(space, "shape", None) != (dim,):
            raise DatasetError(f"{path}: field {field!r} is {space}, expected a Box of shape ({dim},) float32.")
    if meta.get("excavrl_observation_names") != list(OBS_NAMES):
        raise DatasetError(f"{path}: field 'excavrl_observation_names' is {meta.get('excavrl_observation_names')}, "
                           f"expected {list(OBS_NAMES)}.")
    return ds


def load_episodes(dataset_id: str, data_dir: DataDirLike) -> list[Episode]:
    """Read a dataset back into Episodes (exactly the episodes it was built from, canonical order)."""
    ds = open_dataset(dataset_id, data_dir)
    path = dataset_data_path(dataset_id, data_dir)
    try:
        return _read_episodes(ds, path)
    except (OSError, KeyError, RuntimeError, TypeError, ValueError) as exc:  # h5py's errors on a damaged file
        if isinstance(exc, DatasetError):
            raise
        raise DamagedDatasetError(f"The dataset {dataset_id} at {path} is damaged: reading it failed "
                                  f"({type(exc).__name__}: {exc}). "
                                  f"{_repair_hint(dataset_id, as_data_dir(data_dir))}") from exc


def _read_episodes(ds, path: Path) -> list[Episode]:
    indices = ds.episode_indices
    attrs = list(ds.storage.get_episode_metadata(indices))
    out = []
    for idx, data, attr in zip(indices, ds.iterate_episodes(indices), attrs, strict=True):
        where = f"{path}: episode {int(idx)}"
        if "excavrl_json" not in attr:
            raise DatasetError(f"{where}: episode attribute 'excavrl_json' is missing; expected the JSON record "
                               "{terrain, source, seed, key, meta} that excavrl writes.")
        record = json.loads(attr["excavrl_json"])
        for name, arr, shape in (("observations", data.observations, f"(T+1, {OBS_DIM})"),
                                 ("actions", data.actions, f"(T, {ACT_DIM})")):
            dim = OBS_DIM if name == "observations" else ACT_DIM
            if np.ndim(arr) != 2 or np.shape(arr)[1] != dim:
                raise DatasetError(f"{where}: field {name!r} has shape {np.shape(arr)}, expected {shape}.")
        infos = {k: _decode_info(v) for k, v in (data.infos or {}).items()}
        try:
            out.append(Episode(observations=data.observations, actions=data.actions, rewards=data.rewards,
                               terminations=data.terminations, truncations=data.truncations, infos=infos,
                               terrain=record["terrain"], source=record["source"], seed=int(record["seed"]),
                               meta=record.get("meta", {})))
        except EpisodeError as exc:
            raise DatasetError(f"{where}: {exc}") from exc
    return out


def dataset_damage(path: str | os.PathLike) -> str | None:
    """What is wrong with the dataset files in `path` (a dataset's `data` folder), None if they are whole.

    Reads metadata.json and the HDF5 file's attributes, no arrays (a fraction of a second for
    hundreds of episodes): metadata.json parses; main_data.hdf5 opens (a truncated file does
    not); it holds exactly the episodes metadata.json counts, each with the key and, in sum,
    the steps metadata.json lists.
    """
    import h5py

    path = Path(path)
    meta_path, h5_path = path / "metadata.json", path / "main_data.hdf5"
    if not meta_path.is_file():
        return f"{meta_path} is missing"
    try:
        meta = json.loads(meta_path.read_text())
        n, steps = int(meta["total_episodes"]), int(meta["total_steps"])
        keys = list(meta["excavrl_episode_keys"])
    except (OSError, ValueError, KeyError, TypeError) as exc:
        return f"{meta_path} is unreadable ({type(exc).__name__}: {exc})"
    if not h5_path.is_file():
        return f"{h5_path} is missing"
    try:
        with h5py.File(h5_path, "r") as f:
            found = sorted(name for name in f.keys() if name.startswith("episode_"))
            if len(found) != n or len(keys) != n:
                return (f"{h5_path} holds {len(found)} episodes, {meta_path} counts {n} "
                        f"(and lists {len(keys)} keys)")
            total = 0
            for i, key in enumerate(keys):
                attrs = f[f"episode_{i}"].attrs
                record = json.loads(attrs["excavrl_json"])
                seen = "/".join((record["terrain"], record["source"], str(record["key"])))
                if seen != key:
                    return f"{h5_path}: episode {i} is {seen}, {meta_path} lists {key}"
                total += int(attrs["total_steps"])
    except (OSError, KeyError, ValueError, TypeError, RuntimeError) as exc:
        return f"{h5_path} is unreadable ({type(exc).__name__}: {exc})"
    if total != steps:
        return f"{h5_path} holds {total} steps, {meta_path} counts {steps}"
    return None


def _repair_hint(dataset_id: str, dd: DataDir) -> str:
    """The command that rebuilds `dataset_id` from the staged episodes."""
    _, sources = parse_dataset_id(dataset_id)
    group = dataset_id.split("/")[1]
    call = f"excavrl.data.store.sync_dataset({str(dd.root)!r}, {dataset_id!r})"
    demo = [s for s in sources if s in DEMO_SOURCES]
    if not demo:
        return f"Rebuild it from the staged episodes with {call} (the damaged files are moved aside)."
    source = demo[0] if len(sources) == 1 else "both"
    return (f"Rebuild it from the staged episodes with `excavrl collect --terrain {group} --source {source} "
            f"--episodes 0 --data-dir {dd.root}` or {call} (the damaged files are moved aside).")


def _decode_info(value) -> np.ndarray:
    arr = np.asarray(value)
    if arr.dtype.kind in "OS":  # variable-length UTF-8 comes back as bytes
        flat = [v.decode() if isinstance(v, bytes) else str(v) for v in arr.ravel()]
        return np.array(flat).reshape(arr.shape)
    return arr


def list_datasets(data_dir: DataDirLike) -> list[str]:
    """The ids of the excavrl datasets in a data folder, sorted."""
    root = as_data_dir(data_dir).minari_root
    if not (root / NAMESPACE).is_dir():
        return []
    found = root.glob(f"{NAMESPACE}/*/*/{_LINK}/metadata.json")
    return sorted("/".join(p.relative_to(root).parts[:3]) for p in found)


def terrain_specs(metadata: dict) -> dict[str, TerrainSpec]:
    """The TerrainSpecs stored in a dataset's metadata (the physics its episodes ran with)."""
    return {name: TerrainSpec(**{k: tuple(v) if isinstance(v, list) else v for k, v in d.items()})
            for name, d in metadata["excavrl_terrain_specs"].items()}
