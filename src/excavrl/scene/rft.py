"""Resistive force theory (RFT) for dry sand on the bucket plates.

Sand grains are ~10^4 times smaller than the bucket, so we model the medium as a
continuum: each plate element below the surface feels a stress proportional to its
depth, sigma = zeta * alpha(beta, gamma) * depth, with alpha the generic discrete-Fourier
fit of Li, Zhang & Goldman, Science 339 (2013), in N/cm^3; beta is the element's angle
and gamma its direction of motion. Chosen over coarse spheres by measurement: a bed of
spheres small enough to look like sand costs >100x the time of this model (see
docs/physics.md). Side plates move in their own plane and are left out (edge effects).
"""

from __future__ import annotations

import numpy as np

from .bucket import profile_points
from .config import BucketGeometry

# Li et al. 2013, generic coefficients (N/cm^3).
A00, A10, B11, B01, BM11 = 0.206, 0.169, 0.212, 0.358, 0.055
C11, C01, CM11, D10 = -0.124, 0.253, 0.007, 0.088
N_PER_CM3 = 1e6  # N/cm^3 -> N/m^3
REST_SPEED_M_S = 1e-3  # below this speed the resistive stress ramps to zero (regularised)


def alpha(beta: np.ndarray, gamma: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(alpha_x, alpha_z) in N/cm^3 for plate angle beta and motion angle gamma (rad).

    Convention: motion along +x, gamma > 0 downward, both in [-pi/2, pi/2]; alpha_z > 0
    pushes up, alpha_x > 0 resists the horizontal motion.
    """
    az = (A00 + A10 * np.cos(2 * beta) + B11 * np.sin(2 * beta + gamma) + B01 * np.sin(gamma)
          + BM11 * np.sin(-2 * beta + gamma))
    ax = (C11 * np.cos(2 * beta + gamma) + C01 * np.cos(gamma) + CM11 * np.sin(-2 * beta + gamma)
          + D10 * np.sin(2 * beta))
    return ax, az


class RFTBucket:
    """The bucket's plates as RFT elements; returns the generalized force on (x, z, pitch)."""

    def __init__(self, g: BucketGeometry, elements_per_plate: int = 10):
        pts = profile_points(g)
        segs = [  # (start, end, width)
            (pts["heel"], pts["lip"], g.width_m),
            (pts["back_top"], pts["heel"], g.width_m),
            (pts["lip"], pts["tip"], g.teeth_count * g.teeth_width_m),
        ]
        centers, angles, areas = [], [], []
        for a, b, width in segs:
            d = b - a
            length = float(np.linalg.norm(d))
            for k in range(elements_per_plate):
                centers.append(a + (k + 0.5) / elements_per_plate * d)
                angles.append(np.arctan2(d[1], d[0]))
                areas.append(width * length / elements_per_plate)
        self.local = np.array(centers)  # (E, 2) x, z in the wrist frame
        self.angle = np.array(angles)  # tangent angle from +x, counter-clockwise, z up
        self.area = np.array(areas)  # m^2

    def generalized_force(self, q: np.ndarray, qd: np.ndarray, surface_x: np.ndarray,
                          surface_z: np.ndarray, zeta: float) -> np.ndarray:
        """(F_x N, F_z N, M_pitch N m) of the sand on the bucket at joint state q, qd."""
        x0, z0, th = q
        c, s = np.cos(th), np.sin(th)
        lx, lz = self.local[:, 0], self.local[:, 1]
        rx = lx * c + lz * s  # rotation about +y by th
        rz = -lx * s + lz * c
        px, pz = x0 + rx, z0 + rz
        depth = np.interp(px, surface_x, surface_z) - pz
        below = depth > 0
        if not below.any():
            return np.zeros(3)
        vx = qd[0] + qd[2] * rz
        vz = qd[1] - qd[2] * rx
        speed = np.hypot(vx, vz)
        mirror = np.where(vx < 0, -1.0, 1.0)
        gamma = np.arctan2(-vz, np.abs(vx))  # > 0 downward
        phi = mirror * (self.angle - th)  # world tangent angle, mirrored so motion is +x
        beta = -np.arctan(np.tan(phi))  # fold into [-pi/2, pi/2], clockwise positive
        ax, az = alpha(beta, gamma)
        magnitude = zeta * N_PER_CM3 * np.where(below, depth, 0.0) * self.area
        magnitude *= np.minimum(1.0, speed / REST_SPEED_M_S)
        fx = -mirror * ax * magnitude
        fz = az * magnitude
        # moment about the wrist for rotation about +y: M = r_z F_x - r_x F_z
        m = rz * fx - rx * fz
        return np.array([fx.sum(), fz.sum(), m.sum()])
