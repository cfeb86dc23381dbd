"""Contact wrench estimate, as the Franka's torque-based external-wrench estimate gives it.

The robot measures joint torques and maps the external part through the Jacobian to the
flange. In our planar arm the generalized constraint force on the three joints *is* that
mapping: qfrc_constraint on (slide_x, slide_z, hinge_pitch) = (F_x, F_z, M_pitch) of the
terrain on the bucket, at the wrist. Continuum (RFT) forces are added the same way.
White noise models the estimate's noise floor; a first-order low-pass models the
filtering that the robot's controller applies before the reflex and the user see it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

REFERENCE_RATE_S = 0.001  # the sample period the noise stds are given for (1 kHz)


@dataclass(frozen=True)
class WrenchSensorConfig:
    """Noise and filtering of the external wrench estimate."""

    # Per sample at 1 kHz (Franka's estimate: a few N floor). At another controller rate the
    # per-sample std scales with sqrt(rate / 1 kHz) (a 500 Hz sample averages over twice
    # the time): the noise density, and so the noise after the filter, stays the same
    # whatever the physics step.
    force_noise_std_N: float = 0.5
    moment_noise_std_Nm: float = 0.05
    filter_time_constant_s: float = 0.005  # first-order low-pass, ~32 Hz cut-off

    def __post_init__(self) -> None:
        if self.force_noise_std_N < 0 or self.moment_noise_std_Nm < 0:
            raise ValueError("WrenchSensorConfig noise std must be >= 0 (N, N m).")
        if not self.filter_time_constant_s >= 0:
            raise ValueError(
                f"WrenchSensorConfig.filter_time_constant_s={self.filter_time_constant_s} "
                "must be >= 0 s (0 disables the filter)."
            )


class WrenchEstimator:
    """Noisy, filtered (F_x, F_z, M_pitch) from the true generalized contact force."""

    def __init__(self, cfg: WrenchSensorConfig, dt: float, rng: np.random.Generator):
        self.cfg = cfg
        self.rng = rng
        tau = cfg.filter_time_constant_s
        self.alpha = 1.0 if tau == 0 else dt / (tau + dt)
        per_sample = np.sqrt(REFERENCE_RATE_S / dt)
        self.noise = per_sample * np.array([cfg.force_noise_std_N, cfg.force_noise_std_N,
                                            cfg.moment_noise_std_Nm])
        self.value = np.zeros(3)

    def reset(self, true_wrench: np.ndarray | None = None) -> None:
        self.value = np.zeros(3) if true_wrench is None else np.array(true_wrench, float)

    def update(self, true_wrench: np.ndarray) -> np.ndarray:
        sample = true_wrench + self.noise * self.rng.standard_normal(3)
        self.value += self.alpha * (sample - self.value)
        return self.value
