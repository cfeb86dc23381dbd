"""Damaged files: every file excavrl reads back is checked, and a damaged one is named, repaired or refused.

Each test damages one file the way a full disk, a kill or a stray editor does (truncation,
garbage bytes, an edited field), runs the public function (and the CLI where it is cheap),
and checks the outcome: the rebuilt result, or one clear error naming the file and the
command that repairs it; and that the damaged file is kept aside, never deleted.
"""

import json
import warnings

import numpy as np
import pytest
from test_data_import import two_episode_csv
from test_data_store import assert_same_episode, synthetic_episode
from typer.testing import CliRunner

from excavrl.cli import app
from excavrl.data import store
from excavrl.data.collect import CollectionRequest, collect, make_source_policy
from excavrl.data.summary import summarize
from excavrl.envs.config import physics_key

DS = "excavrl/sand/scripted-v0"


def demo_episode(seed: int):
    """A synthetic scripted episode `collect` accepts as its own (this demonstrator, this physics)."""
    return synthetic_episode(seed, meta={"bed": seed % 8, "physics_key": physics_key("sand"),
                                         "demonstrator_version": make_source_policy("scripted").version})


def staged_data(tmp_path, seeds=range(4)):
    for s in seeds:
        store.commit_episode(demo_episode(s), tmp_path)
    store.sync_dataset(tmp_path, DS)
    return store.dataset_data_path(DS, tmp_path)


def truncate(path, keep: float = 0.5) -> bytes:
    raw = path.read_bytes()
    path.write_bytes(raw[: int(len(raw) * keep)])
    return raw


def corrupt_asides(tmp_path):
    return sorted(store.DataDir(tmp_path).dataset_path(DS).glob("data.corrupt*"))


# --------------------------------------------------------------------------- Minari datasets


@pytest.mark.parametrize("damage", ["truncate", "garbage", "fewer_episodes"])
def test_a_damaged_dataset_is_refused_by_readers_naming_it_and_the_repair(tmp_path, damage):
    data = staged_data(tmp_path)
    h5 = data / "main_data.hdf5"
    if damage == "truncate":
        truncate(h5)
    elif damage == "garbage":
        h5.write_bytes(b"\0garbage" * 1000)
    else:  # metadata.json counts an episode the file does not hold
        meta = json.loads((data / "metadata.json").read_text())
        meta["total_episodes"] += 1
        meta["excavrl_episode_keys"].append("sand/scripted/99")
        (data / "metadata.json").write_text(json.dumps(meta))
    assert store.dataset_damage(data) is not None
    for read in (store.open_dataset, store.load_episodes):
        with pytest.raises(store.DamagedDatasetError) as err:
            read(DS, tmp_path)
        msg = str(err.value)
        assert str(data) in msg and "damaged" in msg
        assert f"excavrl collect --terrain sand --source scripted --episodes 0 --data-dir {tmp_path}" in msg


def test_sync_moves_a_truncated_dataset_aside_and_rebuilds_it_from_staging(tmp_path):
    data = staged_data(tmp_path)
    before = store.load_episodes(DS, tmp_path)
    raw = truncate(data / "main_data.hdf5")
    damaged = (data / "main_data.hdf5").read_bytes()
    with pytest.warns(store.DatasetRepairWarning, match="damaged.*moved its files aside"):
        store.sync_dataset(tmp_path, DS)
    after = store.load_episodes(DS, tmp_path)
    assert len(after) == len(before) == 4
    for a, b in zip(before, after, strict=True):
        assert_same_episode(a, b)
    (aside,) = corrupt_asides(tmp_path)
    assert (aside / "main_data.hdf5").read_bytes() == damaged and len(damaged) < len(raw)  # kept as found
    # Whole again: the next sync changes nothing and warns nothing.
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        store.sync_dataset(tmp_path, DS)
    assert corrupt_asides(tmp_path) == [aside]


def test_collect_repairs_a_truncated_dataset_then_appends(tmp_path):
    """The user's report: the same collect rerun must not trust metadata.json; a larger one must not crash."""
    data = staged_data(tmp_path, range(12))
    truncate(data / "main_data.hdf5")
    with pytest.warns(store.DatasetRepairWarning):
        report = collect([CollectionRequest("sand", "scripted", 12)], tmp_path, workers=1)
    assert report["collected"] == 0 and report["stats"]["sand/scripted"]["episodes"] == 12
    assert len(store.load_episodes(DS, tmp_path)) == 12 and len(corrupt_asides(tmp_path)) == 1


def test_cli_collect_and_summary_repair_a_truncated_dataset(tmp_path):
    data = staged_data(tmp_path, range(3))
    truncate(data / "main_data.hdf5")
    runner = CliRunner()
    result = runner.invoke(app, ["data", "summary", "--data-dir", str(tmp_path), "--out", str(tmp_path / "s")])
    assert result.exit_code == 0, result.output
    summary = json.loads((tmp_path / "s" / "summary.json").read_text())
    assert [d["episodes"] for d in summary["datasets"] if d["dataset_id"] == DS] == [3]
    assert len(corrupt_asides(tmp_path)) == 1
    truncate(store.dataset_data_path(DS, tmp_path) / "main_data.hdf5")
    result = runner.invoke(app, ["collect", "--terrain", "sand", "--source", "scripted", "--episodes", "3",
                                 "--workers", "1", "--data-dir", str(tmp_path)])
    assert result.exit_code == 0, result.output
    assert len(store.load_episodes(DS, tmp_path)) == 3 and len(corrupt_asides(tmp_path)) == 2


def test_summary_of_a_damaged_dataset_with_nothing_staged_is_one_clear_error(tmp_path):
    data = staged_data(tmp_path, range(2))
    for p in store.DataDir(tmp_path).staging_dir("sand", "scripted").iterdir():
        p.unlink()
    truncate(data / "main_data.hdf5")
    with pytest.raises(store.DamagedDatasetError, match="damaged") as err:
        summarize(tmp_path, tmp_path / "s")
    assert str(data) in str(err.value)
    result = CliRunner().invoke(app, ["data", "summary", "--data-dir", str(tmp_path), "--out", str(tmp_path / "s")])
    assert result.exit_code == 2 and "damaged" in result.output and "Traceback" not in result.output


# --------------------------------------------------------------------------- staged episodes


@pytest.mark.parametrize("damage", ["truncate", "garbage", "missing_key", "wrong_shape", "bad_header"])
def test_a_damaged_staged_episode_is_moved_aside_with_a_warning(tmp_path, damage):
    for s in range(4):
        store.commit_episode(demo_episode(s), tmp_path)
    path = store.DataDir(tmp_path).episode_path("sand", "scripted", 3)
    if damage == "truncate":
        truncate(path, 0.6)
    elif damage == "garbage":
        raw = bytearray(path.read_bytes())
        raw[200:400] = b"\xff" * 200
        path.write_bytes(bytes(raw))
    else:
        with np.load(path) as z:
            arrays = {k: z[k] for k in z.files}
        if damage == "missing_key":
            del arrays["actions"]
        elif damage == "wrong_shape":
            arrays["observations"] = arrays["observations"][:, :5]
        else:
            arrays["header_json"] = np.frombuffer(b'{"format_version": 1}', np.uint8)
        np.savez(path, **arrays)
    damaged = path.read_bytes()
    with pytest.raises(store.EpisodeError, match=str(path)):
        store.load_npz(path)
    with pytest.warns(store.StagingWarning, match=f"Moved the corrupt episode {path}.*excavrl collect"):
        scan = store.scan_staging(tmp_path, "sand", "scripted")
    assert [e.seed for e in scan.episodes] == [0, 1, 2]
    assert scan.corrupt == [path.with_name("ep_3.npz.corrupt")] and scan.corrupt[0].read_bytes() == damaged
    assert not path.exists()


def test_a_second_corrupt_copy_never_overwrites_the_first(tmp_path):
    folder = store.DataDir(tmp_path).staging_dir("sand", "scripted")
    folder.mkdir(parents=True)
    for text in (b"first", b"second"):
        (folder / "ep_3.npz").write_bytes(text)
        with pytest.warns(store.StagingWarning):
            store.scan_staging(tmp_path, "sand", "scripted")
    assert (folder / "ep_3.npz.corrupt").read_bytes() == b"first"
    assert (folder / "ep_3.npz.corrupt-2").read_bytes() == b"second"


def test_train_and_import_go_past_a_truncated_staged_episode(tmp_path):
    """`train` reads staging through the pipeline's demonstrations(); `import` syncs the datasets."""
    from excavrl.data.importer import import_logs
    from excavrl.pipeline.commands import demonstrations

    for s in range(3):
        store.commit_episode(demo_episode(s), tmp_path)
    path = store.DataDir(tmp_path).episode_path("sand", "scripted", 1)
    truncate(path)
    with pytest.warns(store.StagingWarning, match="corrupt"):
        eps = demonstrations("sand", str(tmp_path))
    assert sorted(e.seed for e in eps) == [0, 2] and path.with_name("ep_1.npz.corrupt").exists()
    truncate(store.DataDir(tmp_path).episode_path("sand", "scripted", 2))
    log, _ = two_episode_csv(tmp_path / "log.csv")
    with pytest.warns(store.StagingWarning, match="corrupt"):
        result = import_logs([log], "sand", tmp_path)
    assert "excavrl/sand/all-v0" in result.datasets
    assert [e.source for e in store.load_episodes("excavrl/sand/all-v0", tmp_path)] == ["scripted"] + ["imported"] * 2
    assert [e.seed for e in store.staged_episodes(tmp_path, "sand", "scripted")] == [0]


def test_collect_recollects_a_corrupt_episode_byte_for_byte(tmp_path):
    """The re-collected episode is the file an undamaged run wrote (collection is deterministic)."""
    collect([CollectionRequest("sand", "scripted", 2)], tmp_path, workers=1)
    path = store.DataDir(tmp_path).episode_path("sand", "scripted", 1)
    original = path.read_bytes()
    before = store.load_episodes(DS, tmp_path)
    truncate(path)
    with pytest.warns(store.StagingWarning, match="corrupt"):
        report = collect([CollectionRequest("sand", "scripted", 2)], tmp_path, workers=1)
    assert report["collected"] == 1 and report["stats"]["sand/scripted"]["episodes"] == 2
    assert path.read_bytes() == original
    assert path.with_name("ep_1.npz.corrupt").stat().st_size < len(original)
    for a, b in zip(before, store.load_episodes(DS, tmp_path), strict=True):
        assert_same_episode(a, b)


# --------------------------------------------------------------------------- collect's report


def test_collect_reports_what_the_dataset_holds_not_what_was_asked(tmp_path):
    staged_data(tmp_path, range(12))
    report = collect([CollectionRequest("sand", "scripted", 5)], tmp_path, workers=1)
    row = report["stats"]["sand/scripted"]
    assert (row["episodes"], row["requested"], row["new_episodes"], row["new_transitions"]) == (12, 5, 0, 0)
    assert row["transitions"] == sum(e.length for e in store.load_episodes(DS, tmp_path))
    assert report["dataset_episodes"][DS] == 12 and report["collected"] == 0


def test_collect_with_a_base_seed_reports_the_new_episodes_and_the_total(tmp_path):
    staged_data(tmp_path, range(3))
    report = collect([CollectionRequest("sand", "scripted", 2, base_seed=2)], tmp_path, workers=1)
    row = report["stats"]["sand/scripted"]
    assert (row["episodes"], row["requested"], row["new_episodes"]) == (4, 2, 1)
    assert row["new_transitions"] == report["collected_transitions"] > 0
    assert report["dataset_episodes"][DS] == 4 == len(store.load_episodes(DS, tmp_path))


# --------------------------------------------------------------------------- checkpoints

def _learning():
    import torch

    from excavrl.learning import checkpoint as ckpt
    from excavrl.learning import train
    from excavrl.learning.iql import IQLConfig
    from excavrl.learning.synthetic import synthetic_episodes

    torch.set_num_threads(1)
    cfg = IQLConfig(hidden=(16, 16), batch_size=32, steps=12, log_every=4, checkpoint_every=4)
    return ckpt, train, cfg, synthetic_episodes(3, ("soft",), length=12, seed=5)


def _weights(path):
    """The tensors of a checkpoint, in memory (`load_file` maps the file, which a test then damages)."""
    from safetensors.torch import load

    return load((path / "model.safetensors").read_bytes())


def _same_tensors(a, b):
    import torch

    assert a.keys() == b.keys()
    return all(torch.equal(a[k], b[k]) for k in a)


@pytest.fixture(scope="module")
def iql_run(tmp_path_factory):
    """A finished 12-update IQL run (checkpoints 8 and 12 kept) and its final weights."""
    ckpt, train, cfg, eps = _learning()
    out = tmp_path_factory.mktemp("iql")
    train.train_iql(eps, out, cfg)
    return out, _weights(ckpt.step_dir(out, 12))


def _copy_run(src, dst):
    import shutil

    shutil.copytree(src, dst)
    return dst


@pytest.mark.parametrize("damage", ["truncate", "garbage", "header", "swapped_weights", "obs_dim", "tensor_shape"])
def test_a_damaged_checkpoint_is_one_clear_error_naming_the_file_and_the_remedy(tmp_path, iql_run, damage):
    ckpt, train, _, _ = _learning()
    run = _copy_run(iql_run[0], tmp_path / "run")
    step = ckpt.step_dir(run, 12)
    weights, meta_path = step / "model.safetensors", step / "meta.json"
    meta = json.loads(meta_path.read_text())
    if damage == "truncate":
        truncate(weights)
    elif damage == "garbage":  # the header intact, the last weights overwritten
        weights.write_bytes(weights.read_bytes()[:-64] + b"\xff" * 64)
    elif damage == "header":
        weights.write_bytes(b"\x12\x00" * 400)
    elif damage == "swapped_weights":  # a valid file, but not the one meta.json records
        weights.write_bytes((ckpt.step_dir(run, 8) / "model.safetensors").read_bytes())
    elif damage == "obs_dim":
        meta["obs_dim"] += 1
        meta_path.write_text(json.dumps(meta))
    else:  # meta.json lists another shape than the file holds
        name = next(iter(meta["tensors"]))
        meta["tensors"][name][1] = [*meta["tensors"][name][1], 2]
        meta_path.write_text(json.dumps(meta))
    with pytest.raises(ckpt.DamagedCheckpointError) as err:
        train.load_agent(run)
    msg = str(err.value)
    assert str(step) in msg and "excavrl train" in msg and str(ckpt.step_dir(run, 8)) in msg  # the intact one
    assert {"truncate": "unreadable safetensors", "garbage": "sha256", "header": "unreadable safetensors",
            "swapped_weights": "sha256",
            "obs_dim": "'obs_dim' is 10", "tensor_shape": "listed as"}[damage] in msg
    assert step.exists()  # a reader never moves anything


def test_cli_evaluate_refuses_a_truncated_checkpoint_with_its_name(tmp_path, iql_run):
    ckpt, _, _, _ = _learning()
    run = _copy_run(iql_run[0], tmp_path / "run")
    truncate(ckpt.step_dir(run, 12) / "model.safetensors")
    result = CliRunner().invoke(app, ["evaluate", "--policy", str(run), "--terrain", "sand", "--episodes", "1",
                                      "--workers", "1"])
    assert result.exit_code == 2, result.output
    words, joined = " ".join(result.output.split()), "".join(result.output.split())  # rich wraps long lines
    assert str(ckpt.step_dir(run, 12) / "model.safetensors") in joined and "unreadable safetensors" in words
    assert "Traceback" not in result.output


def test_resume_falls_back_to_the_newest_intact_checkpoint_and_ends_with_the_same_weights(tmp_path, iql_run):
    ckpt, train, cfg, eps = _learning()
    run = _copy_run(iql_run[0], tmp_path / "run")
    truncate(ckpt.step_dir(run, 12) / "model.safetensors")
    damaged = (ckpt.step_dir(run, 12) / "model.safetensors").read_bytes()
    with pytest.warns(ckpt.CheckpointWarning, match="step_00000012 is damaged.*moved it aside"):
        train.train_iql(eps, run, cfg)
    assert _same_tensors(_weights(ckpt.step_dir(run, 12)), iql_run[1])
    aside = run / "checkpoints" / "step_00000012.corrupt"
    assert (aside / "model.safetensors").read_bytes() == damaged
    assert [n for n, _ in ckpt.checkpoints(run)] == [8, 12]


def test_resume_with_every_checkpoint_damaged_starts_over_to_the_same_weights(tmp_path, iql_run):
    ckpt, train, cfg, eps = _learning()
    run = _copy_run(iql_run[0], tmp_path / "run")
    for n in (8, 12):
        (ckpt.step_dir(run, n) / "meta.json").write_text("{")
    with pytest.warns(ckpt.CheckpointWarning):
        train.train_iql(eps, run, cfg)
    assert _same_tensors(_weights(ckpt.step_dir(run, 12)), iql_run[1])
    assert sorted(p.name for p in (run / "checkpoints").glob("*.corrupt")) == ["step_00000008.corrupt",
                                                                             "step_00000012.corrupt"]


def test_leftovers_of_a_killed_checkpoint_write_are_removed_by_the_next_run(tmp_path, iql_run):
    import os
    import subprocess
    import sys

    ckpt, train, cfg, eps = _learning()
    run = _copy_run(iql_run[0], tmp_path / "run")
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True,
                          text=True, check=True).stdout.strip()
    killed = run / "checkpoints" / f".step_00000016.{dead}.0123abcd.tmp"
    killed.mkdir()
    (killed / "model.safetensors").write_bytes(b"half")
    live = run / "checkpoints" / f".step_00000016.{os.getppid()}.89abcdef.tmp"  # a writer still running
    live.mkdir()
    with pytest.warns(ckpt.CheckpointWarning, match="unfinished write"):
        train.train_iql(eps, run, cfg)
    assert not killed.exists() and live.exists()


def test_checkpoint_cadence_never_changes_the_weights(tmp_path, iql_run):
    import dataclasses

    ckpt, train, cfg, eps = _learning()
    for every in (0, 3):
        out = tmp_path / f"every{every}"
        train.train_iql(eps, out, dataclasses.replace(cfg, checkpoint_every=every))
        assert _same_tensors(_weights(ckpt.step_dir(out, 12)), iql_run[1]), every
    assert [n for n, _ in ckpt.checkpoints(tmp_path / "every3")] == [9, 12]
    # A resume may change the cadence (config.json otherwise has to match).
    train.train_iql(eps, tmp_path / "every3", dataclasses.replace(cfg, checkpoint_every=5))


def test_an_unreadable_config_json_is_moved_aside_and_the_run_resumes(tmp_path, iql_run):
    ckpt, train, cfg, eps = _learning()
    run = _copy_run(iql_run[0], tmp_path / "run")
    good = (run / "config.json").read_text()
    (run / "config.json").write_text(good[:20])
    with pytest.warns(ckpt.CheckpointWarning, match="config.json is unreadable"):
        train.train_iql(eps, run, cfg)
    assert (run / "config.json.corrupt").read_text() == good[:20]
    assert json.loads((run / "config.json").read_text()) == json.loads(good)


def test_damaged_encoders_are_refused_then_rewritten_by_rerunning_train_encoders(tmp_path):
    from excavrl.learning.encoders import EncoderConfig

    ckpt, train, _, eps = _learning()
    cfg = EncoderConfig(hidden=8, decoder_hidden=(8,), steps=4, batch_size=4, max_demos=2, log_every=2,
                        checkpoint_every=2)
    train.train_encoders(eps, tmp_path, cfg)
    final = _weights(tmp_path / "encoders")
    damaged = truncate(tmp_path / "encoders" / "model.safetensors")
    with pytest.raises(ckpt.DamagedCheckpointError, match="excavrl train-encoders") as err:
        train.load_encoders(tmp_path)
    assert str(tmp_path / "encoders" / "model.safetensors") in str(err.value)
    with pytest.warns(ckpt.CheckpointWarning, match="moved it aside"):
        train.train_encoders(eps, tmp_path, cfg)
    assert _same_tensors(_weights(tmp_path / "encoders"), final)
    assert (tmp_path / "encoders.corrupt" / "model.safetensors").read_bytes() == damaged[: len(damaged) // 2]


# --------------------------------------------------------------------------- cached beds


@pytest.mark.parametrize("damage", ["truncate", "missing_field"])
def test_a_damaged_bed_cache_file_is_kept_aside_and_the_strip_settled_again(tmp_cache, damage):
    from excavrl.scene.beds import BedCacheError, get_strip, load_strip, strip_path
    from excavrl.scene.config import SceneConfig
    from excavrl.terrains import get_terrain

    spec, small = get_terrain("wood_blocks"), SceneConfig(tray_length_m=0.16, strip_beds=2)
    first = get_strip(spec, small, 0)
    path = strip_path(spec, small, 0)
    if damage == "truncate":
        truncate(path)
    else:  # a whole zip whose metadata lacks a field (the checksum covers the arrays only)
        with np.load(path) as f:
            arrays = {k: f[k] for k in f.files}
        meta = json.loads(str(arrays.pop("meta")))
        del meta["length_m"]
        with open(path, "wb") as f:
            np.savez(f, meta=np.array(json.dumps(meta)), **arrays)
    damaged = path.read_bytes()
    with pytest.raises(BedCacheError, match=str(path)):
        load_strip(path, spec, small, 0)
    with pytest.warns(UserWarning, match=f"Rebuilding bed strip: {path}.*kept at {path}.corrupt"):
        again = get_strip(spec, small, 0)
    np.testing.assert_array_equal(again.pos, first.pos)
    assert path.with_name(path.name + ".corrupt").read_bytes() == damaged
    load_strip(path, spec, small, 0)  # the rewritten cache file is whole


# --------------------------------------------------------------------------- JSON logs and records


def test_damaged_lines_of_an_episode_log_are_skipped_with_a_warning(tmp_path):
    from excavrl.runtime.episode_log import read_log
    from excavrl.runtime.files import DamagedFileWarning

    log = tmp_path / "episodes.jsonl"
    log.write_bytes(b'{"task_key": "a", "v": 1}\n\x80\x81 garbage\n[1, 2]\n{"task_key": "b", "v": 2}\n{"task_ke')
    with pytest.warns(DamagedFileWarning, match=f"{log}: skipped 2 damaged line"):
        assert read_log(log) == {"a": {"task_key": "a", "v": 1}, "b": {"task_key": "b", "v": 2}}
    log.write_bytes(b'{"task_key": "a", "v": 1}\n{"task_ke')  # only a torn last line: no warning
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert list(read_log(log)) == ["a"]


@pytest.mark.parametrize("text", ['{"hash": "ab', "[]", "\udcff"])
def test_a_damaged_record_is_set_aside_and_read_as_missing(tmp_path, text):
    from excavrl.runtime.files import DamagedFileWarning, read_json_record

    marker = tmp_path / "stages" / "data.json"
    marker.parent.mkdir()
    raw = text.encode("utf-8", "surrogateescape")
    marker.write_bytes(raw)
    with pytest.warns(DamagedFileWarning, match=f"{marker} is unreadable.*moved it aside"):
        assert read_json_record(marker) is None
    assert not marker.exists() and marker.with_name("data.json.corrupt").read_bytes() == raw
    marker.write_text('{"hash": "ab"}')
    assert read_json_record(marker) == {"hash": "ab"}
