"""Minari storage: exact round trips, plain-Minari loading, combined datasets, errors, crash safety.

Synthetic episodes only: nothing here builds the physics environment.
"""

import dataclasses
import json
import os
import subprocess
import sys
import textwrap

import gymnasium as gym
import minari
import numpy as np
import pytest

from excavrl.data import store
from excavrl.data.episodes import INFO_FIELDS, OBS_NAMES, Episode, save_npz
from excavrl.primitives import PARAMETER_HIGH, PARAMETER_LOW, PARAMETER_NAMES, PARAMETER_UNITS
from excavrl.terrains import get_terrain


def synthetic_episode(seed: int, terrain: str = "sand", source: str = "scripted", steps: int | None = None,
                      outcome: str = "truncated", meta: dict | None = None) -> Episode:
    """A plausible episode (SI units inside the observation bounds); outcome: truncated, success, jammed."""
    rng = np.random.default_rng(seed)
    t = steps if steps is not None else int(rng.integers(5, 12))
    n = t + 1
    depth = np.linspace(0.0, 0.05 if outcome == "success" else 0.03, n)
    obs = np.column_stack([
        rng.uniform(-0.02, 0.02, n), -depth, rng.uniform(-0.1, 0.1, n),
        rng.uniform(-0.05, 0.05, n), rng.uniform(-0.03, 0.03, n), rng.uniform(-0.3, 0.3, n),
        rng.uniform(-20, 20, n), rng.uniform(5, 60, n), rng.uniform(-30, 30, n),
    ]).astype(np.float32)
    wrench = obs[:, 6:9].astype(np.float64)
    flags = np.zeros(n, bool)
    infos = {
        "depth_m": depth,
        "wrench": wrench,
        "max_contact_force_N": np.maximum.accumulate(np.hypot(wrench[:, 0], wrench[:, 1]) + 1.0),
        "jammed": flags.copy(),
        "success": flags.copy(),
    }
    term = np.zeros(t, bool)
    trunc = np.zeros(t, bool)
    if outcome in ("success", "jammed"):
        infos[outcome][-1] = True
        term[-1] = True
    else:
        trunc[-1] = True
    return Episode(observations=obs, actions=rng.uniform(-1, 1, (t, 8)).astype(np.float32),
                   rewards=-rng.uniform(0, 2, t), terminations=term, truncations=trunc, infos=infos,
                   terrain=terrain, source=source, seed=seed,
                   meta=meta if meta is not None else {"bed": seed % 8, "contact_x_m": 0.01 * (seed % 5)})


def assert_same_episode(a: Episode, b: Episode) -> None:
    for name in ("observations", "actions", "rewards", "terminations", "truncations"):
        x, y = getattr(a, name), getattr(b, name)
        assert x.dtype == y.dtype and x.shape == y.shape and np.array_equal(x, y), name
    assert set(a.infos) == set(b.infos)
    for k in a.infos:
        x, y = np.asarray(a.infos[k]), np.asarray(b.infos[k])
        assert x.dtype == y.dtype and x.shape == y.shape and np.array_equal(x, y), k
    assert (a.terrain, a.source, a.seed, a.meta) == (b.terrain, b.source, b.seed, b.meta)


@pytest.mark.parametrize("terrain,source", [("sand", "scripted"), ("marble_chips", "teleop")])
def test_round_trip_is_exact_including_infos_and_metadata(tmp_path, terrain, source):
    eps = [synthetic_episode(s, terrain, source, outcome=o)
           for s, o in zip((3, 0, 11), ("success", "jammed", "truncated"), strict=True)]
    eps[2].infos["note"] = np.array(["a", "bb", "", "ccc", "d", "e", "f", "g", "h", "i", "j", "k"][: eps[2].length + 1])
    for ep in eps[:2]:
        ep.infos["note"] = np.array(["x"] * (ep.length + 1))
    ds_id = store.dataset_id(terrain, source)
    path = store.build_dataset(eps, ds_id, tmp_path)
    assert path == tmp_path / "minari" / "excavrl" / terrain / f"{source}-v0"
    back = store.load_episodes(ds_id, tmp_path)
    assert [e.seed for e in back] == [0, 3, 11]  # canonical order: by key
    for a, b in zip(sorted(eps, key=lambda e: e.seed), back, strict=True):
        assert_same_episode(a, b)

    meta = store.read_metadata(ds_id, tmp_path)
    assert meta["excavrl_schema_version"] == store.SCHEMA_VERSION
    assert meta["excavrl_terrains"] == [terrain] and meta["excavrl_sources"] == [source]
    assert store.terrain_specs(meta) == {terrain: get_terrain(terrain)}
    assert meta["excavrl_seeds"] == [0, 3, 11]
    assert meta["excavrl_env_configs"][terrain]["reflex"] == {"force_x_N": 100.0, "force_z_N": 100.0,
                                                             "moment_pitch_Nm": 100.0}
    assert meta["excavrl_observation_names"] == list(OBS_NAMES)
    assert meta["excavrl_info_fields"]["wrench"] == [3] and set(INFO_FIELDS) <= set(meta["excavrl_info_fields"])
    params = meta["excavrl_action_parameters"]
    assert [p["name"] for p in params] == list(PARAMETER_NAMES)
    assert [p["unit"] for p in params] == list(PARAMETER_UNITS)
    assert np.allclose([p["low"] for p in params], PARAMETER_LOW)
    assert np.allclose([p["high"] for p in params], PARAMETER_HIGH)
    for pkg in ("mujoco", "gymnasium", "numpy", "excavrl", "python"):
        assert pkg in meta["excavrl_versions"]
    assert meta["total_episodes"] == 3 and meta["total_steps"] == sum(e.length for e in eps)


def test_plain_minari_loads_by_id_with_the_datasets_path(tmp_path, monkeypatch):
    eps = [synthetic_episode(s) for s in range(3)]
    store.build_dataset(eps, "excavrl/sand/scripted-v0", tmp_path)
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(store.DataDir(tmp_path).minari_root))
    ds = minari.load_dataset("excavrl/sand/scripted-v0")
    assert ds.total_episodes == 3 and ds.total_steps == sum(e.length for e in eps)
    assert ds.observation_space.shape == (9,) and ds.action_space == gym.spaces.Box(-1, 1, (8,), np.float32)
    first = next(ds.iterate_episodes())
    assert np.array_equal(first.observations, eps[0].observations)
    assert np.array_equal(first.infos["wrench"], eps[0].infos["wrench"])
    assert ds.env_spec.id == "excavrl/Penetration-v0" and ds.env_spec.kwargs == {"terrain": "sand"}
    assert "excavrl/sand/scripted-v0" in minari.list_local_datasets()
    # ... and without the variable, by path.
    monkeypatch.delenv("MINARI_DATASETS_PATH")
    by_path = minari.MinariDataset(store.dataset_data_path("excavrl/sand/scripted-v0", tmp_path))
    assert len(by_path) == 3


def test_combined_datasets_hold_their_terrains_and_sources(tmp_path):
    dd = store.DataDir(tmp_path)
    staged = [synthetic_episode(0, "sand", "teleop"), synthetic_episode(1, "sand", "scripted"),
              synthetic_episode(2, "sand", "scripted"), synthetic_episode(0, "pea_pebbles", "scripted"),
              synthetic_episode(0, "fragmented_rocks", "scripted")]
    for ep in staged:
        store.commit_episode(ep, dd)
    built = store.rebuild_datasets(dd, "sand", "scripted")
    assert built == ["excavrl/sand/scripted-v0", "excavrl/sand/all-v0", store.TRAINING_DATASET_ID]
    store.rebuild_datasets(dd, "fragmented_rocks", "scripted")
    sand_all = store.load_episodes("excavrl/sand/all-v0", dd)
    assert [(e.source, e.seed) for e in sand_all] == [("scripted", 1), ("scripted", 2), ("teleop", 0)]
    training = store.load_episodes(store.TRAINING_DATASET_ID, dd)
    assert [(e.terrain, e.source, e.seed) for e in training] == [
        ("sand", "scripted", 1), ("sand", "scripted", 2), ("sand", "teleop", 0), ("pea_pebbles", "scripted", 0)]
    meta = store.read_metadata(store.TRAINING_DATASET_ID, dd)
    assert meta["excavrl_terrains"] == ["sand", "pea_pebbles"] and set(meta["excavrl_terrain_specs"]) == {
        "sand", "pea_pebbles"}
    assert set(meta["excavrl_env_configs"]) == {"sand", "pea_pebbles"}
    assert store.read_metadata("excavrl/sand/all-v0", dd)["excavrl_sources"] == ["scripted", "teleop"]
    assert store.list_datasets(dd) == sorted(["excavrl/sand/scripted-v0", "excavrl/sand/all-v0",
                                              "excavrl/fragmented_rocks/scripted-v0",
                                              "excavrl/fragmented_rocks/all-v0", store.TRAINING_DATASET_ID])
    with pytest.raises(store.DatasetError, match="does not belong"):
        store.build_dataset([synthetic_episode(0, "sand", "teleop")], "excavrl/sand/scripted-v0", dd)
    with pytest.raises(store.DatasetError, match="distinct"):
        store.build_dataset([synthetic_episode(4), synthetic_episode(4)], "excavrl/sand/scripted-v0", dd)


def _edit_metadata(tmp_path, ds_id, **changes):
    path = store.dataset_data_path(ds_id, tmp_path) / "metadata.json"
    meta = json.loads(path.read_text())
    meta.update(changes)
    path.write_text(json.dumps(meta))
    return path.parent


def test_another_schema_version_is_a_clear_error(tmp_path):
    store.build_dataset([synthetic_episode(0)], "excavrl/sand/scripted-v0", tmp_path)
    data = _edit_metadata(tmp_path, "excavrl/sand/scripted-v0", excavrl_schema_version=99)
    with pytest.raises(store.DatasetError) as err:
        store.load_episodes("excavrl/sand/scripted-v0", tmp_path)
    msg = str(err.value)
    assert str(data) in msg and "'excavrl_schema_version' is 99" in msg and f"expected {store.SCHEMA_VERSION}" in msg
    # Rebuilding from staging is the remedy the message names.
    store.commit_episode(synthetic_episode(0), tmp_path)
    store.rebuild_from_staging(tmp_path, "excavrl/sand/scripted-v0")
    assert len(store.load_episodes("excavrl/sand/scripted-v0", tmp_path)) == 1


@pytest.mark.parametrize("field,dim", [("observation_space", 9), ("action_space", 8)])
def test_mismatched_dimensions_are_a_clear_error(tmp_path, field, dim):
    from minari.serialization import serialize_space

    store.build_dataset([synthetic_episode(0)], "excavrl/sand/scripted-v0", tmp_path)
    data = _edit_metadata(tmp_path, "excavrl/sand/scripted-v0",
                          **{field: serialize_space(gym.spaces.Box(-1, 1, (dim - 2,), np.float32))})
    with pytest.raises(store.DatasetError) as err:
        store.load_episodes("excavrl/sand/scripted-v0", tmp_path)
    msg = str(err.value)
    assert str(data) in msg and repr(field) in msg and f"shape ({dim},)" in msg


def test_missing_dataset_and_bad_ids_name_what_to_do(tmp_path):
    with pytest.raises(store.DatasetError, match="No dataset excavrl/sand/teleop-v0 at .*excavrl collect"):
        store.load_episodes("excavrl/sand/teleop-v0", tmp_path)
    for bad in ("sand/scripted-v0", "excavrl/lava/scripted-v0", "excavrl/sand/robot-v0", "excavrl/sand/scripted-v1"):
        with pytest.raises(store.DatasetError):
            store.parse_dataset_id(bad)
    assert store.parse_dataset_id("excavrl/sand/all-v0") == (("sand",), store.SOURCES)
    assert "fragmented_rocks" not in store.parse_dataset_id(store.TRAINING_DATASET_ID)[0]


def test_a_failed_rebuild_keeps_the_old_dataset_loadable(tmp_path, monkeypatch):
    from minari.dataset._storages.hdf5_storage import HDF5Storage

    ds_id = "excavrl/sand/scripted-v0"
    old = [synthetic_episode(s) for s in range(3)]
    store.build_dataset(old, ds_id, tmp_path)
    original = HDF5Storage.update_episodes

    def half_then_fail(self, episodes):
        original(self, list(episodes)[:2])  # the new file is half written...
        raise OSError("disk full")  # ... when the build fails

    monkeypatch.setattr(HDF5Storage, "update_episodes", half_then_fail)
    with pytest.raises(OSError, match="disk full"):
        store.build_dataset([synthetic_episode(s) for s in range(6)], ds_id, tmp_path)
    monkeypatch.undo()
    for a, b in zip(old, store.load_episodes(ds_id, tmp_path), strict=True):
        assert_same_episode(a, b)
    ds_dir = store.DataDir(tmp_path).dataset_path(ds_id)
    assert [p.name for p in ds_dir.iterdir() if p.name.startswith(".data-")] == [os.readlink(ds_dir / "data")]


def test_a_killed_rebuild_keeps_the_old_dataset_and_the_next_build_cleans_up(tmp_path):
    ds_id = "excavrl/sand/scripted-v0"
    old = [synthetic_episode(s) for s in range(2)]
    store.build_dataset(old, ds_id, tmp_path)
    script = textwrap.dedent(f"""
        import sys, time
        sys.path.insert(0, {os.path.dirname(__file__)!r})
        from minari.dataset._storages.hdf5_storage import HDF5Storage
        from test_data_store import synthetic_episode
        from excavrl.data import store
        original = HDF5Storage.update_episodes
        def stall(self, episodes):
            original(self, list(episodes)[:1])
            print("WRITING", flush=True)
            time.sleep(120)
        HDF5Storage.update_episodes = stall
        store.build_dataset([synthetic_episode(s) for s in range(5)], {ds_id!r}, {str(tmp_path)!r})
    """)
    with subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True) as proc:
        try:
            assert proc.stdout.readline().strip() == "WRITING"
        finally:
            proc.kill()  # SIGKILL: no cleanup runs
    ds_dir = store.DataDir(tmp_path).dataset_path(ds_id)
    assert len([p for p in ds_dir.iterdir() if p.name.startswith(".data-")]) == 2  # old + the killed build
    assert len(store.load_episodes(ds_id, tmp_path)) == 2
    assert len(minari.MinariDataset(ds_dir / "data")) == 2
    store.build_dataset([synthetic_episode(s) for s in range(4)], ds_id, tmp_path)
    assert len(store.load_episodes(ds_id, tmp_path)) == 4
    assert [p.name for p in ds_dir.iterdir() if p.name.startswith(".data-")] == [os.readlink(ds_dir / "data")]


def test_sync_appends_in_order_and_equals_a_rebuild(tmp_path, monkeypatch):
    ds_id = "excavrl/sand/scripted-v0"
    full_builds = []
    write_new = store._write_new
    monkeypatch.setattr(store, "_write_new", lambda *a: (full_builds.append(1), write_new(*a)))
    for seed in (0, 1, 2, 5):
        store.commit_episode(synthetic_episode(seed), tmp_path)
        store.sync_dataset(tmp_path, ds_id)
    assert len(full_builds) == 1  # the first; later seeds were appended
    store.sync_dataset(tmp_path, ds_id)  # up to date: nothing written
    assert len(full_builds) == 1
    store.commit_episode(synthetic_episode(3), tmp_path)  # sorts before 5: rebuilt
    store.sync_dataset(tmp_path, ds_id)
    assert len(full_builds) == 2
    store.commit_episode(synthetic_episode(9), tmp_path)
    store.sync_dataset(tmp_path, ds_id)
    synced, synced_meta = store.load_episodes(ds_id, tmp_path), store.read_metadata(ds_id, tmp_path)
    assert [e.seed for e in synced] == [0, 1, 2, 3, 5, 9] and len(full_builds) == 2
    store.rebuild_from_staging(tmp_path, ds_id)
    rebuilt, rebuilt_meta = store.load_episodes(ds_id, tmp_path), store.read_metadata(ds_id, tmp_path)
    for a, b in zip(synced, rebuilt, strict=True):
        assert_same_episode(a, b)
    differ = {k for k in synced_meta.keys() | rebuilt_meta.keys() if synced_meta.get(k) != rebuilt_meta.get(k)}
    assert differ <= {"dataset_size"}


def test_staging_skips_tmp_leftovers_and_moves_corrupt_files_aside(tmp_path):
    dd = store.DataDir(tmp_path)
    for seed in (2, 10, 1):
        store.commit_episode(synthetic_episode(seed), dd)
    folder = dd.staging_dir("sand", "scripted")
    (folder / "ep_7.npz").write_bytes(b"not a zip file")
    leftover = folder / "ep_8.npzq1w2e3.tmp"
    leftover.write_bytes(b"half")
    save_npz(synthetic_episode(4, source="teleop"), folder / "ep_4.npz")  # in the wrong folder
    with pytest.warns(store.StagingWarning) as record:
        scan = store.scan_staging(dd, "sand", "scripted")
    assert [e.seed for e in scan.episodes] == [1, 2, 10]
    assert scan.leftovers == [leftover] and leftover.exists()
    assert scan.corrupt == [folder / "ep_7.npz.corrupt"] and scan.corrupt[0].read_bytes() == b"not a zip file"
    assert not (folder / "ep_7.npz").exists()
    assert scan.misplaced == [folder / "ep_4.npz"]
    text = "\n".join(str(w.message) for w in record)
    for name in ("ep_8.npzq1w2e3.tmp", "ep_7.npz", "ep_4.npz"):
        assert str(folder / name) in text


def test_check_writable_names_the_folder_and_the_remedy(tmp_path, monkeypatch):
    blocker = tmp_path / "a_file"
    blocker.write_text("")
    with pytest.raises(store.DataDirError) as err:
        store.check_writable(blocker / "data")
    assert str(blocker / "data") in str(err.value) and store.DATA_DIR_ENV in str(err.value)
    assert store.check_writable(tmp_path / "fresh" / "data").is_dir()

    monkeypatch.setattr(store.os, "access", lambda *a, **k: False)
    monkeypatch.setattr(store, "_write_new", lambda *a: pytest.fail("built despite an unwritable folder"))
    with pytest.raises(store.DataDirError, match="not writable"):
        store.build_dataset([synthetic_episode(0)], "excavrl/sand/scripted-v0", tmp_path / "d")


def test_default_data_dir_follows_the_environment(tmp_path, monkeypatch):
    monkeypatch.setenv(store.DATA_DIR_ENV, str(tmp_path / "x"))
    assert store.default_data_dir() == tmp_path / "x"
    assert store.as_data_dir(None).minari_root == tmp_path / "x" / "minari"
    monkeypatch.delenv(store.DATA_DIR_ENV)
    assert "excavrl" in str(store.default_data_dir())
    ep = synthetic_episode(5, meta={})
    assert store.DataDir(tmp_path).path_for(ep) == tmp_path / "staging" / "sand" / "scripted" / "ep_5.npz"
    with pytest.raises(store.DatasetError, match="log_key"):
        store.episode_key(dataclasses.replace(ep, seed=-1, source="imported"))
    assert store.episode_key(dataclasses.replace(ep, seed=-1, meta={"log_key": "run3-ab12"})) == "run3-ab12"
