"""A simulated teleoperator: raw bucket velocities the way a skilled but imperfect human drives.

The paper's 20 teleoperated demonstrations per terrain came from a person with a
joystick. This model stands in for that person in batch collection. It sees what the
person sees (the bucket pose and the contact force display, i.e. the observation) and
acts at the agent rate with a reaction delay:

push     descend at the operator's preferred speed, easing off as the perceived force
         nears its comfort threshold (full speed below `ease_from_fraction` of it, a
         quarter at it), wiggling the bucket back and forth
         in x (and, for some operators, in pitch) around where it entered; the wiggle
         turns at its amplitude or when the perceived sideways force passes
         `sideways_comfort_fraction` of the comfort threshold (the bucket is blocked
         sideways: people stop shoving into it);
back off when the force it perceives (delayed by `reaction_steps`) exceeds its comfort
         threshold: lift for a few steps, keep wiggling;
retry    push again. A back-off after a push that got somewhere makes the operator a
         little more careful (a slower push, never below `min_push_fraction` of its
         first speed), as people are after a scare; a back-off after a push that
         stalled (less than `stall_progress_m` deeper than the previous back-off)
         makes it bolder instead: it accepts `boldness_N` more force, up to
         `comfort_max_N`, wiggles wider and starts rocking the bucket in pitch, as
         people do when caution gets them nowhere. Without the bold branch, operators whose comfort sat below the force
         the terrain needs at depth spiralled into ever slower, earlier back-offs and
         stalled at 1-2 cm (sand: 6 of 12 operators, 12-17 back-offs each).
Per episode a skill in [0, 1] is drawn: skill scales the push speed, the comfort
threshold and the wiggle, and lowers the velocity noise (hand tremor) and the delay.
The velocities stay inside the ranges of Table 1 so that the primitives can express
them after extraction (see excavrl.data.extraction).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..primitives import PARAMETER_HIGH, VELOCITY_LIMITS

# Bump when the operator's behaviour changes: its episodes record it, and a collection
# never mixes episodes of two versions (excavrl.data.collect). 2: bold after a stall,
# easing off near the comfort force, wiggle turning when blocked sideways. 3: gentler
# (comfort 25-45 N, at most 50 N, easing off from 35% of it): v2 pushed harder than the
# scripted demonstrator and lost to it on wood blocks and red mulch (docs/data.md).
OPERATOR_VERSION = 3


@dataclass(frozen=True)
class OperatorModel:
    """Ranges the per-episode operator is drawn from (all documented, SI units)."""

    skill_range: tuple[float, float] = (0.2, 1.0)  # 0 = novice, 1 = expert
    push_speed_m_s: tuple[float, float] = (0.008, 0.026)  # descent speed, novice -> expert
    comfort_force_N: tuple[float, float] = (25.0, 45.0)  # back off above this perceived |F|
    back_off_steps: tuple[int, int] = (2, 5)  # how long one back-off lasts (agent steps)
    back_off_speed_m_s: float = 0.015  # lift speed while backing off
    ease_from_fraction: float = 0.35  # the push slows above this share of the comfort force
    wiggle_amplitude_m: tuple[float, float] = (0.008, 0.024)  # x excursion around entry
    wiggle_speed_m_s: tuple[float, float] = (0.02, 0.05)  # sweep speed while wiggling
    sideways_comfort_fraction: float = 0.35  # the wiggle turns at this share of the comfort force
    rotate_probability: float = 0.5  # share of operators who also wiggle the pitch
    rotate_amplitude_rad: float = 0.12  # pitch excursion of those who do
    rotate_speed_rad_s: float = 0.2
    noise: tuple[float, float] = (0.35, 0.08)  # relative velocity tremor, novice -> expert
    reaction_steps: tuple[int, int] = (3, 1)  # perception delay (agent steps), novice -> expert
    caution_per_scare: float = 0.85  # push speed factor per back-off after progress
    min_push_fraction: float = 0.5  # caution never slows the push below this share of the first
    stall_progress_m: float = 0.003  # a push that got less deeper than this stalled
    boldness_N: float = 6.0  # comfort raised per stalled push ...
    comfort_max_N: float = 50.0  # ... up to this (Table 1's F_lim_z range tops out at 70 N)
    wiggle_growth: float = 1.25  # wiggle amplitude factor per stalled push ...
    wiggle_max_m: float = 0.026  # ... up to this (Table 1's largest d_lim_x is 0.03 m)

    def __post_init__(self) -> None:
        if not 0 <= self.skill_range[0] <= self.skill_range[1] <= 1:
            raise ValueError(f"OperatorModel.skill_range={self.skill_range} must lie in [0, 1].")
        if not 0 < self.push_speed_m_s[0] <= self.push_speed_m_s[1] <= VELOCITY_LIMITS[1]:
            raise ValueError(f"OperatorModel.push_speed_m_s={self.push_speed_m_s} must lie in "
                             f"(0, {VELOCITY_LIMITS[1]}] m/s (Table 1 v_z).")
        if not self.comfort_force_N[1] <= self.comfort_max_N:
            raise ValueError(f"OperatorModel.comfort_max_N={self.comfort_max_N} is below the comfort "
                             f"range {self.comfort_force_N} N.")
        if max(self.wiggle_amplitude_m[1], self.wiggle_max_m) > PARAMETER_HIGH[2]:
            raise ValueError(f"OperatorModel.wiggle_amplitude_m={self.wiggle_amplitude_m} exceeds the "
                             f"largest sweep limit {PARAMETER_HIGH[2]} m of Table 1.")


def _lerp(pair, s: float) -> float:
    return float(pair[0] + (pair[1] - pair[0]) * s)


class SimulatedOperator:
    """Raw-velocity policy (v_x m/s, v_z m/s, w rad/s) with per-episode skill and noise."""

    name = "teleop"
    raw_velocity = True
    version = OPERATOR_VERSION

    def __init__(self, model: OperatorModel = OperatorModel()):
        self.model = model
        self.reset(np.random.default_rng(0))

    def reset(self, rng: np.random.Generator) -> None:
        m = self.model
        self.rng = rng
        self.skill = float(rng.uniform(*m.skill_range))
        s = self.skill
        self.push_speed = _lerp(m.push_speed_m_s, s) * rng.uniform(0.85, 1.15)
        self.min_push_speed = m.min_push_fraction * self.push_speed
        self.comfort = _lerp(m.comfort_force_N, s) * rng.uniform(0.9, 1.1)
        self.wiggle_amp = _lerp(m.wiggle_amplitude_m, s)
        self.wiggle_speed = _lerp(m.wiggle_speed_m_s, s)
        self.rotates = bool(rng.random() < m.rotate_probability)
        self.noise = _lerp(m.noise, s)
        self.delay = int(round(_lerp(m.reaction_steps, s)))
        self.sweep_dir = float(rng.choice([-1.0, 1.0]))
        self.rot_dir = float(rng.choice([-1.0, 1.0]))
        self.back_off_left = 0
        self.seen: list[np.ndarray] = []
        self.scares = 0
        self.stalls = 0
        self.depth_at_last_scare = 0.0

    def act(self, obs: np.ndarray) -> np.ndarray:
        m, rng = self.model, self.rng
        self.seen.append(np.asarray(obs, dtype=np.float64).copy())
        perceived = self.seen[max(0, len(self.seen) - 1 - self.delay)]
        x, pitch = float(obs[0]), float(obs[2])
        force = float(np.hypot(perceived[6], perceived[7]))
        if self.back_off_left == 0 and force > self.comfort:
            self.back_off_left = int(rng.integers(*m.back_off_steps, endpoint=True))
            self.scares += 1
            depth = -float(obs[1])
            if depth - self.depth_at_last_scare < m.stall_progress_m:
                self.stalls += 1
                self.comfort = max(self.comfort, min(self.comfort + m.boldness_N, m.comfort_max_N))
                self.wiggle_amp = min(self.wiggle_amp * m.wiggle_growth, m.wiggle_max_m)
                self.rotates = True  # and tries rocking the bucket, as the scripted rotate does
            else:
                self.push_speed = max(self.push_speed * m.caution_per_scare, self.min_push_speed)
            self.depth_at_last_scare = max(self.depth_at_last_scare, depth)
        if self.back_off_left > 0:
            self.back_off_left -= 1
            v_z = m.back_off_speed_m_s
        else:
            ease = (self.comfort - force) / ((1.0 - m.ease_from_fraction) * self.comfort)
            v_z = -self.push_speed * float(np.clip(ease, 0.25, 1.0))
        # Wiggle: turn at the operator's amplitude (it looks at the bucket, not delayed) or
        # when it feels the bucket blocked sideways (the perceived force, delayed).
        blocked = -self.sweep_dir * float(perceived[6]) > m.sideways_comfort_fraction * self.comfort
        if self.sweep_dir * x >= self.wiggle_amp or blocked:
            self.sweep_dir = -self.sweep_dir
        v_x = self.sweep_dir * self.wiggle_speed
        w = 0.0
        if self.rotates:
            if self.rot_dir * pitch >= m.rotate_amplitude_rad:
                self.rot_dir = -self.rot_dir
            w = self.rot_dir * m.rotate_speed_rad_s
        v = np.array([v_x, v_z, w]) * (1.0 + self.noise * rng.standard_normal(3))
        return np.clip(v, -VELOCITY_LIMITS, VELOCITY_LIMITS)
