"""Importing robot logs: CSV and NPZ happy paths, every bad-input error, nothing stored on failure."""

from pathlib import Path

import numpy as np
import pytest
from test_data_store import synthetic_episode

from excavrl.data import store
from excavrl.data.importer import (
    PARAM_COLUMNS,
    ImportValidationError,
    episode_columns,
    import_logs,
    read_log,
    recompute_rewards,
    write_csv,
)
from excavrl.envs.config import PenetrationConfig


def two_episode_csv(path, seeds=(1, 2), **changes):
    """A CSV log of two episodes (an `episode` column); `changes` maps column -> function of it."""
    eps = [synthetic_episode(s, outcome=o) for s, o in zip(seeds, ("success", "jammed"), strict=True)]
    parts = [episode_columns(ep) for ep in eps]
    cols = {c: np.concatenate([p[c] for p in parts]) for c in parts[0]}
    for c, f in changes.items():
        cols[c] = f(cols[c])
    ids = np.concatenate([np.full(ep.length + 1, i) for i, ep in enumerate(eps)])
    return write_csv(path, {c: v for c, v in cols.items() if v is not None}, episode=ids), eps


def test_csv_import_stages_and_builds_the_dataset(tmp_path):
    log, eps = two_episode_csv(tmp_path / "session 1.csv")
    result = import_logs([log], "sand", tmp_path / "data")
    assert [e.meta["log_episode"] for e in result.episodes] == [0, 1]
    assert "excavrl/sand/imported-v0" in result.datasets and store.TRAINING_DATASET_ID in result.datasets
    assert all(p.exists() and p.parent.name == "imported" for p in result.staged)
    back = store.load_episodes("excavrl/sand/imported-v0", tmp_path / "data")
    assert len(back) == 2
    for src, got in zip(eps, sorted(back, key=lambda e: e.meta["log_episode"]), strict=True):
        assert got.source == "imported" and got.seed == -1 and got.terrain == "sand"
        assert np.array_equal(got.observations, src.observations)
        assert np.allclose(got.actions, src.actions, atol=1e-6)
        assert np.array_equal(got.rewards, src.rewards)  # given in the log: kept
        for k in src.infos:
            assert np.allclose(got.infos[k], src.infos[k], rtol=1e-6, atol=1e-6), k
        assert np.array_equal(got.terminations, src.terminations)
        assert np.array_equal(got.truncations, src.truncations)
        assert got.meta["log_file"] == "session 1.csv" and not got.meta["reward_recomputed"]
    # Importing the same file again replaces its episodes instead of adding copies.
    import_logs([log], "sand", tmp_path / "data")
    assert len(store.load_episodes("excavrl/sand/imported-v0", tmp_path / "data")) == 2


def test_npz_import_recomputes_missing_rewards(tmp_path):
    ep = synthetic_episode(4, outcome="jammed")
    cols = episode_columns(ep)
    del cols["reward"], cols["max_contact_force_N"]
    cols["t_s"] = cols.pop("step") * 0.1 + 12.0
    np.savez(tmp_path / "log.npz", **cols)
    result = import_logs([tmp_path / "log.npz"], "sand", tmp_path / "data", build=False)
    got = result.episodes[0]
    assert result.datasets == [] and got.meta["reward_recomputed"]
    expected = recompute_rewards(ep.infos["depth_m"], ep.infos["wrench"], ep.infos["jammed"])
    assert np.allclose(got.rewards, expected)
    assert got.rewards[-1] < -1000  # the jam penalty on the last step
    force = np.hypot(ep.infos["wrench"][:, 0], ep.infos["wrench"][:, 1])
    assert np.allclose(got.infos["max_contact_force_N"], np.maximum.accumulate(force))


def test_recomputed_rewards_match_the_env_formula_by_hand():
    cfg = PenetrationConfig()
    # w1 (d_t - d_min)^2 + w2 ||thresholds||^2, thresholds (100 N, 100 N, 100 N m): 28
    bound = 400 * (0.05 + 0.15) ** 2 + 0.0004 * (100.0**2 + 100.0**2 + 100.0**2)
    assert cfg.step_cost_bound() == pytest.approx(bound)
    depth = np.array([0.0, 0.01, 0.05])
    wrench = np.array([[0, 0, 0], [10.0, 20.0, 0.0], [120.0, 0.0, 0.0]])
    r = recompute_rewards(depth, wrench, np.array([False, False, True]), cfg)
    assert r[0] == pytest.approx(-400 * 0.04**2 - 0.0004 * 500)  # -0.84
    assert r[1] == pytest.approx(-0.0004 * 120.0**2 - bound * (150 - 2))  # jammed at step 2
    floored = recompute_rewards(np.array([0.0, -1.0]), np.zeros((2, 3)), np.zeros(2, bool), cfg)
    assert floored[0] == pytest.approx(-bound)


def _problems(path, terrain="sand", **kw):
    with pytest.raises(ImportValidationError) as err:
        read_log(path, terrain, **kw)
    return str(err.value)


@pytest.mark.parametrize("column,change,expect", [
    ("F_z_N", lambda v: None, "missing column(s) F_z_N"),
    ("x_m", lambda v: np.where(np.arange(len(v)) == 3, np.nan, v), "column 'x_m' is empty or NaN at line 5"),
    ("x_m", lambda v: v * 1000 + 5.0, "column 'x_m' reaches |x_m| = "),
    ("pitch_rad", lambda v: np.degrees(v) * 40, "column 'pitch_rad' reaches"),
    ("F_x_N", lambda v: v / 1000, "looks like kilonewtons"),
    ("cmd_d_lim_x_m", lambda v: v * 1000, "column 'cmd_d_lim_x_m' is outside Table 1's [0.015, 0.03] m"),
    ("jammed", lambda v: np.where(np.arange(len(v)) == 2, 1.0, v), "before the episode's last row"),
    ("step", lambda v: v * 2, "column 'step' does not count up by 1"),
])
def test_each_bad_input_is_named_with_its_file_column_and_expected_form(tmp_path, column, change, expect):
    changes = {column: change}
    if column == "F_x_N":
        changes["F_z_N"] = lambda v: v / 1000
    log, _ = two_episode_csv(tmp_path / "bad.csv", **changes)
    msg = _problems(log)
    assert str(log) in msg and expect in msg, msg
    assert "nothing was stored" in msg
    forms = {"x_m": "metres", "pitch_rad": "radians", "F_x_N": "newtons", "cmd_d_lim_x_m": "milli-units"}
    if column in forms and "NaN" not in expect:
        assert f"{forms[column]}" in msg


def test_parameters_outside_table_1_can_be_clipped_with_a_warning(tmp_path):
    log, eps = two_episode_csv(tmp_path / "fast.csv", cmd_v_x_m_s=lambda v: np.where(np.isfinite(v), 0.12, v))
    assert "'cmd_v_x_m_s' is outside Table 1's [-0.1, 0.1] m/s" in _problems(log)
    episodes, notes = read_log(log, "sand", clip_params=True)
    assert any("cmd_v_x_m_s" in n and "clipped" in n for n in notes)
    assert np.all(episodes[0].actions[:, 0] == 1.0) and episodes[0].meta["params_clipped"]


def test_unreadable_cells_last_row_actions_and_unknown_formats(tmp_path):
    log, _ = two_episode_csv(tmp_path / "a.csv")
    text = log.read_text().splitlines()
    header = text[0].split(",")
    cells = text[3].split(",")
    cells[header.index("z_m")] = "12 mm"
    log.write_text("\n".join([*text[:3], ",".join(cells), *text[4:]]) + "\n")
    assert "column 'z_m' has unreadable cells (line 4: '12 mm')" in _problems(log)
    log2, _ = two_episode_csv(tmp_path / "b.csv", cmd_v_z_m_s=lambda v: np.nan_to_num(v, nan=-0.01))
    assert "'cmd_v_z_m_s' has a value on the episode's last row" in _problems(log2)
    (tmp_path / "c.json").write_text("{}")
    assert "expected a .csv or .npz file" in _problems(tmp_path / "c.json")
    np.savez(tmp_path / "d.npz", x_m=np.zeros(3), z_m=np.zeros(4))
    assert "different lengths" in _problems(tmp_path / "d.npz")


def test_a_failed_import_stores_nothing(tmp_path):
    data = tmp_path / "data"
    good, _ = two_episode_csv(tmp_path / "good.csv")
    import_logs([good], "sand", data)
    dd = store.DataDir(data)
    before = {p: p.read_bytes() for p in dd.root.rglob("*") if p.is_file()}
    links = {p: p.readlink() for p in dd.root.rglob("data") if p.is_symlink()}
    good2, _ = two_episode_csv(tmp_path / "good2.csv", seeds=(7, 8))
    bad, _ = two_episode_csv(tmp_path / "bad.csv", pitch_rad=lambda v: np.degrees(v) * 40)
    worse, _ = two_episode_csv(tmp_path / "worse.csv", depth_m=lambda v: None)
    with pytest.raises(ImportValidationError) as err:
        import_logs([good2, bad, worse], "sand", data)
    assert str(bad) in str(err.value) and str(worse) in str(err.value) and len(err.value.problems) >= 3
    after = {p: p.read_bytes() for p in dd.root.rglob("*") if p.is_file()}
    assert after == before
    assert {p: p.readlink() for p in dd.root.rglob("data") if p.is_symlink()} == links
    assert len(store.load_episodes("excavrl/sand/imported-v0", data)) == 2


def test_param_columns_carry_their_units():
    assert PARAM_COLUMNS == ("cmd_v_x_m_s", "cmd_F_lim_x_N", "cmd_d_lim_x_m", "cmd_w_pitch_rad_s",
                             "cmd_M_lim_pitch_Nm", "cmd_a_lim_pitch_rad", "cmd_v_z_m_s", "cmd_F_lim_z_N")


def test_the_example_in_the_docs_imports(tmp_path):
    text = (Path(__file__).resolve().parents[1] / "docs" / "data.md").read_text()
    log = tmp_path / "example.csv"
    log.write_text(text.split("```csv\n", 1)[1].split("```", 1)[0])
    (ep,), notes = read_log(log, "sand")
    assert notes == [] and ep.length == 2 and ep.truncations[-1] and ep.meta["reward_recomputed"]
    assert ep.infos["depth_m"][-1] == 0.004 and ep.infos["wrench"][1].tolist() == [-6.5, 18.2, 4.1]
