"""Primitive parameters recovered from a recorded bucket motion (teleoperation -> actions).

As in the paper, a teleoperated episode is stored with the actions the primitives
would have needed to produce it, recovered from the motion, not from the operator:

1. Per agent step, the commanded velocity of each axis is the measured displacement
   over the step plus the change of the impedance spring's deflection (wrench / K),
   divided by the step duration: the controller's reference moved by that much, the
   bucket by less where the terrain held it back (`compensate_compliance`).
2. Each axis's motion is cut into segments where the sign of that velocity flips
   (velocities inside a dead band keep the current sign).
3. sweep: v_x is the step's velocity; the displacement limit d_lim_x is |x| at the
   turning point that ends the segment (the state where the direction changes) plus a
   small overshoot (the turn itself comes from the next step's sign flip), the
   force limit F_lim_x is set above the resisting force seen in the segment so that
   only the displacement turns it, unless the turn came before the smallest
   displacement limit of Table 1: then the force at the turn is the limit.
   rotate: the same on pitch with a_lim_pitch and M_lim_pitch.
   penetrate: v_z is the step's velocity; F_lim_z sits above the upward force seen in
   the step, so the primitive lifts only where the operator did (by commanding v_z > 0).
4. Values are clipped to Table 1 and normalised with `params_to_action`.

`replay_error` replays extracted actions on the same bed and measures how far the
bucket path departs from the recording: the validation the dataset issue asks for.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..primitives import PARAMETER_HIGH, PARAMETER_LOW, params_to_action


@dataclass(frozen=True)
class ExtractionConfig:
    """How the recorded motion is read (SI units)."""

    agent_dt_s: float = 0.1  # duration of one agent step
    stiffness: tuple[float, float, float] = (3000.0, 3000.0, 100.0)  # impedance K (N/m, N/m, N m/rad)
    compensate_compliance: bool = True  # add the spring deflection change to the displacement
    # |v| below this keeps the current sign (m/s, m/s, rad/s): small against the operator's
    # sweep, descent and rotation speeds (20-70 mm/s, 8-26 mm/s, 0.2 rad/s), so tremor
    # around zero does not cut a segment.
    dead_band: tuple[float, float, float] = (0.002, 0.001, 0.01)
    force_margin: float = 1.2  # limits sit this factor above the forces that did not turn the axis
    # The turn itself is carried by the sign flip of the next step's velocity (the primitive
    # re-sets its direction then); the displacement limit sits this far beyond the recorded
    # turning point so that a slightly faster replay does not turn early with a re-anchor.
    turn_overshoot: tuple[float, float] = (0.003, 0.02)  # m (sweep), rad (rotate)

    def __post_init__(self) -> None:
        if self.agent_dt_s <= 0:
            raise ValueError(f"ExtractionConfig.agent_dt_s={self.agent_dt_s} must be > 0 s.")
        if min(self.stiffness) <= 0:
            raise ValueError(f"ExtractionConfig.stiffness={self.stiffness} must be positive.")
        if self.force_margin < 1:
            raise ValueError(f"ExtractionConfig.force_margin={self.force_margin} must be >= 1.")


def commanded_velocity(observations: np.ndarray, cfg: ExtractionConfig = ExtractionConfig()) -> np.ndarray:
    """(T, 3) reference velocity (v_x, v_z, w) per step from (T+1, 9) observations."""
    obs = np.asarray(observations, dtype=np.float64)
    pose, wrench = obs[:, 0:3], obs[:, 6:9]
    delta = np.diff(pose, axis=0)
    if cfg.compensate_compliance:
        # The terrain wrench is what pushes the bucket off its reference: deflection = -F/K.
        delta = delta - np.diff(wrench, axis=0) / np.asarray(cfg.stiffness)
    return delta / cfg.agent_dt_s


def _signed_segments(v: np.ndarray, dead_band: float) -> np.ndarray:
    """Sign per step with dead-band steps taking the sign of the segment they sit in."""
    s = np.where(np.abs(v) > dead_band, np.sign(v), 0.0)
    last = 0.0
    for i in range(len(s)):  # forward fill
        if s[i] == 0.0:
            s[i] = last
        last = s[i]
    nxt = 0.0
    for i in range(len(s) - 1, -1, -1):  # a leading dead band takes the first sign
        if s[i] == 0.0:
            s[i] = nxt
        nxt = s[i]
    return s


def _oscillation_limits(pos: np.ndarray, resist: np.ndarray, sign: np.ndarray, d_range, f_range,
                        margin: float, overshoot: float) -> tuple[np.ndarray, np.ndarray]:
    """Displacement and force limits per step for a sweep-like axis.

    pos: (T+1,) position relative to the origin; resist: (T+1,) force against +motion
    (the primitive reverses when -s F >= F_lim); sign: (T,) direction per step.
    """
    t = len(sign)
    d_lim = np.full(t, d_range[1])
    f_lim = np.full(t, f_range[1])
    start = 0
    for i in range(1, t + 1):
        if i < t and sign[i] == sign[start]:
            continue
        seg = slice(start, i)
        s = sign[start]
        if s != 0.0 and i < t:  # the segment ends at a turning point
            turn_disp = s * pos[i]
            turn_force = -s * resist[i]
            if turn_disp >= d_range[0]:
                d_lim[seg] = np.clip(turn_disp + overshoot, *d_range)
                seen = np.max(-s * resist[start:i + 1])
                f_lim[seg] = np.clip(margin * max(seen, 0.0), *f_range)
            else:
                f_lim[seg] = np.clip(turn_force, *f_range)
        elif s != 0.0:  # the last segment: nothing turned it
            seen = np.max(-s * resist[start:])
            f_lim[seg] = np.clip(margin * max(seen, 0.0), *f_range)
        start = i
    return d_lim, f_lim


def extract_params(observations: np.ndarray, cfg: ExtractionConfig = ExtractionConfig()) -> np.ndarray:
    """(T, 8) primitive parameters (physical units, Table 1) from (T+1, 9) observations."""
    obs = np.asarray(observations, dtype=np.float64)
    v = commanded_velocity(obs, cfg)
    t = len(v)
    lo, hi = PARAMETER_LOW, PARAMETER_HIGH
    p = np.zeros((t, 8))
    sx = _signed_segments(v[:, 0], cfg.dead_band[0])
    sw = _signed_segments(v[:, 2], cfg.dead_band[2])
    # Velocity magnitudes keep the segment's sign (a dead-band step moves slowly that way).
    p[:, 0] = sx * np.clip(np.abs(v[:, 0]), 0.0, hi[0])
    p[:, 3] = sw * np.clip(np.abs(v[:, 2]), 0.0, hi[3])
    p[:, 2], p[:, 1] = _oscillation_limits(obs[:, 0], obs[:, 6], sx, (lo[2], hi[2]), (lo[1], hi[1]),
                                           cfg.force_margin, cfg.turn_overshoot[0])
    p[:, 5], p[:, 4] = _oscillation_limits(obs[:, 2], obs[:, 8], sw, (lo[5], hi[5]), (lo[4], hi[4]),
                                           cfg.force_margin, cfg.turn_overshoot[1])
    p[:, 6] = np.clip(v[:, 1], lo[6], hi[6])
    fz_seen = np.maximum(obs[:-1, 7], obs[1:, 7])
    p[:, 7] = np.clip(cfg.force_margin * np.maximum(fz_seen, 0.0), lo[7], hi[7])
    return p


def extract_actions(observations: np.ndarray, cfg: ExtractionConfig = ExtractionConfig()) -> np.ndarray:
    """(T, 8) normalised actions in [-1, 1] from (T+1, 9) observations."""
    return np.clip(params_to_action(extract_params(observations, cfg)), -1.0, 1.0).astype(np.float32)


def path_deviation(recorded: np.ndarray, replayed: np.ndarray) -> dict:
    """Per-step deviation of two observation sequences over their common length.

    Returns the position deviation (m, Euclidean in x-z) and the pitch deviation (rad).
    """
    n = min(len(recorded), len(replayed))
    a, b = np.asarray(recorded[:n], np.float64), np.asarray(replayed[:n], np.float64)
    pos = np.hypot(a[:, 0] - b[:, 0], a[:, 1] - b[:, 1])
    pitch = np.abs(a[:, 2] - b[:, 2])
    return {"position_m": pos, "pitch_rad": pitch, "common_steps": n}
