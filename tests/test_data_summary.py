"""Dataset summary: the JSON's fields and numbers, the PNGs, the rich table."""

import json

import numpy as np
import pytest
from rich.console import Console
from test_data_store import synthetic_episode

from excavrl.data import store
from excavrl.data.summary import PLOTS, SUMMARY_FILE, summarize, summary_table


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory):
    dd = store.DataDir(tmp_path_factory.mktemp("summary") / "data")
    outcomes = {("sand", "scripted"): ["success", "success", "jammed", "truncated"],
                ("sand", "teleop"): ["success", "truncated"],
                ("pea_pebbles", "scripted"): ["jammed", "jammed", "success"]}
    for (terrain, source), outs in outcomes.items():
        for seed, outcome in enumerate(outs):
            store.commit_episode(synthetic_episode(seed, terrain, source, outcome=outcome), dd)
        store.rebuild_datasets(dd, terrain, source)
    return dd


@pytest.fixture(scope="module")
def summarized(data_dir):
    seen = []
    out = data_dir.root.parent / "report"
    return summarize(data_dir, out, progress=seen.append), out, seen


def test_summary_json_has_every_statistic_and_the_plots_exist(summarized):
    summary, out, seen = summarized
    assert seen == ["excavrl/sand/scripted-v0", "excavrl/sand/teleop-v0", "excavrl/pea_pebbles/scripted-v0"]
    assert json.loads((out / SUMMARY_FILE).read_text()) == json.loads(json.dumps(summary))
    rows = {(d["terrain"], d["source"]): d for d in summary["datasets"]}
    assert set(rows) == {("sand", "scripted"), ("sand", "teleop"), ("pea_pebbles", "scripted")}
    eps = [synthetic_episode(s, "sand", "scripted", outcome=o)
           for s, o in enumerate(["success", "success", "jammed", "truncated"])]
    returns = np.array([e.episode_return for e in eps])
    lengths = np.array([e.length for e in eps])
    forces = np.array([e.infos["max_contact_force_N"].max() for e in eps])
    row = rows[("sand", "scripted")]
    assert row["episodes"] == 4 and row["transitions"] == lengths.sum()
    assert row["success_rate"] == 0.5 and row["jam_rate"] == 0.25
    assert row["return_mean"] == pytest.approx(returns.mean()) and row["return_std"] == pytest.approx(returns.std())
    assert (row["return_min"], row["return_max"]) == pytest.approx((returns.min(), returns.max()))
    assert (row["length_mean"], row["length_std"]) == pytest.approx((lengths.mean(), lengths.std()))
    assert row["max_contact_force_mean_N"] == pytest.approx(forces.mean())
    assert row["max_contact_force_max_N"] == pytest.approx(forces.max())
    assert rows[("pea_pebbles", "scripted")]["jam_rate"] == pytest.approx(2 / 3)
    combined = {c["dataset_id"]: c["episodes"] for c in summary["combined"]}
    assert combined == {"excavrl/sand/all-v0": 6, "excavrl/pea_pebbles/all-v0": 3, store.TRAINING_DATASET_ID: 9}
    assert "mujoco" in summary["versions"]
    for name in PLOTS:
        png = out / name
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 5000
    assert sorted(summary["plots"]) == sorted(q for q, _ in PLOTS.values())


def test_summary_table_renders_every_dataset(summarized):
    console = Console(record=True, width=200)
    console.print(summary_table(summarized[0]))
    text = console.export_text()
    for word in ("pea_pebbles", "teleop", "50%", "excavrl/training/all-v0 (9 episodes)"):
        assert word in text


def test_an_empty_data_folder_gives_an_empty_summary(tmp_path):
    summary = summarize(tmp_path / "nothing", tmp_path / "r")
    assert summary["datasets"] == [] and summary["plots"] == {}
    assert not list((tmp_path / "r").glob("*.png")) and (tmp_path / "r" / SUMMARY_FILE).exists()
    console = Console(record=True, width=200)
    console.print(summary_table(summary))
    assert "No datasets yet" in console.export_text()
