import dataclasses

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import excavrl  # noqa: F401
from excavrl.envs import PenetrationConfig, PenetrationEnv
from excavrl.primitives import params_to_action

DOWN = params_to_action(np.array([0.05, 30, 0.02, 0.2, 50, 0.15, -0.02, 60])).astype(np.float32)


def rollout(env, seed, steps=8):
    obs, _ = env.reset(seed=seed)
    out = [obs]
    for _ in range(steps):
        obs, r, term, trunc, info = env.step(DOWN)
        out.append(obs)
        if term or trunc:
            break
    return np.array(out)


def test_gymnasium_make_and_check_env():
    env = gym.make("excavrl/Penetration-v0", terrain="sand")
    check_env(env.unwrapped, skip_render_check=True)
    assert env.observation_space.shape == (9,) and env.action_space.shape == (8,)


@pytest.mark.parametrize("terrain", ["sand", "wood_blocks"])
def test_equal_seeds_give_equal_trajectories_and_reset_ignores_history(terrain):
    env = PenetrationEnv(terrain=terrain)
    a = rollout(env, 1)
    rollout(env, 2)  # some other history in between (beds 1 and 2: one settled strip)
    b = rollout(env, 1)
    np.testing.assert_array_equal(a, b)


def test_observations_do_not_share_memory_and_no_element_is_constant():
    env = PenetrationEnv(terrain="sand")
    obs = rollout(env, 1, steps=15)
    assert not np.shares_memory(obs[0], obs[1])
    assert np.all(obs[1:].std(axis=0) > 0)


def test_reward_terms_are_named_and_sum_to_the_reward():
    env = PenetrationEnv(terrain="sand")
    env.reset(seed=0)
    cfg = env.config
    for _ in range(5):
        _, r, term, _, info = env.step(DOWN)
        parts = info["reward_depth"] + info["reward_force"] + info["reward_floor"] + info["reward_jam"]
        assert r == pytest.approx(parts)
        expected_depth = -cfg.depth_weight * (cfg.target_depth_m - info["depth_m"]) ** 2
        assert info["reward_depth"] == pytest.approx(expected_depth)
        assert info["reward_force"] == pytest.approx(
            -cfg.force_weight * float(np.dot(info["wrench"], info["wrench"])))


def test_jamming_never_scores_better_than_not_jamming():
    cfg = PenetrationConfig(terrain="sand")
    env = PenetrationEnv(config=cfg)
    # A jam at step t adds -bound per remaining step; any non-jammed continuation costs at
    # most `bound` per step because the per-step reward is floored at -bound.
    bound = cfg.step_cost_bound()
    assert bound > 400 * 0.05**2
    env.reset(seed=0)
    worst = min(env.step(DOWN)[1] for _ in range(3))
    assert worst >= -bound


def test_a_plunge_into_a_medium_too_stiff_to_penetrate_jams():
    """Force builds behind a blocked bucket until the reflex halts it, on the z component
    (a continuum 17 times as resistant as sand; how often a plunge into a real terrain
    jams is measured by `excavrl check-sim`, not asserted here)."""
    from excavrl.terrains import get_terrain, register

    register(dataclasses.replace(get_terrain("sand"), name="test_hardpan", rft_scale=10.0), replace=True)
    cfg = PenetrationConfig(terrain="test_hardpan")
    env = PenetrationEnv(config=cfg)
    for seed in range(3):
        env.reset(seed=seed)
        for _ in range(150):
            _, _, term, trunc, info = env.step_velocity([0.0, -0.02, 0.0])
            if term or trunc:
                break
        assert info["jammed"] and not info["success"], seed
        assert info["wrench"][1] > cfg.reflex.force_z_N
        assert info["depth_m"] < cfg.target_depth_m


def test_bad_inputs_get_clear_errors():
    with pytest.raises(ValueError, match="Valid terrains"):
        gym.make("excavrl/Penetration-v0", terrain="lava")
    with pytest.raises(ValueError, match="horizon_steps"):
        PenetrationConfig(terrain="sand", horizon_steps=0)
    with pytest.raises(ValueError, match="integer"):
        PenetrationConfig(terrain="sand", agent_rate_hz=7.0)
    env = PenetrationEnv(terrain="sand")
    with pytest.raises(RuntimeError, match="reset"):
        env.step(DOWN)
    env.reset(seed=0)
    with pytest.raises(ValueError, match="NaN"):
        env.step(np.full(8, np.nan, np.float32))
    env.step(np.full(8, 3.0, np.float32))  # clipped, documented


def test_config_is_frozen_and_records_its_values():
    cfg = PenetrationConfig(terrain="sand")
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.horizon_steps = 3
    assert cfg.to_dict()["reflex"]["force_z_N"] == 100.0
    assert cfg.substeps == round(0.1 / cfg.scene.timestep_s)


def test_render_gives_a_picture_of_bucket_and_terrain():
    env = PenetrationEnv(terrain="sand", render_mode="rgb_array", render_size=(120, 160))
    env.reset(seed=0)
    try:
        img = env.render()
    except RuntimeError as exc:
        pytest.fail(f"offscreen rendering unavailable: {exc}")
    assert img.shape == (120, 160, 3) and img.std() > 5


@pytest.mark.parametrize("terrain", ["sand", "wood_blocks"])
def test_a_filmstrip_rendered_from_recorded_states_shows_the_rendered_frames(terrain, tmp_path):
    """The filmstrip renders only the frames it shows, from states recorded during the episode:
    the same episode, and exactly the pictures of rendering every step live once a live
    frame's kinematics are those of its state (mj_step leaves them one 2 ms physics step
    behind, which moves a few edges, more where particles move fast)."""
    import imageio.v3 as iio
    import mujoco

    from excavrl.policies.baselines import make_policy
    from excavrl.policies.render import render_episode, strip_indices
    from excavrl.policies.rollout import run_episode

    strip = render_episode(terrain, "scripted", str(tmp_path / "strip.png"), seed=1, size=(60, 80), max_steps=4,
                           n_strip=5)
    env = gym.make("excavrl/Penetration-v0", terrain=terrain, render_mode="rgb_array", render_size=(60, 80))

    class LiveWithOwnKinematics(gym.Wrapper):
        def render(self):
            scene = self.env.unwrapped.scene
            stale = self.env.render()
            mujoco.mj_kinematics(scene.model, scene.data)
            mujoco.mj_comPos(scene.model, scene.data)
            mujoco.mj_camlight(scene.model, scene.data)
            return stale, self.env.render()

    pairs: list = []
    live = run_episode(LiveWithOwnKinematics(env), make_policy("scripted"), 1, frames=pairs, max_steps=4)
    env.close()
    assert strip["episode_return"] == live.episode_return and strip["frames"] == len(pairs) == 5
    shown = strip_indices(len(pairs), 5)
    image = iio.imread(tmp_path / "strip.png")
    assert np.array_equal(image, np.concatenate([pairs[i][1] for i in shown], axis=1))
    stale = np.concatenate([pairs[i][0] for i in shown], axis=1)
    assert np.abs(image.astype(int) - stale).mean() < 0.5  # the lag: a few edges, not another picture
    # the live PNG frames `render_episode` writes to a folder are those stale live pictures
    folder = render_episode(terrain, "scripted", str(tmp_path / "frames"), seed=1, size=(60, 80), max_steps=4)
    written = [iio.imread(p) for p in sorted((tmp_path / "frames").glob("frame_*.png"))]
    assert folder["frames"] == len(written) == 5
    assert all(np.array_equal(w, p[0]) for w, p in zip(written, pairs, strict=True))


def test_the_same_actions_give_different_outcomes_on_different_beds():
    env = PenetrationEnv(terrain="wood_blocks")
    results = []
    for bed in (0, 1):
        env.reset(seed=3, options={"bed": bed, "contact_x": 0.0})
        forces = [env.step(DOWN)[4]["wrench"][1] for _ in range(10)]
        results.append(np.array(forces))
    assert not np.allclose(results[0], results[1], atol=1.0)


def test_training_and_evaluation_beds_never_share_a_settled_strip():
    cfg = PenetrationConfig(terrain="sand")
    train, evaluation = set(cfg.bed_range("training")), set(cfg.bed_range("evaluation"))
    assert len(train) >= 64 and len(evaluation) >= 64 and not train & evaluation
    strip = cfg.scene.strip_beds
    assert not {b // strip for b in train} & {b // strip for b in evaluation}
    envs = {split: PenetrationEnv(terrain="sand", bed_split=split) for split in ("training", "evaluation")}
    for split, env in envs.items():
        used = {env.reset(seed=s)[1]["bed"] for s in (0, 1, 5, 63, 64, 5_000_000, 5_000_001)}
        assert used <= set(cfg.bed_range(split)), split
    # round robin: consecutive seeds take consecutive beds, so one settled strip serves several
    assert [cfg.bed_for_seed(s) for s in range(3)] == [0, 1, 2]
    assert cfg.bed_for_seed(5_000_000, "evaluation") == cfg.training_beds
    with pytest.raises(ValueError, match="bed split"):
        PenetrationEnv(terrain="sand", bed_split="test")
    with pytest.raises(ValueError, match="multiple"):
        PenetrationConfig(terrain="sand", training_beds=62)


def test_reset_options_pick_the_bed_and_contact_point():
    env = PenetrationEnv(terrain="sand")
    _, info = env.reset(seed=0, options={"bed": 2, "contact_x": 0.03})
    assert info["bed"] == 2 and info["contact_x_m"] == 0.03
    teeth_x = env.scene.data.site_xpos[env.scene.teeth_site][0]
    assert abs(teeth_x - 0.03) < 0.005


def test_the_first_contact_keeps_the_bucket_reach_inside_the_bed_window():
    # Every particle terrain's reach fits the default window; the draws span the region.
    for terrain in ("pea_pebbles", "marble_chips", "red_mulch", "wood_blocks", "fragmented_rocks"):
        PenetrationEnv(terrain=terrain)
    env = PenetrationEnv(terrain="sand")
    xs = [env.reset(seed=s)[1]["contact_x_m"] for s in range(12)]
    region = env.config.contact_region_m
    assert max(xs) - min(xs) <= region and max(xs) - min(xs) > 0.5 * region
    # The reach extends further behind the teeth (the bucket's heel) than ahead: the draws
    # are centred ahead of the window's centre (by 39 mm for this bucket).
    assert np.mean(xs) > 0.015
    short = dataclasses.replace(PenetrationConfig(terrain="fragmented_rocks"), scene=dataclasses.replace(
        PenetrationConfig().scene, tray_length_m=0.36))
    with pytest.raises(ValueError, match="tray_length_m"):
        PenetrationEnv(config=short)
