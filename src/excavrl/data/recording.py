"""Record one episode of a policy into an `Episode`, and replay extracted actions.

Primitive policies (scripted, learned) are recorded with the actions they sent.
Raw-velocity drivers (a teleoperator, the simulated operator) are recorded with the
bucket motion they produced, and their actions are *extracted* from that motion
(`excavrl.data.extraction`), as the paper did for its teleoperated demonstrations.
"""

from __future__ import annotations

import numpy as np

from ..envs.config import physics_key
from .episodes import INFO_FIELDS, Episode
from .extraction import ExtractionConfig, extract_actions, path_deviation


def _info_row(info: dict) -> dict:
    return {k: np.asarray(info[k], dtype=np.float64 if k in ("depth_m", "wrench", "max_contact_force_N")
                          else bool) for k in INFO_FIELDS}


def extraction_config_for(env) -> ExtractionConfig:
    """The extraction settings that match this environment's controller."""
    base = env.unwrapped
    g = base.config.gains
    return ExtractionConfig(agent_dt_s=base.substeps * base.config.scene.timestep_s,
                            stiffness=(g.stiffness_xz_N_per_m, g.stiffness_xz_N_per_m, g.stiffness_pitch_Nm_per_rad))


def record_episode(env, policy, seed: int, source: str, reset_options: dict | None = None,
                   stop_requested=None, extra_meta: dict | None = None) -> Episode:
    """Roll `policy` out from `env.reset(seed=seed)` and return the recorded episode.

    `stop_requested()` (optional) ends the episode early, recorded as truncated (a person
    at the viewer pressing Enter).
    """
    base = env.unwrapped
    obs, info = env.reset(seed=seed, options=reset_options)
    policy.reset(np.random.default_rng([seed, 7]))
    observations, actions, rewards, terms, truncs = [obs], [], [], [], []
    infos = [_info_row(info)]
    meta = {"bed": int(info["bed"]), "contact_x_m": float(info["contact_x_m"]),
            "n_dynamic_particles": int(info["n_dynamic_particles"]),
            "policy": getattr(policy, "name", type(policy).__name__), **(extra_meta or {})}
    for attr in ("skill",):
        if hasattr(policy, attr):
            meta[attr] = float(getattr(policy, attr))
    if hasattr(policy, "version"):
        meta["demonstrator_version"] = int(policy.version)
    meta["physics_key"] = physics_key(base.config.terrain, base.config)
    done = False
    while not done:
        a = policy.act(obs)
        if policy.raw_velocity:
            obs, r, term, trunc, info = base.step_velocity(a)
        else:
            actions.append(np.asarray(a, np.float32))
            obs, r, term, trunc, info = env.step(a)
        observations.append(obs)
        rewards.append(r)
        terms.append(term)
        truncs.append(trunc)
        infos.append(_info_row(info))
        done = term or trunc
        if not done and stop_requested is not None and stop_requested():
            truncs[-1] = done = True
    obs_arr = np.asarray(observations, np.float32)
    if policy.raw_velocity:
        act_arr = extract_actions(obs_arr, extraction_config_for(env))
        meta["actions"] = "extracted from the recorded bucket motion"
    else:
        act_arr = np.asarray(actions, np.float32)
    meta["unstable"] = bool(info["unstable"])
    meta["mujoco_warnings"] = int(info["mujoco_warnings"])
    return Episode(
        observations=obs_arr, actions=act_arr, rewards=np.asarray(rewards, np.float64),
        terminations=np.asarray(terms, bool), truncations=np.asarray(truncs, bool),
        infos={k: np.stack([row[k] for row in infos]) for k in INFO_FIELDS},
        terrain=base.config.terrain, source=source, seed=int(seed), meta=meta)


def replay_actions(env, episode: Episode) -> np.ndarray:
    """Observations from replaying `episode.actions` on the same bed, contact point and seed."""
    options = {"bed": episode.meta["bed"], "contact_x": episode.meta["contact_x_m"]}
    obs, _ = env.reset(seed=episode.seed, options=options)
    out = [obs]
    for a in episode.actions:
        obs, _, term, trunc, _ = env.step(a)
        out.append(obs)
        if term or trunc:
            break
    return np.asarray(out, np.float32)


def replay_error(env, episode: Episode) -> dict:
    """How far replaying the extracted actions departs from the recorded bucket path."""
    dev = path_deviation(episode.observations, replay_actions(env, episode))
    return {"seed": episode.seed, "terrain": episode.terrain,
            "max_position_m": float(dev["position_m"].max()),
            "mean_position_m": float(dev["position_m"].mean()),
            "max_pitch_rad": float(dev["pitch_rad"].max()),
            "common_steps": int(dev["common_steps"]), "recorded_steps": episode.length,
            "position_m": dev["position_m"].tolist()}
