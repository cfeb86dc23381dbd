"""Random particle geometry for a terrain spec (pure NumPy, no MuJoCo).

Why separate: the same sampled shapes are settled once, cached, and rebuilt into every
episode's scene, so the geometry must be reproducible from data alone.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .spec import TerrainSpec


@dataclass(frozen=True)
class ParticleShapes:
    """Geometry of N particles of one terrain, in each particle's own frame.

    size: (N, 3) MuJoCo geom size: capsule (radius, half-length, 0); box half-extents;
          hull: half-extents of the box the hull spans exactly.
    hull_vertices: (N, P, 3) vertices whose convex hull is the particle (hull only).
    """

    shape: str
    size: np.ndarray
    hull_vertices: np.ndarray | None

    def __len__(self) -> int:
        return len(self.size)

    def bounding_radius(self) -> np.ndarray:
        """Radius of a sphere around each particle's origin (m)."""
        if self.shape == "capsule":
            return self.size[:, 0] + self.size[:, 1]
        if self.shape == "box":
            return np.linalg.norm(self.size, axis=1)
        return np.linalg.norm(self.hull_vertices, axis=2).max(axis=1)

    def volume(self) -> np.ndarray:
        """Particle volumes (m^3); a hull's is estimated as half its box (MuJoCo measures it exactly)."""
        if self.shape == "capsule":
            r, h = self.size[:, 0], self.size[:, 1]
            return np.pi * r**2 * (2 * h) + 4.0 / 3.0 * np.pi * r**3
        if self.shape == "box":
            return 8.0 * np.prod(self.size, axis=1)
        return 0.5 * 8.0 * np.prod(self.size, axis=1)

    def world_half_extents(self, quat: np.ndarray) -> np.ndarray:
        """(N, 3) half-extents along the world axes of each particle posed with MuJoCo
        quaternions `quat` (its axis-aligned bounding box), m."""
        q = np.asarray(quat, dtype=np.float64)
        q = q / np.linalg.norm(q, axis=1, keepdims=True)
        w, x, y, z = q.T
        rot = np.stack([
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], axis=1),
            np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], axis=1),
            np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], axis=1),
        ], axis=1)  # (N, world axis, local axis)
        if self.shape == "capsule":  # the axis along local z, plus the radius all round
            return self.size[:, :1] + self.size[:, 1:2] * np.abs(rot[:, :, 2])
        if self.shape == "box":
            return np.einsum("nwl,nl->nw", np.abs(rot), self.size)
        return np.abs(np.einsum("nwl,npl->npw", rot, self.hull_vertices)).max(axis=1)

    def subset(self, keep: np.ndarray) -> ParticleShapes:
        hv = None if self.hull_vertices is None else self.hull_vertices[keep]
        return ParticleShapes(self.shape, self.size[keep], hv)


def sample_shapes(spec: TerrainSpec, n: int, rng: np.random.Generator) -> ParticleShapes:
    """Draw `n` particles from the spec's size and shape distributions."""
    if spec.model != "particles":
        raise ValueError(f"Terrain {spec.name!r} is a continuum ({spec.model}); it has no particles.")
    length = rng.uniform(*spec.size_range_m, size=n)
    aspect = rng.uniform(*spec.aspect_range, size=n)
    flat = rng.uniform(*spec.flatness_range, size=n)
    if spec.shape == "capsule":
        # longest dimension = 2 r + 2 h; aspect = diameter / length
        radius = 0.5 * aspect * length
        half_len = np.maximum(0.5 * length - radius, 1e-4)
        size = np.stack([radius, half_len, np.zeros(n)], axis=1)
        return ParticleShapes("capsule", size, None)
    half = 0.5 * np.stack([length, aspect * length, np.minimum(flat, aspect) * length], axis=1)
    if spec.shape == "box":
        return ParticleShapes("box", half, None)
    return ParticleShapes("hull", half, chipped_block_vertices(half, spec.hull_points, spec.irregularity, rng))


_BOX_CORNERS = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], float)


def chipped_block_vertices(half: np.ndarray, points: int, irregularity: float,
                           rng: np.random.Generator) -> np.ndarray:
    """(N, points, 3) vertices of angular fragments: blocks with chipped corners.

    Each of the 8 corners of the particle's box is pulled toward the centre by an
    independent random fraction in [0, irregularity) on each axis; `points - 8` more
    points on the box surface are pulled the same way (more, smaller facets: a more
    compact fragment). The hull is then rescaled to span exactly the sampled length,
    width and thickness, so the spec's size, aspect and flatness hold. Why blocks: a
    crushed fragment fills about half of its length x width x thickness box (the
    ellipsoid's pi/6 is the usual estimate); hulls of random points on an ellipsoid
    fill 0.2-0.3 of it, shards so thin that a bed needs 5-8 times as many of them.
    """
    n = len(half)
    v = _BOX_CORNERS[None] * (1.0 - rng.uniform(0.0, irregularity, size=(n, 8, 3)))
    if points > 8:
        d = rng.normal(size=(n, points - 8, 3))
        d /= np.abs(d).max(axis=2, keepdims=True)  # onto the surface of the unit box
        d *= 1.0 - rng.uniform(0.0, irregularity, size=(n, points - 8, 1))
        v = np.concatenate([v, d], axis=1)
    lo, hi = v.min(axis=1, keepdims=True), v.max(axis=1, keepdims=True)
    v = (v - 0.5 * (lo + hi)) / (0.5 * (hi - lo))
    return v * half[:, None, :]
