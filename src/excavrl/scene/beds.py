"""Settled particle beds: long strips settled once, cut into the beds that episodes use.

Settling costs seconds of simulation; an episode should not pay it. A *strip* is a tray
`strip_beds` beds long: particles are dropped into it, settled, levelled to a flat surface
("screeded", as the paper's operators reset the tray by hand) and settled again at the
episode physics. Bed k of a terrain is window k % strip_beds of strip k // strip_beds, a
`tray_length_m` section of it. The windows lie side by side, so no particle belongs to two
beds, and the settling is paid once per strip rather than once per bed. A strip is stored
as an .npz file in the user cache folder with its checksum and the key it was made from
(terrain spec, scene, bed format, MuJoCo version); a file that fails either check is
rebuilt, never trusted.

A continuum (sand) has no particles: each bed is its own random surface and packing.
"""

from __future__ import annotations

import hashlib
import json
import os
import time
import warnings
from dataclasses import dataclass
from pathlib import Path

import mujoco
import numpy as np
import platformdirs
from filelock import FileLock

from ..runtime.files import atomic_open, move_aside
from ..terrains.particles import ParticleShapes, sample_shapes
from ..terrains.spec import TerrainSpec
from .bucket import ImpedanceGains
from .builder import build_scene
from .config import SceneConfig

BED_FORMAT_VERSION = 3  # bump when settling or tray geometry changes (3: strips cut into beds)
SETTLE_TIMESTEP_S = 0.002  # the fall needs no fine step
# The fall is damped and capped, so it needs neither rolling resistance nor a converged
# solver: it settles with 3-dimensional contacts and few iterations; the final settle at
# the episode's physics makes the stored bed its equilibrium.
FALL_SOLVER_ITERATIONS = 10
REST_SPEED_M_S = 0.01  # a bed is at rest when 95% of its particles move slower than this
SETTLE_DAMPING_PER_S = 3.0  # artificial velocity damping while settling only (1/s)
PACKING_FRACTION = 0.55  # random loose packing, for how many particles to drop
OVERFILL = 1.35  # drop 35% more than the levelled bed holds, then screed the excess
SETTLE_SPEED_CAP = 1.5  # m/s and rad/s, settling only: no tunnelling, no blow-up
FINAL_SETTLE_S = 0.5  # at the episode physics, so the stored bed is its equilibrium
END_MARGIN_SIZES = 1.0  # strip length left at each end wall (x largest particle): wall packing
SURFACE_SPACING_M = 0.002  # the surface profile's grid


def cache_dir() -> Path:
    """Where beds live: $EXCAVRL_CACHE_DIR, else the user cache folder."""
    env = os.environ.get("EXCAVRL_CACHE_DIR")
    return Path(env) if env else Path(platformdirs.user_cache_dir("excavrl")) / "beds"


@dataclass(frozen=True)
class Bed:
    """One settled arrangement of a terrain (or, for a continuum, its surface state),
    in the frame of a `tray_length_m` tray centred at x = 0."""

    terrain: str
    index: int  # bed k of the terrain (strip k // strip_beds, window k % strip_beds)
    slab_width_m: float
    fill_height_m: float  # the level the bed was screeded to (m above the rigid bottom)
    shapes: ParticleShapes | None  # None for continua
    pos: np.ndarray  # (N, 3) m
    quat: np.ndarray  # (N, 4)
    surface_x_m: np.ndarray  # (K,) grid of the surface profile
    surface_z_m: np.ndarray  # (K,) surface height above the tray bottom
    rft_scale: float  # zeta of this bed (continua), 0 otherwise


@dataclass(frozen=True)
class Strip:
    """A settled strip of particles, `length_m` long, centred at x = 0."""

    terrain: str
    index: int
    length_m: float
    slab_width_m: float
    fill_height_m: float
    shapes: ParticleShapes
    pos: np.ndarray
    quat: np.ndarray
    surface_x_m: np.ndarray
    surface_z_m: np.ndarray
    settle_cpu_s: float = float("nan")  # CPU time the settling took (the cost of strip_beds beds)

    def arrays(self) -> dict[str, np.ndarray]:
        out = {"pos": self.pos, "quat": self.quat, "surface_x_m": self.surface_x_m,
               "surface_z_m": self.surface_z_m, "size": self.shapes.size}
        if self.shapes.hull_vertices is not None:
            out["hull_vertices"] = self.shapes.hull_vertices
        return out

    def window_center_m(self, window: int, cfg: SceneConfig) -> float:
        """x of window `window`'s centre in the strip's frame."""
        first = -0.5 * (cfg.strip_beds - 1) * cfg.tray_length_m
        return first + window * cfg.tray_length_m

    def bed(self, window: int, cfg: SceneConfig) -> Bed:
        """Window `window` as a bed: its particles (by centre) and surface, shifted to x = 0."""
        c, half = self.window_center_m(window, cfg), 0.5 * cfg.tray_length_m
        keep = np.abs(self.pos[:, 0] - c) < half
        pos = self.pos[keep] - np.array([c, 0.0, 0.0])
        sx = np.arange(-half + 0.005, half - 0.005 + 1e-9, SURFACE_SPACING_M)
        sz = np.interp(sx + c, self.surface_x_m, self.surface_z_m)
        return Bed(self.terrain, self.index * cfg.strip_beds + window, self.slab_width_m,
                   self.fill_height_m, self.shapes.subset(keep), pos, self.quat[keep], sx, sz, 0.0)


def strip_length_m(spec: TerrainSpec, cfg: SceneConfig) -> float:
    return cfg.strip_beds * cfg.tray_length_m + 2 * END_MARGIN_SIZES * spec.size_range_m[1]


def _checksum(arrays: dict[str, np.ndarray]) -> str:
    h = hashlib.sha256()
    for key in sorted(arrays):
        a = np.ascontiguousarray(arrays[key])
        h.update(key.encode())
        h.update(str(a.dtype).encode())
        h.update(str(a.shape).encode())
        h.update(a.tobytes())
    return h.hexdigest()


def _config_key(spec: TerrainSpec, cfg: SceneConfig) -> str:
    """What shapes a settled bed: the spec, the scene, the bed format and MuJoCo's version
    (a new release may settle the same drop differently)."""
    payload = json.dumps({"spec": spec.content_hash(episode_fields=False), "scene": cfg.bed_dict(),
                          "format": BED_FORMAT_VERSION, "mujoco": mujoco.__version__}, sort_keys=True)
    return hashlib.sha256(payload.encode()).hexdigest()[:12]


def strip_path(spec: TerrainSpec, cfg: SceneConfig, strip: int) -> Path:
    return cache_dir() / f"{spec.name}-v{spec.spec_version}-{_config_key(spec, cfg)}-strip{strip}.npz"


def save_strip(strip: Strip, path: Path, spec: TerrainSpec, cfg: SceneConfig) -> None:
    """Write atomically (temporary file, then rename): a crash never leaves half a strip."""
    arrays = strip.arrays()
    meta = {"format": BED_FORMAT_VERSION, "terrain": strip.terrain, "strip": strip.index,
            "spec_version": spec.spec_version, "config_key": _config_key(spec, cfg),
            "length_m": strip.length_m, "slab_width_m": strip.slab_width_m,
            "fill_height_m": strip.fill_height_m, "shape": strip.shapes.shape,
            "settle_cpu_s": strip.settle_cpu_s,
            "mujoco": mujoco.__version__, "checksum": _checksum(arrays)}
    with atomic_open(path) as f:
        np.savez(f, meta=np.array(json.dumps(meta)), **arrays)


class BedCacheError(RuntimeError):
    """A cached strip that cannot be trusted (corrupt, stale or of another spec)."""


class StaleBedError(BedCacheError):
    """A whole cached strip of another format or spec: replaced, not kept aside as damaged."""


def load_strip(path: Path, spec: TerrainSpec, cfg: SceneConfig, strip: int) -> Strip:
    try:
        with np.load(path, allow_pickle=False) as f:
            meta = json.loads(str(f["meta"]))
            arrays = {k: f[k] for k in f.files if k != "meta"}
    except Exception as exc:  # truncated zip, bad header, missing keys...
        raise BedCacheError(f"{path}: unreadable ({type(exc).__name__}: {exc})") from exc
    expected = {"format": BED_FORMAT_VERSION, "terrain": spec.name, "strip": strip,
                "spec_version": spec.spec_version, "config_key": _config_key(spec, cfg)}
    for key, value in expected.items():
        if meta.get(key) != value:
            raise StaleBedError(f"{path}: stale ({key}={meta.get(key)!r}, expected {value!r})")
    if meta.get("checksum") != _checksum(arrays):
        raise BedCacheError(f"{path}: checksum mismatch (corrupt file)")
    try:
        shapes = ParticleShapes(meta["shape"], arrays["size"], arrays.get("hull_vertices"))
        return Strip(spec.name, strip, float(meta["length_m"]), float(meta["slab_width_m"]),
                     float(meta["fill_height_m"]), shapes, arrays["pos"], arrays["quat"],
                     arrays["surface_x_m"], arrays["surface_z_m"], float(meta.get("settle_cpu_s", "nan")))
    except (KeyError, TypeError, ValueError) as exc:
        raise BedCacheError(f"{path}: incomplete ({type(exc).__name__}: {exc})") from exc


def get_strip(spec: TerrainSpec, cfg: SceneConfig, strip: int, use_cache: bool = True) -> Strip:
    """Settled strip `strip` of a particle terrain: from the cache, or settled and cached.

    A lock file beside the strip makes processes that need the same strip at once wait
    for the one that settles it, instead of each settling it again."""
    if not use_cache:
        return settle_strip(spec, cfg, strip)
    path = strip_path(spec, cfg, strip)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        lock = FileLock(str(path) + ".lock")
        lock.acquire()
    except OSError as exc:
        warnings.warn(f"Could not use the bed cache at {path.parent} ({exc}); set EXCAVRL_CACHE_DIR to a "
                      "writable folder to avoid settling again.", stacklevel=2)
        return settle_strip(spec, cfg, strip)
    try:
        if path.exists():
            try:
                return load_strip(path, spec, cfg, strip)
            except StaleBedError as exc:
                warnings.warn(f"Rebuilding bed strip: {exc}; settling it again.", stacklevel=2)
            except BedCacheError as exc:
                aside = move_aside(path)
                warnings.warn(f"Rebuilding bed strip: {exc}; settling it again (the same bed: settling is "
                              f"deterministic), the damaged file kept at {aside}.", stacklevel=2)
        settled = settle_strip(spec, cfg, strip)
        try:
            save_strip(settled, path, spec, cfg)
        except OSError as exc:
            warnings.warn(
                f"Could not cache the bed strip at {path} ({exc}); set EXCAVRL_CACHE_DIR to a "
                "writable folder to avoid settling again.", stacklevel=2)
        return settled
    finally:
        lock.release()


def get_bed(spec: TerrainSpec, cfg: SceneConfig, index: int, use_cache: bool = True) -> Bed:
    """Bed `index` of a terrain (a window of a cached strip, or a continuum's surface)."""
    if index < 0:
        raise ValueError(f"Bed index {index} is invalid: beds are numbered from 0.")
    if spec.model == "rft":
        return continuum_bed(spec, cfg, index)
    strip = get_strip(spec, cfg, index // cfg.strip_beds, use_cache=use_cache)
    return strip.bed(index % cfg.strip_beds, cfg)


def continuum_bed(spec: TerrainSpec, cfg: SceneConfig, index: int) -> Bed:
    """A hand-levelled continuum: a few random long-wave undulations, and its packing (zeta)."""
    rng = np.random.default_rng([index, 0xBED])
    half = 0.5 * cfg.tray_length_m
    x_grid = np.arange(-half + 0.005, half - 0.005 + 1e-9, SURFACE_SPACING_M)
    z = np.zeros_like(x_grid)
    for _ in range(4):
        k = rng.uniform(10.0, 60.0)  # wavenumber, 1/m (wavelengths 0.1-0.6 m)
        z += rng.normal() * np.sin(k * x_grid + rng.uniform(0, 2 * np.pi))
    z *= spec.surface_roughness_m / max(z.std(), 1e-9)
    zeta = spec.rft_scale * (1.0 + spec.rft_scale_spread * rng.uniform(-1, 1))
    fill = cfg.fill_height_m(0.0)
    return Bed(spec.name, index, cfg.slab_width_m(), fill, None, np.zeros((0, 3)), np.zeros((0, 4)),
               x_grid, fill + z, float(zeta))


def _random_quats(rng: np.random.Generator, n: int) -> np.ndarray:
    q = rng.normal(size=(n, 4))
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def _settle(model: mujoco.MjModel, data: mujoco.MjData, seconds: float, min_seconds: float) -> None:
    """Step with artificial damping and a speed cap (no tunnelling while falling) for up
    to `seconds`; after `min_seconds`, stop once the bed is at rest (REST_SPEED_M_S)."""
    dt = model.opt.timestep
    decay = np.exp(-SETTLE_DAMPING_PER_S * dt)
    check = max(1, int(round(0.05 / dt)))
    for i in range(int(round(seconds / dt))):
        mujoco.mj_step(model, data)
        data.qvel *= decay
        np.clip(data.qvel, -SETTLE_SPEED_CAP, SETTLE_SPEED_CAP, out=data.qvel)
        if i * dt >= min_seconds and i % check == 0:
            linear = np.abs(data.qvel.reshape(-1, 6)[:, :3]).max(axis=1)
            if np.quantile(linear, 0.95) < REST_SPEED_M_S:
                break


def settle_strip(spec: TerrainSpec, cfg: SceneConfig, strip: int) -> Strip:
    """Drop, settle, level and settle again one strip of a particle terrain."""
    if spec.model != "particles":
        raise ValueError(f"Terrain {spec.name!r} is a continuum ({spec.model}); it has no bed strips.")
    cpu0 = time.process_time()
    rng = np.random.default_rng([strip, 0x5791])
    slab = cfg.slab_width_m(spec.mean_size_m)
    fill = cfg.fill_height_m(spec.mean_size_m)
    length = strip_length_m(spec, cfg)
    volume = length * slab * fill * OVERFILL
    n = int(np.ceil(volume * PACKING_FRACTION / _mean_volume(spec, cfg, rng)))
    shapes = sample_shapes(spec, n, rng)
    quat = _random_quats(rng, n)
    pos = _shelf_spawn(shapes.world_half_extents(quat), length, slab)
    model = build_scene(cfg, ImpedanceGains(), spec, shapes, pos, quat, slab, with_bucket=False,
                        tray_length_m=length)
    model.opt.timestep = SETTLE_TIMESTEP_S
    model.opt.iterations = FALL_SOLVER_ITERATIONS
    model.geom_condim[:] = 3
    data = mujoco.MjData(model)
    fall_time = pos[:, 2].max() / SETTLE_SPEED_CAP + np.sqrt(2 * spec.size_range_m[1] / 9.81)
    _settle(model, data, fall_time + 1.0, min_seconds=fall_time)
    pos, quat = _particle_states(model, data, n)
    # Level: remove what sticks out above the fill height, then settle again at the
    # episode's physics, so the stored bed is an equilibrium of what episodes step.
    keep = _inside_tray(pos, length, slab) & (pos[:, 2] < fill)
    shapes, pos, quat = shapes.subset(keep), pos[keep], quat[keep]
    model = build_scene(cfg, ImpedanceGains(), spec, shapes, pos, quat, slab, with_bucket=False,
                        tray_length_m=length)
    data = mujoco.MjData(model)
    _settle(model, data, FINAL_SETTLE_S, min_seconds=0.5 * FINAL_SETTLE_S)
    pos, quat = _particle_states(model, data, len(shapes))
    keep = _inside_tray(pos, length, slab)
    shapes, pos, quat = shapes.subset(keep), pos[keep], quat[keep]
    half = 0.5 * length
    x_grid = np.arange(-half + 0.005, half - 0.005 + 1e-9, SURFACE_SPACING_M)
    surface = _surface_profile(model, data, x_grid)
    return Strip(spec.name, strip, length, slab, fill, shapes, pos, quat, x_grid, surface,
                 time.process_time() - cpu0)


def _shelf_spawn(half: np.ndarray, length: float, slab: float, gap: float = 0.002) -> np.ndarray:
    """Centres that pack the particles' world bounding boxes in rows along x, rows side by
    side in y, layers up in z, none overlapping: a drop column a few times the bed's
    height instead of the ~10x a lattice of worst-case cells needs (the fall is most of
    the settling time). Each box sits at a random y within its row's slot."""
    pos = np.zeros((len(half), 3))
    x = y = z = 0.0
    row_w = layer_h = 0.0
    for i, (hx, hy, hz) in enumerate(half):
        if x + 2 * hx > length:  # next row
            x, y, row_w = 0.0, y + row_w + gap, 0.0
        if y + 2 * hy > slab:  # next layer
            x, y, row_w, z, layer_h = 0.0, 0.0, 0.0, z + layer_h + gap, 0.0
        row_w, layer_h = max(row_w, 2 * hy), max(layer_h, 2 * hz)
        pos[i] = (-length / 2 + x + hx, -slab / 2 + y + hy, z + hz + gap)
        x += 2 * hx + gap
    return pos


def _mean_volume(spec: TerrainSpec, cfg: SceneConfig, rng: np.random.Generator) -> float:
    """Mean particle volume (m^3); hull volumes measured by MuJoCo (mass / density)."""
    sample = sample_shapes(spec, 64, np.random.default_rng(rng.integers(2**32)))
    if sample.shape != "hull":
        return float(sample.volume().mean())
    model = build_scene(cfg, ImpedanceGains(), spec, sample, np.zeros((64, 3)),
                        np.tile([1.0, 0, 0, 0], (64, 1)), 1.0, with_bucket=False)
    return float(model.body_mass[1:].mean() / spec.density_kg_m3)


def _particle_states(model, data, n) -> tuple[np.ndarray, np.ndarray]:
    ids = [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, f"p{i}") for i in range(n)]
    return data.xpos[ids].copy(), data.xquat[ids].copy()


def _inside_tray(pos: np.ndarray, length: float, slab: float) -> np.ndarray:
    return (np.abs(pos[:, 0]) < length / 2) & (np.abs(pos[:, 1]) < slab / 2) & (pos[:, 2] > 0.0)


def _surface_profile(model, data, x_grid) -> np.ndarray:
    """Highest particle surface along x (max over three y of downward rays), metres.

    The grid stays 5 mm inside the end walls and the rays near the centre line, so they
    hit particles or, in a hole, the tray bottom (height 0).
    """
    z = np.zeros_like(x_grid)
    geomid = np.zeros(1, np.int32)
    ys = np.linspace(-0.02, 0.02, 3)
    for k, x in enumerate(x_grid):
        best = 0.0
        for y in ys:
            dist = mujoco.mj_ray(model, data, np.array([x, y, 0.3]), np.array([0, 0, -1.0]),
                                 None, 1, -1, geomid)
            if dist >= 0:
                best = max(best, 0.3 - dist)
        z[k] = best
    return z
