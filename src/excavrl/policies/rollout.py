"""Run one episode of a policy and summarise it (shared by every experiment)."""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field

import numpy as np


@dataclass
class EpisodeResult:
    terrain: str
    policy: str
    seed: int
    steps: int
    episode_return: float
    success: bool
    jammed: bool
    unstable: bool
    unstable_reason: str
    max_contact_force_N: float
    mean_contact_force_N: float
    final_depth_m: float
    sim_time_s: float
    wall_time_s: float
    mujoco_warnings: int
    bed: int
    contact_x_m: float
    n_dynamic_particles: int
    final_teeth_height_m: float = float("nan")  # teeth above the rigid tray bottom at the end (m)
    depth_trace_m: list[float] = field(default_factory=list)

    def to_dict(self) -> dict:
        return asdict(self)


def run_episode(env, policy, seed: int, actions: np.ndarray | None = None,
                frames: list | None = None, reset_options: dict | None = None,
                max_steps: int | None = None, on_step=None) -> EpisodeResult:
    """Roll out `policy` (or a fixed `actions` sequence) from `env.reset(seed=seed)`.

    `max_steps` cuts the episode short (for pictures); the result then reports the
    state at the cut. `on_step()` is called after every agent step (to watch the state).
    """
    base = env.unwrapped
    t0 = time.perf_counter()
    obs, info = env.reset(seed=seed, options=reset_options)
    policy.reset(np.random.default_rng([seed, 7]))
    sim0 = info["sim_time_s"]
    total, forces, depths = 0.0, [], []
    if frames is not None:
        frames.append(env.render())
    step = 0
    while True:
        if actions is not None:
            obs, r, term, trunc, info = env.step(actions[min(step, len(actions) - 1)])
        elif policy.raw_velocity:
            obs, r, term, trunc, info = base.step_velocity(policy.act(obs))
        else:
            obs, r, term, trunc, info = env.step(policy.act(obs))
        step += 1
        total += r
        if on_step is not None:
            on_step()
        forces.append(float(np.hypot(info["wrench"][0], info["wrench"][1])))
        depths.append(info["depth_m"])
        if frames is not None:
            frames.append(env.render())
        if term or trunc or (max_steps is not None and step >= max_steps):
            break
    return EpisodeResult(
        terrain=base.config.terrain, policy=getattr(policy, "name", "actions"), seed=seed,
        steps=step, episode_return=float(total), success=info["success"],
        jammed=info["jammed"], unstable=info["unstable"],
        unstable_reason=info["unstable_reason"],
        max_contact_force_N=info["max_contact_force_N"],
        mean_contact_force_N=float(np.mean(forces)), final_depth_m=info["depth_m"],
        sim_time_s=info["sim_time_s"] - sim0, wall_time_s=time.perf_counter() - t0,
        mujoco_warnings=info["mujoco_warnings"], bed=base._last_bed,
        contact_x_m=base._last_contact_x, n_dynamic_particles=base.scene.n_dynamic_particles,
        final_teeth_height_m=info["teeth_height_m"], depth_trace_m=depths,
    )
