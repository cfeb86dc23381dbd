"""The three manipulation primitives and the action <-> parameter mapping (paper Table 1).

Action a in [-1, 1]^8 maps affinely to
    (v_x, F_lim_x, d_lim_x, w_pitch, M_lim_pitch, a_lim_pitch, v_z, F_lim_z).
Out-of-range actions are clipped to [-1, 1]; NaN or infinite actions are an error.

Semantics, evaluated at the controller rate (1 kHz) inside each 10 Hz agent step, with
x, pitch measured relative to the episode origin and F the estimated terrain wrench on
the bucket (F_z > 0 pushes the bucket up):

sweep (v_x, F_lim_x, d_lim_x)
    Moves at |v_x| in direction s_x. s_x is set to sign(v_x) when an action's v_x sign
    differs from the previous action's (the agent chose a direction); otherwise the
    current direction persists across agent steps, so a sweep can span many steps.
    s_x reverses when the displacement reaches the limit (s_x * x >= d_lim_x) or the
    resisting force reaches the limit (-s_x * F_x >= F_lim_x).
rotate (w_pitch, M_lim_pitch, a_lim_pitch)
    The same rule on pitch with the angle limit a_lim and the moment limit M_lim.
penetrate (v_z, F_lim_z)
    Moves at v_z (negative = down). When the upward terrain force reaches F_lim_z the
    bucket lifts at max(|v_z|, LIFT_MIN_SPEED) until F_z falls below
    LIFT_RELEASE_FRACTION * F_lim_z; then v_z resumes. The lift latch persists across
    agent steps.
The three velocities form the bucket's reference velocity (x, z, pitch). On the tick an
axis reacts (a reversal, or the lift starting) `reacted` flags it, and the controller
re-anchors that axis's reference at the measured pose: the impedance spring's preload
is released at once instead of being unwound at the primitive's speed.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

PARAMETER_NAMES = ("v_x", "F_lim_x", "d_lim_x", "w_pitch", "M_lim_pitch", "a_lim_pitch",
                   "v_z", "F_lim_z")
PARAMETER_UNITS = ("m/s", "N", "m", "rad/s", "N m", "rad", "m/s", "N")
# Table 1 of the paper.
PARAMETER_LOW = np.array([-0.1, 25.0, 0.015, -0.5, 40.0, 0.1, -0.03, 40.0])
PARAMETER_HIGH = np.array([0.1, 40.0, 0.03, 0.5, 70.0, 0.2, 0.03, 70.0])

# Largest speed per bucket axis (v_x m/s, v_z m/s, w_pitch rad/s), Table 1: what raw
# velocity drivers (teleoperation) may command so that extraction can express it.
VELOCITY_LIMITS = np.array([PARAMETER_HIGH[0], PARAMETER_HIGH[6], PARAMETER_HIGH[3]])

LIFT_MIN_SPEED = 0.01  # m/s: a lift slower than this would not relieve a loaded bucket
LIFT_RELEASE_FRACTION = 0.5  # hysteresis of the lift latch
DIRECTION_DEADBAND = 1e-9  # |v| below this has no direction (keeps the current one)


def action_to_params(action: np.ndarray) -> np.ndarray:
    """Map a normalised action in [-1, 1]^8 to primitive parameters (clipping first)."""
    a = np.asarray(action, dtype=np.float64)
    if a.shape != (8,):
        raise ValueError(f"Action must have shape (8,), got {a.shape}.")
    if not np.all(np.isfinite(a)):
        raise ValueError(
            f"Action contains NaN or infinite values: {a.tolist()}. Actions must be finite; "
            "values outside [-1, 1] are clipped."
        )
    a = np.clip(a, -1.0, 1.0)
    return PARAMETER_LOW + 0.5 * (a + 1.0) * (PARAMETER_HIGH - PARAMETER_LOW)


def params_to_action(params: np.ndarray) -> np.ndarray:
    """Inverse of `action_to_params` (parameters outside Table 1 give |a| > 1)."""
    p = np.asarray(params, dtype=np.float64)
    return 2.0 * (p - PARAMETER_LOW) / (PARAMETER_HIGH - PARAMETER_LOW) - 1.0


@dataclass
class PrimitiveState:
    """Direction and latch state that persists between agent steps."""

    sweep_dir: float = 0.0
    rotate_dir: float = 0.0
    lifting: bool = False
    last_vx_sign: float = 0.0
    last_w_sign: float = 0.0


class PrimitiveExecutor:
    """Turns the latest primitive parameters into a reference velocity, tick by tick."""

    def __init__(self) -> None:
        self.state = PrimitiveState()
        self.params = np.zeros(8)
        self.reacted = np.zeros(3, bool)  # axes (x, z, pitch) that reacted on the last tick

    def reset(self) -> None:
        self.state = PrimitiveState()
        self.params = np.zeros(8)
        self.reacted = np.zeros(3, bool)

    def set_params(self, params: np.ndarray) -> None:
        """Accept a new 10 Hz action; a changed commanded sign re-sets the direction."""
        st = self.state
        self.params = np.asarray(params, dtype=np.float64)
        vx, w = self.params[0], self.params[3]
        sx = _sign(vx)
        sw = _sign(w)
        if sx != 0.0 and sx != st.last_vx_sign:
            st.sweep_dir = sx
        if sw != 0.0 and sw != st.last_w_sign:
            st.rotate_dir = sw
        st.last_vx_sign, st.last_w_sign = sx, sw

    def velocity(self, rel_pose: np.ndarray, wrench: np.ndarray) -> np.ndarray:
        """Reference velocity (v_x m/s, v_z m/s, w_pitch rad/s) for this controller tick."""
        st, p = self.state, self.params
        vx, f_lim_x, d_lim_x, w, m_lim, a_lim, vz, f_lim_z = p
        x, _, pitch = rel_pose
        fx, fz, m = wrench
        reacted = self.reacted
        reacted[:] = False
        if st.sweep_dir != 0.0 and (st.sweep_dir * x >= d_lim_x
                                    or -st.sweep_dir * fx >= f_lim_x):
            st.sweep_dir = -st.sweep_dir
            reacted[0] = True
        if st.rotate_dir != 0.0 and (st.rotate_dir * pitch >= a_lim
                                     or -st.rotate_dir * m >= m_lim):
            st.rotate_dir = -st.rotate_dir
            reacted[2] = True
        if not st.lifting and fz >= f_lim_z:
            st.lifting = True
            reacted[1] = True
        elif st.lifting and fz <= LIFT_RELEASE_FRACTION * f_lim_z:
            st.lifting = False
        v_z = max(abs(vz), LIFT_MIN_SPEED) if st.lifting else vz
        return np.array([st.sweep_dir * abs(vx), v_z, st.rotate_dir * abs(w)])


def _sign(v: float) -> float:
    return 0.0 if abs(v) < DIRECTION_DEADBAND else float(np.sign(v))
