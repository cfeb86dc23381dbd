"""Jamming reflex: the Franka-style halt on a large external force.

libfranka's `setCollisionBehavior` stops the robot (a `cartesian_reflex`) when an
external Cartesian force/torque component exceeds its upper threshold. The paper uses
that halt as *the* definition of jamming. Our thresholds sit above every force limit of
the primitives (Table 1: F_lim^x <= 40 N, F_lim^z <= 70 N, M_lim^pitch <= 70 N m), so a
primitive always gets the chance to react first; what it cannot relieve in time jams.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class ReflexConfig:
    """Upper thresholds of the halt, per component of the external wrench at the wrist."""

    force_x_N: float = 100.0  # 2.5x the largest sweep limit (40 N)
    # 5 N above the largest penetrate limit (70 N): the level at which a straight plunge
    # jams on the rigid terrains as the paper's does (>= 80% on 4 of 5; sand 18 of 20, as
    # the paper's Table 2) while no scripted episode reaches it (docs/physics.md).
    force_z_N: float = 75.0
    moment_pitch_Nm: float = 100.0  # 1.4x the largest rotate limit (70 N m)

    def __post_init__(self) -> None:
        for name, floor in (("force_x_N", 40.0), ("force_z_N", 70.0), ("moment_pitch_Nm", 70.0)):
            value = getattr(self, name)
            if not value > floor:
                raise ValueError(
                    f"ReflexConfig.{name}={value} is invalid: it must exceed the primitives' "
                    f"largest limit ({floor}) so they can react before the halt."
                )

    def thresholds(self) -> np.ndarray:
        return np.array([self.force_x_N, self.force_z_N, self.moment_pitch_Nm])


def reflex_triggered(wrench: np.ndarray, thresholds: np.ndarray) -> bool:
    """True when any |component| of the estimated wrench exceeds its threshold."""
    return bool(np.any(np.abs(wrench) > thresholds))
