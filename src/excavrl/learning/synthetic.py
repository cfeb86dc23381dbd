"""Small synthetic episodes with the real layout, for tests and smoke runs of the learners.

A point "bucket" random-walks; its depth grows with downward actions (a[6] = v_z < 0)
and the terrain pushes back with F_z = stiffness * depth (each terrain its own
stiffness, so terrains are identifiable from (depth, F_z) pairs). The reward has the
env's form, -400 (0.05 - d)^2 - 4e-4 ||F||^2, so it depends on the state; reaching
d >= 0.05 terminates with success. The behaviour policy draws every action channel
uniformly, except v_z: -0.8 (down, the better choice) with probability p, +0.8
otherwise, p drawn per episode from `down_probability` (lo, hi). With a mean p below
0.5 the mean behaviour action goes up, and only a learner that weighs actions by their
value goes down. The bucket cannot rise above the surface (z <= 0).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from ..data.episodes import ACT_DIM, OBS_DIM, Episode

STIFFNESS_N_M = {"soft": 200.0, "medium": 400.0, "hard": 800.0}  # F_z per metre of depth


def synthetic_episodes(n_per_terrain: int = 8, terrains: Sequence[str] = ("soft", "hard"), length: int = 30,
                       seed: int = 0, down_probability: tuple[float, float] = (0.1, 0.6),
                       source: str = "scripted") -> list[Episode]:
    rng = np.random.default_rng(seed)
    out = []
    for terrain in terrains:
        for i in range(n_per_terrain):
            p_down = float(rng.uniform(*down_probability))
            out.append(_episode(rng, terrain, STIFFNESS_N_M.get(terrain, 400.0), length, p_down, source,
                                seed * 1000 + i))
    return out


def _episode(rng: np.random.Generator, terrain: str, k: float, length: int, p_down: float, source: str,
             ep_seed: int) -> Episode:
    obs = np.zeros((length + 1, OBS_DIM), np.float32)
    acts, rews, terms = [], [], []
    x, z, pitch = rng.normal(0, 0.01), 0.0, 0.0
    obs[0, :3] = x, z, pitch
    depth = [0.0]
    for t in range(length):
        a = rng.uniform(-1, 1, ACT_DIM)
        a[6] = -0.8 if rng.random() < p_down else 0.8
        vx, vz, w = 0.1 * a[0], 0.06 * a[6], 0.5 * a[3]  # faster than the real v_z range: short episodes
        x, z, pitch = x + 0.1 * vx, min(0.0, z + 0.1 * vz + rng.normal(0, 1e-4)), pitch + 0.1 * w
        d = max(0.0, -z)
        fz = k * d + rng.normal(0, 1.0)
        fx = -0.3 * fz * np.sign(vx) + rng.normal(0, 1.0)
        m = 0.05 * fz + rng.normal(0, 0.2)
        obs[t + 1] = (x, z, pitch, vx, vz, w, fx, fz, m)
        r = -400.0 * (0.05 - d) ** 2 - 4e-4 * (fx**2 + fz**2 + m**2)
        acts.append(a)
        rews.append(r)
        depth.append(d)
        terms.append(d >= 0.05)
        if d >= 0.05:
            break
    t_len = len(acts)
    obs = obs[: t_len + 1]
    wrench = obs[:, 6:9].copy()
    success = np.array([dd >= 0.05 for dd in depth])
    infos = {"depth_m": np.array(depth), "wrench": wrench, "max_contact_force_N": np.abs(wrench).max(1),
             "jammed": np.zeros(t_len + 1, bool), "success": success}
    terminations = np.array(terms)
    truncations = np.zeros(t_len, bool)
    if not terminations[-1]:
        truncations[-1] = True
    return Episode(observations=obs, actions=np.array(acts, np.float32), rewards=np.array(rews),
                   terminations=terminations, truncations=truncations, infos=infos, terrain=terrain,
                   source=source, seed=ep_seed)
