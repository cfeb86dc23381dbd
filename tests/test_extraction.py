"""Teleoperation -> primitive parameters: the extraction rules and the replay check on real physics."""

import gymnasium as gym
import numpy as np
import pytest

import excavrl  # noqa: F401
from excavrl.data.extraction import ExtractionConfig, commanded_velocity, extract_params
from excavrl.data.recording import record_episode, replay_error
from excavrl.policies.operator import OperatorModel, SimulatedOperator
from excavrl.primitives import PARAMETER_HIGH, PARAMETER_LOW

NO_COMPLIANCE = ExtractionConfig(compensate_compliance=False)


def _obs(x, z=None, pitch=None, fx=None, fz=None):
    n = len(x)
    o = np.zeros((n, 9))
    o[:, 0] = x
    o[:, 1] = np.zeros(n) if z is None else z
    o[:, 2] = np.zeros(n) if pitch is None else pitch
    o[:, 6] = np.zeros(n) if fx is None else fx
    o[:, 7] = np.zeros(n) if fz is None else fz
    return o


def test_velocity_is_displacement_per_step_plus_spring_deflection():
    x = np.array([0.0, 0.005, 0.010])
    fx = np.array([0.0, -3.0, -6.0])  # resisting force grows: the reference ran ahead of the bucket
    v_plain = commanded_velocity(_obs(x, fx=fx), NO_COMPLIANCE)[:, 0]
    v_comp = commanded_velocity(_obs(x, fx=fx))[:, 0]
    np.testing.assert_allclose(v_plain, [0.05, 0.05])
    np.testing.assert_allclose(v_comp, 0.05 + 3.0 / 3000.0 / 0.1)


def test_sweep_turning_point_sets_the_displacement_limit_and_signs():
    # Out to +22 mm in 4 steps, back to -10 mm: one turn at +22 mm.
    x = np.array([0.0, 0.0055, 0.011, 0.0165, 0.022, 0.016, 0.010, 0.004, -0.002, -0.008, -0.010])
    p = extract_params(_obs(x), NO_COMPLIANCE)
    assert np.all(p[:4, 0] > 0) and np.all(p[4:, 0] < 0)
    np.testing.assert_allclose(p[:4, 2], 0.022 + NO_COMPLIANCE.turn_overshoot[0])
    assert np.all(p[4:, 2] == PARAMETER_HIGH[2])  # nothing turned the last segment
    assert np.all((p >= PARAMETER_LOW - 1e-12) & (p <= PARAMETER_HIGH + 1e-12))


def test_turn_before_the_smallest_displacement_limit_is_a_force_turn():
    x = np.array([0.0, 0.004, 0.008, 0.004, 0.0])
    fx = np.array([0.0, -10.0, -33.0, 0.0, 0.0])  # the terrain pushed back 33 N at the turn
    p = extract_params(_obs(x, fx=fx), NO_COMPLIANCE)
    np.testing.assert_allclose(p[:2, 1], 33.0)
    assert np.all(p[:2, 2] == PARAMETER_HIGH[2])


def test_penetrate_limit_sits_above_the_force_seen():
    z = -np.linspace(0, 0.01, 6)
    fz = np.array([3.0, 10.0, 20.0, 50.0, 30.0, 20.0])
    p = extract_params(_obs(np.zeros(6), z=z, fz=fz), NO_COMPLIANCE)
    np.testing.assert_allclose(p[:, 6], -0.02)
    assert p[2, 7] == pytest.approx(max(40.0, 1.2 * 50.0))
    assert np.all(p[:, 7] >= 1.2 * np.maximum(fz[:-1], fz[1:]) - 1e-9) or np.all(p[:, 7] == PARAMETER_HIGH[7])


def test_operator_backs_off_after_its_reaction_delay():
    op = SimulatedOperator(OperatorModel(skill_range=(0.0, 0.0)))  # novice: 3-step delay
    op.reset(np.random.default_rng(1))
    calm = np.zeros(9, np.float32)
    loud = calm.copy()
    loud[7] = 200.0
    vz = [op.act(o)[1] for o in (calm, loud, loud, loud, loud)]
    assert vz[0] < 0 and vz[1] < 0 and vz[2] < 0 and vz[3] < 0  # still pushing while it perceives
    assert vz[4] > 0  # the first loud sample reaches it three steps later: back off


def test_operator_velocities_stay_in_table1():
    op = SimulatedOperator()
    rng = np.random.default_rng(0)
    limits = np.array([PARAMETER_HIGH[0], PARAMETER_HIGH[6], PARAMETER_HIGH[3]])  # Table 1, spelled out
    for ep in range(5):
        op.reset(np.random.default_rng(ep))
        for _ in range(50):
            obs = rng.normal(0, [0.02, 0.02, 0.1, 0.05, 0.02, 0.2, 20, 30, 5]).astype(np.float32)
            assert np.all(np.abs(op.act(obs)) <= limits + 1e-12)


def test_replaying_extracted_actions_follows_the_recorded_path_on_sand():
    env = gym.make("excavrl/Penetration-v0", terrain="sand")
    errors = []
    for seed in (100, 101, 102):
        ep = record_episode(env, SimulatedOperator(), seed=seed, source="teleop")
        assert ep.meta["actions"].startswith("extracted")
        errors.append(replay_error(env, ep))
    # Measured (excavrl data check-extraction, 30 sand episodes, docs/data.md): per-episode
    # max error median 10.3 mm, 95th percentile 21.5 mm. Contact on sand amplifies float
    # differences between CPUs: these three reached 15.0 mm at most on one machine and
    # 4.7 / 21.0 / 8.5 mm on another (2026-12-16). A replay that lags at every sweep turn
    # (the bug before the turning-point overshoot) was 13-45 mm off in every episode.
    worst = sorted(e["max_position_m"] for e in errors)
    assert worst[1] < 0.012 and worst[2] < 0.025
    # The comparison covers most of each episode (a replay that creeps deeper near a
    # stall may reach the target sooner: seed 102 after 47 of 69 recorded steps).
    assert all(e["common_steps"] >= min(e["recorded_steps"] + 1, 40) for e in errors)


def test_operator_grows_bolder_when_caution_gets_it_nowhere_and_careful_after_progress():
    m = OperatorModel(skill_range=(1.0, 1.0))  # expert: one-step delay
    op = SimulatedOperator(m)
    op.reset(np.random.default_rng(3))
    comfort0, push0 = op.comfort, op.push_speed
    loud = np.zeros(9, np.float32)
    loud[7] = 200.0  # far above any comfort, and the bucket never gets deeper (z = 0)
    for _ in range(40):
        op.act(loud)
    assert op.stalls >= 3 and op.scares == op.stalls
    assert op.comfort == max(comfort0, m.comfort_max_N) and op.rotates  # bolder, never more timid
    assert op.push_speed == push0  # stalling never slows it down
    op.reset(np.random.default_rng(3))
    for k in range(40):  # a loud push that keeps getting deeper: caution, never below the floor
        deeper = loud.copy()
        deeper[1] = -0.004 * k
        op.act(deeper)
    assert op.scares > op.stalls
    assert m.min_push_fraction * push0 - 1e-12 <= op.push_speed < push0
