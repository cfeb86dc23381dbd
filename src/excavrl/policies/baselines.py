"""Baseline policies: the paper's fixed vertical plunge and its scripted demonstrator."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..primitives import PARAMETER_HIGH, PARAMETER_LOW, params_to_action


class VerticalDownward:
    """The fixed straight-down trajectory: a constant reference velocity, no reactions."""

    name = "vertical_downward"
    raw_velocity = True

    def __init__(self, speed_m_s: float = 0.02):
        if not 0 < speed_m_s <= 0.1:
            raise ValueError(f"speed_m_s={speed_m_s} is invalid: expected (0, 0.1] m/s.")
        self.velocity = np.array([0.0, -speed_m_s, 0.0])

    def reset(self, rng: np.random.Generator) -> None:
        pass

    def act(self, obs: np.ndarray) -> np.ndarray:
        return self.velocity


@dataclass(frozen=True)
class ScriptedRules:
    """The rule-based strategy of the scripted demonstrator (all values documented)."""

    down_probability: float = 0.85  # chance of choosing a downward v_z in a normal step
    # Above this F_z the demonstrator tends to back off: 0.6 of the reflex's 100 N z halt
    # (`control.reflex`), the fraction v1 used with a 75 N halt. A rule that watches the
    # halt follows the halt; it was re-derived when the halt moved, before any measurement.
    back_off_force_N: float = 60.0
    back_off_probability: float = 0.6  # chance of an upward v_z when F_z is high
    sweep_segment_steps: tuple[int, int] = (3, 8)  # keep a sweep direction this many steps
    rotate_probability: float = 0.5  # chance of rotating at all in a step
    # The stall rule (v3; off at 0): when the deepest depth reached has not grown by
    # `stall_progress_m` for `stall_window_steps` agent steps, the demonstrator works the
    # bucket loose: it rotates in every step and draws F_lim_z, a_lim and d_lim_x from the
    # top of Table 1's ranges below, until it gets `stall_progress_m` deeper. Why: failed
    # episodes stall 30-48 mm deep, their resistance just over the F_lim_z drawn, and get
    # deeper only when a sweep or rotation loosens the bed (docs/physics.md, "Phenomena").
    # 10 steps (1 s) and 3 mm: the simulated operator's stall test, over a second of pushing.
    stall_window_steps: int = 10
    stall_progress_m: float = 0.003
    stall_F_lim_z_N: tuple[float, float] = (60.0, 70.0)
    stall_a_lim_rad: tuple[float, float] = (0.15, 0.2)
    stall_d_lim_x_m: tuple[float, float] = (0.0225, 0.03)
    # v4: once stalled, stay in the stall mode for the rest of the episode (v3: False, the mode
    # ended after `stall_progress_m`). Why: the bed's resistance grows with depth, so a force cap
    # that stalled at one depth stalls deeper too; in v3 the next F_lim_z draw (40-70 N) lifted
    # the bucket out of the ground the stall mode had gained (marble chips' failed episodes).
    stall_latched: bool = True
    # v4: the chance of a downward v_z in a stalled step below the back-off force: a stalled bucket
    # takes no voluntary step up (the lift and the back-off rule still lift it). None: `down_probability`
    # (v3). Both v4 fields were screened on other seeds and confirmed on check-sim's (docs/data.md).
    stall_down_probability: float | None = 1.0

    def __post_init__(self) -> None:
        if self.stall_window_steps < 0:
            raise ValueError(f"ScriptedRules.stall_window_steps={self.stall_window_steps}: give 0 (off) or more steps.")
        for name in ("down_probability", "stall_down_probability", "back_off_probability", "rotate_probability"):
            value = getattr(self, name)
            if value is not None and not 0.0 <= value <= 1.0:
                raise ValueError(f"ScriptedRules.{name}={value} is not a probability: give a value in [0, 1].")
        for name, index in (("stall_F_lim_z_N", 7), ("stall_a_lim_rad", 5), ("stall_d_lim_x_m", 2)):
            low, high = getattr(self, name)
            if not PARAMETER_LOW[index] <= low <= high <= PARAMETER_HIGH[index]:
                raise ValueError(f"ScriptedRules.{name}=({low}, {high}) must be an interval inside Table 1's "
                                 f"[{PARAMETER_LOW[index]}, {PARAMETER_HIGH[index]}].")


class Scripted:
    """The paper's scripted demonstrator: Table 1 parameters sampled uniformly inside a rule.

    Every step draws all eight parameters uniformly from Table 1, then applies three
    rules: (1) v_z is drawn from the downward half with probability `down_probability`
    (from the upward half otherwise) unless the measured F_z exceeds `back_off_force_N`,
    when it backs off with probability `back_off_probability`; (2) the sweep keeps one
    direction for a random 3-8 steps so it really sweeps; (3) it rotates in half the
    steps. Safe (the primitives' limits do the rest) but slow and erratic: sub-optimal.
    A fourth rule works a stalled bucket loose for the rest of the episode, pushing at the top
    of Table 1's force range and never stepping up on its own (`ScriptedRules.stall_window_steps`).
    """

    name = "scripted"
    raw_velocity = False
    # Bump when the rules change: a collection never mixes two versions.
    # v1: back-off at 45 N (0.6 of a 75 N halt); v2: at 60 N (0.6 of the 100 N halt);
    # v3: the stall rule (studies/scripted_variants.py; docs/data.md, "Scripted demonstrator v3");
    # v4: the stall mode latched, no voluntary step up in it (docs/data.md, "Scripted demonstrator v4").
    version = 4

    def __init__(self, rules: ScriptedRules = ScriptedRules()):
        self.rules = rules
        self.rng = np.random.default_rng(0)
        self._sweep_sign = 1.0
        self._sweep_left = 0
        self._step = 0
        self._mark_depth, self._mark_step = 0.0, 0
        self._latched = False

    def reset(self, rng: np.random.Generator) -> None:
        self.rng = rng
        self._sweep_sign = float(rng.choice([-1.0, 1.0]))
        self._sweep_left = int(rng.integers(*self.rules.sweep_segment_steps, endpoint=True))
        self._step = 0
        self._mark_depth, self._mark_step = 0.0, 0  # the stall rule's last progress
        self._latched = False

    def track_stall(self, obs: np.ndarray) -> bool:
        """Record this step's depth; whether the bucket is now stalled (never with the rule off)."""
        r = self.rules
        self._step += 1
        depth = -float(obs[1])
        if depth >= self._mark_depth + r.stall_progress_m:
            self._mark_depth, self._mark_step = depth, self._step
        stalled = r.stall_window_steps > 0 and self._step - self._mark_step >= r.stall_window_steps
        self._latched = r.stall_latched and (self._latched or stalled)
        return stalled or self._latched

    def act(self, obs: np.ndarray) -> np.ndarray:
        r, rng = self.rules, self.rng
        p = rng.uniform(PARAMETER_LOW, PARAMETER_HIGH)
        if self._sweep_left <= 0:
            self._sweep_sign = -self._sweep_sign
            self._sweep_left = int(rng.integers(*r.sweep_segment_steps, endpoint=True))
        self._sweep_left -= 1
        p[0] = self._sweep_sign * abs(p[0])
        stalled = self.track_stall(obs)
        if rng.random() > r.rotate_probability and not stalled:
            p[3] = 0.0
        if stalled:  # extra draws only here: with the rule off (0), v2's episodes are unchanged
            p[7] = rng.uniform(*r.stall_F_lim_z_N)
            p[5] = rng.uniform(*r.stall_a_lim_rad)
            p[2] = rng.uniform(*r.stall_d_lim_x_m)
        fz = float(obs[7])
        if fz > r.back_off_force_N:
            p_down = 1.0 - r.back_off_probability
        elif stalled and r.stall_down_probability is not None:
            p_down = r.stall_down_probability
        else:
            p_down = r.down_probability
        p[6] = -abs(p[6]) if rng.random() < p_down else abs(p[6])
        return params_to_action(p).astype(np.float32)


class RandomActions:
    """Uniform random actions in [-1, 1]^8: the stability stress test."""

    name = "random"
    raw_velocity = False

    def __init__(self):
        self.rng = np.random.default_rng(0)

    def reset(self, rng: np.random.Generator) -> None:
        self.rng = rng

    def act(self, obs: np.ndarray) -> np.ndarray:
        return self.rng.uniform(-1.0, 1.0, size=8).astype(np.float32)


class FixedAction:
    """One action held for the whole episode: the baseline that shows how much of a learned
    policy's return the primitives earn on their own (sweep and rotate already oscillate
    between their limits without any feedback from the policy)."""

    name = "fixed_action"
    raw_velocity = False

    def __init__(self, action):
        action = np.asarray(action, np.float32)
        if action.shape != (8,) or not np.all(np.abs(action) <= 1.0):
            raise ValueError(f"FixedAction needs 8 normalised parameters in [-1, 1], got {action.tolist()}.")
        self.action = action

    def reset(self, rng: np.random.Generator) -> None:
        pass

    def act(self, obs: np.ndarray) -> np.ndarray:
        return self.action.copy()


POLICIES = {"vertical_downward": VerticalDownward, "scripted": Scripted, "random": RandomActions}


def make_policy(name: str):
    try:
        return POLICIES[name]()
    except KeyError:
        raise ValueError(f"Unknown policy {name!r}. Valid policies: {', '.join(POLICIES)}.") from None
