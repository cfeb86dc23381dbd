"""Collection: deterministic whatever the worker count, resumable after SIGKILL, Minari-loadable."""

import json
import os
import signal
import subprocess
import sys
import time

import minari
import numpy as np
import pytest

from excavrl.data import store
from excavrl.data.collect import CollectionRequest, collect


def test_seeds_are_fixed_by_request_and_errors_name_the_field():
    assert CollectionRequest("sand", "scripted", 3, 5).seeds() == [5, 6, 7]
    assert CollectionRequest("sand", "teleop", 2).seeds() == [1_000_000, 1_000_001]
    with pytest.raises(ValueError, match="Unknown source 'joystick'"):
        CollectionRequest("sand", "joystick", 3)
    with pytest.raises(ValueError, match="Unknown terrain"):
        CollectionRequest("gravel", "scripted", 3)
    assert len(CollectionRequest("sand", "scripted", 1, 999_999).seeds()) == 1  # the range's last seed
    with pytest.raises(ValueError, match="seed=999999, episodes=2"):  # would reach into the teleop range
        CollectionRequest("sand", "scripted", 2, 999_999)


def test_same_data_with_one_or_two_workers(tmp_path, monkeypatch):
    reqs = [CollectionRequest("sand", "scripted", 2), CollectionRequest("sand", "teleop", 1)]
    monkeypatch.chdir(tmp_path)
    collect(reqs, "w1", workers=1)  # a relative data folder works too
    collect(reqs, tmp_path / "w2", workers=2)
    for src in ("scripted", "teleop"):
        a = store.staged_episodes(tmp_path / "w1", "sand", src)
        b = store.staged_episodes(tmp_path / "w2", "sand", src)
        assert [e.seed for e in a] == [e.seed for e in b]
        for x, y in zip(a, b, strict=True):
            np.testing.assert_array_equal(x.observations, y.observations)
            np.testing.assert_array_equal(x.actions, y.actions)


def test_sigkill_mid_collection_then_resume(tmp_path):
    data = tmp_path / "data"
    cmd = [sys.executable, "-m", "excavrl.cli", "collect", "--terrain", "sand", "--source", "scripted",
           "--episodes", "6", "--workers", "2", "--data-dir", str(data)]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    staging = data / "staging" / "sand" / "scripted"
    deadline = time.time() + 300
    while time.time() < deadline and len(list(staging.glob("ep_*.npz"))) < 2:
        time.sleep(0.2)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    done_before = len(list(staging.glob("ep_*.npz")))
    assert 2 <= done_before < 6, "the kill should land mid-way"
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, timeout=600)
    episodes = store.staged_episodes(data, "sand", "scripted")
    assert sorted(e.seed for e in episodes) == list(range(6))
    os.environ["MINARI_DATASETS_PATH"] = str(data / "minari")
    try:
        ds = minari.load_dataset("excavrl/sand/scripted-v0")
        assert ds.total_episodes == 6
        assert sum(len(e.actions) for e in ds.iterate_episodes()) == sum(e.length for e in episodes)
    finally:
        del os.environ["MINARI_DATASETS_PATH"]


def test_episodes_of_another_demonstrator_version_are_never_mixed_in(tmp_path, monkeypatch):
    from excavrl.policies.operator import SimulatedOperator

    req = [CollectionRequest("sand", "teleop", 1)]
    collect(req, tmp_path, workers=1)
    (ep,) = store.staged_episodes(tmp_path, "sand", "teleop")
    assert ep.meta["demonstrator_version"] == SimulatedOperator.version
    before = {p: p.read_bytes() for p in tmp_path.rglob("*") if p.is_file()}
    monkeypatch.setattr(SimulatedOperator, "version", SimulatedOperator.version + 1)
    more = [CollectionRequest("sand", "teleop", 2)]
    with pytest.raises(ValueError, match=r"demonstrator version \d+; this excavrl's teleop demonstrator is version"):
        collect(more, tmp_path, workers=1)
    assert {p: p.read_bytes() for p in tmp_path.rglob("*") if p.is_file()} == before  # nothing touched


def test_episodes_of_other_physics_are_never_mixed_in(tmp_path, monkeypatch):
    """A changed halt threshold (or terrain spec, or reward) is other physics: refused, nothing touched."""
    from excavrl.control.reflex import ReflexConfig
    from excavrl.data import collect as collect_module
    from excavrl.envs import PenetrationConfig
    from excavrl.envs.config import physics_key

    lower_halt = PenetrationConfig(terrain="sand", reflex=ReflexConfig(force_z_N=80.0))
    assert physics_key("sand", lower_halt) != physics_key("sand") == physics_key("sand", PenetrationConfig("sand"))
    collect([CollectionRequest("sand", "scripted", 1)], tmp_path, workers=1)
    (ep,) = store.staged_episodes(tmp_path, "sand", "scripted")
    assert ep.meta["physics_key"] == physics_key("sand")
    before = {p: p.read_bytes() for p in tmp_path.rglob("*") if p.is_file()}
    monkeypatch.setattr(collect_module, "physics_key", lambda terrain: physics_key(terrain, lower_halt))
    with pytest.raises(ValueError, match=r"recorded with other physics .* remove .*staging/sand/scripted"):
        collect([CollectionRequest("sand", "scripted", 2)], tmp_path, workers=1)
    assert {p: p.read_bytes() for p in tmp_path.rglob("*") if p.is_file()} == before


def test_remove_stale_drops_only_the_pairs_another_demonstrator_recorded(tmp_path, monkeypatch):
    """The pipeline's re-collection after an operator change keeps the scripted episodes and rebuilds the rest."""
    from excavrl.data.collect import remove_stale
    from excavrl.policies.operator import SimulatedOperator

    reqs = [CollectionRequest("sand", "scripted", 2), CollectionRequest("sand", "teleop", 1)]
    collect(reqs, tmp_path, workers=1)
    scripted = {p: p.read_bytes() for p in store.DataDir(tmp_path).staging_dir("sand", "scripted").iterdir()}
    assert remove_stale(reqs, tmp_path) == []
    monkeypatch.setattr(SimulatedOperator, "version", SimulatedOperator.version + 1)
    assert remove_stale(reqs, tmp_path) == ["sand/teleop"]
    assert store.staged_episodes(tmp_path, "sand", "teleop") == []
    assert {p: p.read_bytes() for p in store.DataDir(tmp_path).staging_dir("sand", "scripted").iterdir()} == scripted
    collect(reqs, tmp_path, workers=1)  # re-collects the teleop episode; the combined datasets are rebuilt
    (ep,) = store.load_episodes("excavrl/sand/teleop-v0", tmp_path)
    assert ep.meta["demonstrator_version"] == SimulatedOperator.version
    assert [e.source for e in store.load_episodes("excavrl/sand/all-v0", tmp_path)] == ["scripted"] * 2 + ["teleop"]


def test_collect_json_reports_throughput_and_the_hosts_steal(tmp_path):
    from typer.testing import CliRunner

    from excavrl.cli import app

    out = tmp_path / "collect.json"
    result = CliRunner().invoke(app, ["collect", "--terrain", "sand", "--source", "scripted", "--episodes", "2",
                                      "--workers", "1", "--data-dir", str(tmp_path / "data"), "--json", str(out)])
    assert result.exit_code == 0, result.output
    report = json.loads(out.read_text())
    assert report["collected"] == 2 and report["transitions_total"] > 2
    assert report["transitions_per_s"] == pytest.approx(report["transitions_total"] / report["wall_time_s"])
    assert set(report["cpu_share"]) == {"steal_fraction", "busy_fraction"}


def test_copy_recorded_takes_only_episodes_this_excavrl_would_record(tmp_path):
    """A copy from another data folder (the shipped datasets) is the episode a collect would
    simulate: same key, physics and demonstrator; anything else stays behind, the source untouched."""
    import dataclasses

    from excavrl.data.collect import copy_recorded
    from excavrl.data.episodes import save_npz

    shipped, run = tmp_path / "shipped", tmp_path / "run"
    collect([CollectionRequest("sand", "scripted", 3)], shipped, workers=1)
    src = store.DataDir(shipped)
    ep1 = store.staged_episodes(shipped, "sand", "scripted")[1]
    save_npz(dataclasses.replace(ep1, meta={**ep1.meta, "physics_key": "other"}),
             src.episode_path("sand", "scripted", 1))
    src.episode_path("sand", "scripted", 2).write_bytes(b"truncated")
    before = {p: p.read_bytes() for p in shipped.rglob("*") if p.is_file()}

    report = copy_recorded([CollectionRequest("sand", "scripted", 4)], shipped, run)
    assert (report["copied"], report["not_copied"]) == (1, 2)  # seed 3 is not there: nothing to say
    assert "physics_key" in report["why"] and "ep_1.npz" in report["why"]
    assert sorted(p.name for p in store.DataDir(run).staging_dir("sand", "scripted").iterdir()) == ["ep_0.npz"]
    assert {p: p.read_bytes() for p in shipped.rglob("*") if p.is_file()} == before
    assert copy_recorded([CollectionRequest("sand", "scripted", 4)], shipped, run)["copied"] == 0  # already there
    assert copy_recorded([CollectionRequest("sand", "scripted", 4)], tmp_path / "nowhere", run)["copied"] == 0

    assert (store.DataDir(run).episode_path("sand", "scripted", 0).read_bytes()
            == src.episode_path("sand", "scripted", 0).read_bytes())
