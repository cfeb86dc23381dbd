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
    """Upper thresholds of the halt, per component of the external wrench at the wrist.

    Decided from the robot's side, not from any outcome it produces: the halt protects
    the arm, and a Cartesian reflex knows no "penetration axis", so both force components
    share one threshold (the wrist is equally strong and senses alike in x and z). It lies
    30 N (30 N m) above the largest limit of Table 1 on every axis (F_lim^x <= 40 N,
    F_lim^z <= 70 N, M_lim^pitch <= 70 N m): a primitive working at its largest limit
    reacts first, with room for the overshoot of its reaction. The plunge's jam rate and
    every other outcome are measured at these values and reported as they come out
    (docs/physics.md, 'Jamming reflex').
    """

    force_x_N: float = 100.0
    force_z_N: float = 100.0
    moment_pitch_Nm: float = 100.0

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
