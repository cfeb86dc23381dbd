"""Settled particle beds, generated once per (terrain, seed, spec version) and cached.

Settling a bed costs seconds of simulation; an episode should not pay it. A bed is
dropped, settled, levelled to a flat surface ("screeded", as the paper's operators
reset the tray by hand), settled again and stored as an .npz file in the user cache
folder. Every file carries its own checksum and the spec hash it was made from; a file
that fails either check is rebuilt, never trusted.
"""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
import warnings
from dataclasses import dataclass
from pathlib import Path

import mujoco
import numpy as np
import platformdirs

from ..terrains.particles import ParticleShapes, sample_shapes
from ..terrains.spec import TerrainSpec
from .bucket import ImpedanceGains
from .builder import build_scene
from .config import SceneConfig

BED_FORMAT_VERSION = 2  # bump when settling or tray geometry changes
SETTLE_TIMESTEP_S = 0.002  # settling needs no 1 kHz control: twice the step, half the cost
SETTLE_DAMPING_PER_S = 3.0  # artificial velocity damping while settling only (1/s)
PACKING_FRACTION = 0.55  # random loose packing, for how many particles to drop
OVERFILL = 1.35  # drop 35% more than the levelled bed holds, then screed the excess
SETTLE_SPEED_CAP = 1.5  # m/s and rad/s, settling only: no tunnelling, no blow-up


def cache_dir() -> Path:
    """Where beds live: $EXCAVRL_CACHE_DIR, else the user cache folder."""
    env = os.environ.get("EXCAVRL_CACHE_DIR")
    return Path(env) if env else Path(platformdirs.user_cache_dir("excavrl")) / "beds"


@dataclass(frozen=True)
class Bed:
    """One settled arrangement of a terrain (or, for a continuum, its surface state)."""

    terrain: str
    seed: int
    slab_width_m: float
    shapes: ParticleShapes | None  # None for continua
    pos: np.ndarray  # (N, 3) m
    quat: np.ndarray  # (N, 4)
    surface_x_m: np.ndarray  # (K,) grid of the surface profile
    surface_z_m: np.ndarray  # (K,) surface height above the tray bottom
    rft_scale: float  # zeta of this bed (continua), 0 otherwise

    def arrays(self) -> dict[str, np.ndarray]:
        out = {"pos": self.pos, "quat": self.quat, "surface_x_m": self.surface_x_m,
               "surface_z_m": self.surface_z_m}
        if self.shapes is not None:
            out["size"] = self.shapes.size
            if self.shapes.hull_vertices is not None:
                out["hull_vertices"] = self.shapes.hull_vertices
        return out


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
    payload = json.dumps({"spec": spec.content_hash(episode_fields=False), "scene": cfg.bed_dict(),
                          "format": BED_FORMAT_VERSION}, sort_keys=True)
    return hashlib.sha256(payload.encode()).hexdigest()[:12]


def bed_path(spec: TerrainSpec, cfg: SceneConfig, seed: int) -> Path:
    return cache_dir() / f"{spec.name}-v{spec.spec_version}-{_config_key(spec, cfg)}-seed{seed}.npz"


def save_bed(bed: Bed, path: Path, spec: TerrainSpec, cfg: SceneConfig) -> None:
    """Write atomically (temporary file, then rename): a crash never leaves half a bed."""
    arrays = bed.arrays()
    meta = {"format": BED_FORMAT_VERSION, "terrain": bed.terrain, "seed": bed.seed,
            "spec_version": spec.spec_version, "config_key": _config_key(spec, cfg),
            "slab_width_m": bed.slab_width_m, "rft_scale": bed.rft_scale,
            "shape": None if bed.shapes is None else bed.shapes.shape,
            "mujoco": mujoco.__version__, "checksum": _checksum(arrays)}
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.stem, suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            np.savez(f, meta=np.array(json.dumps(meta)), **arrays)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


class BedCacheError(RuntimeError):
    """A cached bed that cannot be trusted (corrupt, stale or of another spec)."""


def load_bed(path: Path, spec: TerrainSpec, cfg: SceneConfig, seed: int) -> Bed:
    try:
        with np.load(path, allow_pickle=False) as f:
            meta = json.loads(str(f["meta"]))
            arrays = {k: f[k] for k in f.files if k != "meta"}
    except Exception as exc:  # truncated zip, bad header, missing keys...
        raise BedCacheError(f"{path}: unreadable ({type(exc).__name__}: {exc})") from exc
    expected = {"format": BED_FORMAT_VERSION, "terrain": spec.name, "seed": seed,
                "spec_version": spec.spec_version, "config_key": _config_key(spec, cfg)}
    for key, value in expected.items():
        if meta.get(key) != value:
            raise BedCacheError(f"{path}: stale ({key}={meta.get(key)!r}, expected {value!r})")
    if meta.get("checksum") != _checksum(arrays):
        raise BedCacheError(f"{path}: checksum mismatch (corrupt file)")
    shapes = None
    if meta["shape"] is not None:
        shapes = ParticleShapes(meta["shape"], arrays["size"], arrays.get("hull_vertices"))
    return Bed(terrain=spec.name, seed=seed, slab_width_m=float(meta["slab_width_m"]),
               shapes=shapes, pos=arrays["pos"], quat=arrays["quat"],
               surface_x_m=arrays["surface_x_m"], surface_z_m=arrays["surface_z_m"],
               rft_scale=float(meta["rft_scale"]))


def get_bed(spec: TerrainSpec, cfg: SceneConfig, seed: int, use_cache: bool = True) -> Bed:
    """The settled bed for (terrain, seed): from the cache, or generated and cached."""
    path = bed_path(spec, cfg, seed)
    if use_cache and path.exists():
        try:
            return load_bed(path, spec, cfg, seed)
        except BedCacheError as exc:
            warnings.warn(f"Rebuilding bed: {exc}", stacklevel=2)
    bed = generate_bed(spec, cfg, seed)
    if use_cache:
        try:
            save_bed(bed, path, spec, cfg)
        except OSError as exc:
            warnings.warn(
                f"Could not cache the bed at {path} ({exc}); set EXCAVRL_CACHE_DIR to a "
                "writable folder to avoid settling again.", stacklevel=2)
    return bed


def generate_bed(spec: TerrainSpec, cfg: SceneConfig, seed: int) -> Bed:
    rng = np.random.default_rng([seed, 0xBED])
    x_grid = np.linspace(-cfg.tray_length_m / 2 + 0.005, cfg.tray_length_m / 2 - 0.005, 175)
    if spec.model == "rft":
        # Hand-levelled surface: a few random long-wave undulations of the given std.
        z = np.zeros_like(x_grid)
        for _ in range(4):
            k = rng.uniform(10.0, 60.0)  # wavenumber, 1/m (wavelengths 0.1-0.6 m)
            z += rng.normal() * np.sin(k * x_grid + rng.uniform(0, 2 * np.pi))
        z *= spec.surface_roughness_m / max(z.std(), 1e-9)
        zeta = spec.rft_scale * (1.0 + spec.rft_scale_spread * rng.uniform(-1, 1))
        return Bed(spec.name, seed, cfg.slab_width_m(), None, np.zeros((0, 3)),
                   np.zeros((0, 4)), x_grid, cfg.fill_height_m + z, float(zeta))
    return _settle_particles(spec, cfg, seed, rng, x_grid)


def _random_quats(rng: np.random.Generator, n: int) -> np.ndarray:
    q = rng.normal(size=(n, 4))
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def _settle(model: mujoco.MjModel, data: mujoco.MjData, seconds: float,
            v_tol: float = 0.05) -> None:
    """Step with artificial damping and a speed cap (no tunnelling while falling)."""
    steps = int(round(seconds / model.opt.timestep))
    decay = np.exp(-SETTLE_DAMPING_PER_S * model.opt.timestep)
    for i in range(steps):
        mujoco.mj_step(model, data)
        data.qvel *= decay
        np.clip(data.qvel, -SETTLE_SPEED_CAP, SETTLE_SPEED_CAP, out=data.qvel)
        if i > steps // 2 and i % 50 == 0 and np.abs(data.qvel).max() < v_tol:
            break


def _settle_particles(spec: TerrainSpec, cfg: SceneConfig, seed: int,
                      rng: np.random.Generator, x_grid: np.ndarray) -> Bed:
    slab = cfg.slab_width_m(spec.mean_size_m)
    # Drop enough particles for a 20% overfill, then level to the fill height.
    probe = sample_shapes(spec, 4000, rng)
    volume = cfg.tray_length_m * slab * cfg.fill_height_m * OVERFILL
    n = int(np.ceil(volume * PACKING_FRACTION / _mean_volume(spec, cfg, probe)))
    shapes = probe.subset(np.arange(min(n, len(probe))))
    n = len(shapes)
    # Spawn on a jittered lattice with cells a little over one particle wide.
    cell = 2.3 * float(shapes.bounding_radius().max())
    nx = max(1, int(cfg.tray_length_m // cell))
    ny = max(1, int(slab // cell))
    idx = np.arange(n)
    ix, iy, iz = idx % nx, (idx // nx) % ny, idx // (nx * ny)
    jitter = rng.uniform(-0.04, 0.04, size=(n, 3)) * cell
    pos = np.stack([
        -cfg.tray_length_m / 2 + (ix + 0.5) * cfg.tray_length_m / nx,
        -slab / 2 + (iy + 0.5) * slab / ny,
        0.5 * cell + iz * cell,
    ], axis=1) + jitter
    pos[:, 1] = np.clip(pos[:, 1], -slab / 2 + 0.5 * cell, slab / 2 - 0.5 * cell) if ny > 1 else 0.0
    quat = _random_quats(rng, n)
    model = build_scene(cfg, ImpedanceGains(), spec, shapes, pos, quat, slab,
                        with_bucket=False)
    model.opt.timestep = SETTLE_TIMESTEP_S
    data = mujoco.MjData(model)
    fall_time = pos[:, 2].max() / SETTLE_SPEED_CAP + np.sqrt(2 * cell / 9.81)
    _settle(model, data, fall_time + 1.0)
    pos, quat = _particle_states(model, data, n)
    # Level: remove what sticks out above the fill height, then settle again.
    keep = _inside_tray(pos, cfg, slab) & (pos[:, 2] < cfg.fill_height_m)
    shapes, pos, quat = shapes.subset(keep), pos[keep], quat[keep]
    # The final settle runs at the episode's timestep: the stored bed is an equilibrium
    # of the physics the episodes use, not of the coarser settling step.
    model = build_scene(cfg, ImpedanceGains(), spec, shapes, pos, quat, slab,
                        with_bucket=False)
    data = mujoco.MjData(model)
    _settle(model, data, 0.5)
    pos, quat = _particle_states(model, data, len(shapes))
    keep = _inside_tray(pos, cfg, slab)
    shapes, pos, quat = shapes.subset(keep), pos[keep], quat[keep]
    surface = _surface_profile(model, data, x_grid)
    return Bed(spec.name, seed, slab, shapes, pos, quat, x_grid, surface, 0.0)


def _mean_volume(spec: TerrainSpec, cfg: SceneConfig, shapes: ParticleShapes) -> float:
    """Mean particle volume (m^3); hull volumes measured by MuJoCo (mass / density)."""
    if shapes.shape != "hull":
        return float(shapes.volume().mean())
    sample = shapes.subset(np.arange(min(64, len(shapes))))
    k = len(sample)
    model = build_scene(cfg, ImpedanceGains(), spec, sample, np.zeros((k, 3)),
                        np.tile([1.0, 0, 0, 0], (k, 1)), 1.0, with_bucket=False)
    masses = model.body_mass[1:]
    return float(masses.mean() / spec.density_kg_m3)


def _particle_states(model, data, n) -> tuple[np.ndarray, np.ndarray]:
    ids = [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, f"p{i}") for i in range(n)]
    return data.xpos[ids].copy(), data.xquat[ids].copy()


def _inside_tray(pos: np.ndarray, cfg: SceneConfig, slab: float) -> np.ndarray:
    return ((np.abs(pos[:, 0]) < cfg.tray_length_m / 2) & (np.abs(pos[:, 1]) < slab / 2)
            & (pos[:, 2] > 0.0))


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
