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
          hull: bounding half-extents (for bookkeeping).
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
        """Particle volumes (m^3); hulls estimated by their bounding ellipsoid x 0.6."""
        if self.shape == "capsule":
            r, h = self.size[:, 0], self.size[:, 1]
            return np.pi * r**2 * (2 * h) + 4.0 / 3.0 * np.pi * r**3
        if self.shape == "box":
            return 8.0 * np.prod(self.size, axis=1)
        return 0.6 * 4.0 / 3.0 * np.pi * np.prod(self.size, axis=1)

    def top_z(self, pos: np.ndarray, quat: np.ndarray) -> np.ndarray:
        """Height of each particle's highest point (m), posed at `pos` with MuJoCo quaternions `quat`."""
        q = np.asarray(quat, dtype=np.float64)
        q = q / np.linalg.norm(q, axis=1, keepdims=True)
        w, x, y, z = q.T
        # Third row of the rotation matrix: the world-z component of each local axis.
        rz = np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], axis=1)
        if self.shape == "capsule":
            extent = self.size[:, 0] + self.size[:, 1] * np.abs(rz[:, 2])  # axis along local z
        elif self.shape == "box":
            extent = np.abs(rz * self.size).sum(axis=1)
        else:
            extent = np.einsum("npk,nk->np", self.hull_vertices, rz).max(axis=1)
        return np.asarray(pos)[:, 2] + extent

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
    p = spec.hull_points
    directions = rng.normal(size=(n, p, 3))
    directions /= np.linalg.norm(directions, axis=2, keepdims=True)
    radii = 1.0 + spec.irregularity * rng.uniform(-0.5, 0.5, size=(n, p, 1))
    verts = directions * radii * half[:, None, :] / (1.0 + 0.5 * spec.irregularity)
    # Pin the extremes of the longest axis so every hull spans its sampled length.
    verts[:, :2, :] = 0.0
    verts[:, 0, 0] = half[:, 0]
    verts[:, 1, 0] = -half[:, 0] * rng.uniform(0.7, 1.0, size=n)
    return ParticleShapes("hull", half, verts)
