"""One recorded penetration episode: the record every data and learning layer shares.

Layout follows Minari's `EpisodeData`: T steps give T+1 observations (the reset one
first) and T actions, rewards, terminations and truncations; per-step infos have T+1
rows (the reset info first). Actions are the normalised primitive parameters in
[-1, 1]^8 (see `excavrl.primitives`); observations are the 9-float context
c = (x, z, pitch, their velocities, F_x, F_z, M_pitch) in SI units.

Episodes are committed one file each (`save_npz` writes a temporary name, then
renames), so a killed collection never leaves a half-written episode.
"""

from __future__ import annotations

import io
import json
import zipfile
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..runtime.files import write_atomic

OBS_DIM = 9
ACT_DIM = 8
OBS_NAMES = ("x_m", "z_m", "pitch_rad", "vx_m_s", "vz_m_s", "w_pitch_rad_s",
             "F_x_N", "F_z_N", "M_pitch_Nm")
# Per-step infos every episode carries (T+1 rows each): name -> trailing shape.
INFO_FIELDS: dict[str, tuple[int, ...]] = {
    "depth_m": (),
    "wrench": (3,),
    "max_contact_force_N": (),
    "jammed": (),
    "success": (),
}
# Where an episode came from. The demonstrators (`collect`, the datasets the pipeline trains on):
# "scripted" (the scripted demonstrator) and "teleop" (the simulated operator, or a person with `excavrl teleop`).
DEMO_SOURCES = ("scripted", "teleop")
SOURCES = (*DEMO_SOURCES, "policy", "imported")  # and online fine-tuning episodes, imported robot logs
EPISODE_FORMAT_VERSION = 1


class EpisodeError(ValueError):
    """An episode's arrays do not have the layout documented in this module."""


@dataclass(frozen=True)
class Episode:
    """A frozen episode record (arrays are not copied; do not mutate them)."""

    observations: np.ndarray  # (T+1, 9) float32
    actions: np.ndarray  # (T, 8) float32, normalised primitive parameters
    rewards: np.ndarray  # (T,) float64
    terminations: np.ndarray  # (T,) bool
    truncations: np.ndarray  # (T,) bool
    infos: dict[str, np.ndarray]  # INFO_FIELDS, each (T+1, ...)
    terrain: str
    source: str  # one of SOURCES
    seed: int  # the env.reset seed (or -1 for imported logs)
    meta: dict = field(default_factory=dict)  # JSON-serialisable extras (bed, contact_x_m, ...)

    def __post_init__(self) -> None:
        validate(self)

    @property
    def length(self) -> int:
        return int(len(self.actions))

    @property
    def episode_return(self) -> float:
        return float(np.sum(self.rewards))

    @property
    def jammed(self) -> bool:
        return bool(self.infos["jammed"][-1])

    @property
    def success(self) -> bool:
        return bool(self.infos["success"][-1])


def validate(ep: Episode, where: str = "episode") -> None:
    """Raise EpisodeError naming the field and the expected form."""
    t = len(ep.actions)
    expect = {
        "observations": ((t + 1, OBS_DIM), ep.observations),
        "actions": ((t, ACT_DIM), ep.actions),
        "rewards": ((t,), ep.rewards),
        "terminations": ((t,), ep.terminations),
        "truncations": ((t,), ep.truncations),
    }
    if t == 0:
        raise EpisodeError(f"{where}: an episode needs at least one step (actions is empty).")
    for name, (shape, arr) in expect.items():
        arr = np.asarray(arr)
        if arr.shape != shape:
            raise EpisodeError(f"{where}: field {name!r} has shape {arr.shape}, expected {shape} "
                               f"(T={t} steps, observation dim {OBS_DIM}, action dim {ACT_DIM}).")
        if arr.dtype.kind == "f" and not np.all(np.isfinite(arr)):
            raise EpisodeError(f"{where}: field {name!r} contains NaN or infinite values.")
    if np.any(np.abs(ep.actions) > 1.0 + 1e-6):
        raise EpisodeError(f"{where}: field 'actions' must be normalised to [-1, 1] "
                           f"(max |a| = {np.abs(ep.actions).max():.3g}); map parameters with "
                           "excavrl.primitives.params_to_action.")
    for name, tail in INFO_FIELDS.items():
        if name not in ep.infos:
            raise EpisodeError(f"{where}: infos lacks {name!r}; required: {', '.join(INFO_FIELDS)}.")
        arr = np.asarray(ep.infos[name])
        if arr.shape != (t + 1, *tail):
            raise EpisodeError(f"{where}: infos[{name!r}] has shape {arr.shape}, "
                               f"expected {(t + 1, *tail)}.")
    if ep.source not in SOURCES:
        raise EpisodeError(f"{where}: source {ep.source!r} is unknown; valid: {', '.join(SOURCES)}.")


def save_npz(ep: Episode, path: str | Path) -> Path:
    """Write the episode atomically (temporary name, fsync, rename)."""
    arrays = {
        "observations": ep.observations, "actions": ep.actions, "rewards": ep.rewards,
        "terminations": ep.terminations, "truncations": ep.truncations,
        **{f"info.{k}": np.asarray(v) for k, v in ep.infos.items()},
    }
    header = {"format_version": EPISODE_FORMAT_VERSION, "terrain": ep.terrain, "source": ep.source,
              "seed": int(ep.seed), "meta": ep.meta}
    arrays["header_json"] = np.frombuffer(json.dumps(header).encode(), dtype=np.uint8)
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    return write_atomic(path, buf.getvalue())


def load_npz(path: str | Path) -> Episode:
    """Read an episode written by `save_npz`; EpisodeError naming the file on any damage.

    A truncated or overwritten file (not a zip, a member cut short, a bad CRC), a missing
    array or header field and arrays of the wrong shape are all EpisodeErrors.
    """
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as z:
            header = json.loads(bytes(z["header_json"]).decode())
            infos = {k[5:]: z[k] for k in z.files if k.startswith("info.")}
            arrays = {k: z[k] for k in ("observations", "actions", "rewards", "terminations",
                                        "truncations")}
    except (OSError, KeyError, ValueError, EOFError, zipfile.BadZipFile, zlib.error) as exc:
        raise EpisodeError(f"{path}: not a readable excavrl episode file ({type(exc).__name__}: {exc}).") from exc
    if not isinstance(header, dict):
        raise EpisodeError(f"{path}: the header is {type(header).__name__}, expected a JSON object.")
    if header.get("format_version") != EPISODE_FORMAT_VERSION:
        raise EpisodeError(f"{path}: episode format {header.get('format_version')}, this excavrl "
                           f"reads {EPISODE_FORMAT_VERSION}; re-collect or convert it.")
    missing = [k for k in ("terrain", "source", "seed") if k not in header]
    if missing:
        raise EpisodeError(f"{path}: the header lacks {', '.join(missing)}.")
    try:
        return Episode(**arrays, infos=infos, terrain=header["terrain"], source=header["source"],
                       seed=int(header["seed"]), meta=header.get("meta", {}))
    except (EpisodeError, TypeError, ValueError) as exc:
        raise EpisodeError(f"{path}: {exc}") from exc
