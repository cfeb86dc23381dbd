import dataclasses
import warnings

import mujoco
import numpy as np
import pytest

from excavrl.scene import beds as beds_module
from excavrl.scene.beds import BedCacheError, get_bed, get_strip, load_strip, strip_path
from excavrl.scene.config import SceneConfig
from excavrl.terrains import get_terrain

CFG = SceneConfig()
# Short beds in strips of two: a particle strip settles in seconds.
SMALL = SceneConfig(tray_length_m=0.16, strip_beds=2)


def test_continuum_beds_are_reproducible_and_differ_between_indices():
    spec = get_terrain("sand")
    bed = get_bed(spec, CFG, 3)
    again = get_bed(spec, CFG, 3)
    np.testing.assert_array_equal(again.surface_z_m, bed.surface_z_m)
    assert again.rft_scale == bed.rft_scale
    assert get_bed(spec, CFG, 4).rft_scale != bed.rft_scale
    assert bed.surface_x_m[0] > -CFG.tray_length_m / 2 and bed.surface_x_m[-1] < CFG.tray_length_m / 2


def test_a_strip_settles_level_and_its_windows_are_disjoint_beds(tmp_cache):
    spec = get_terrain("wood_blocks")
    strip = get_strip(spec, SMALL, 0)
    fill = SMALL.fill_height_m(spec.mean_size_m)
    assert strip.fill_height_m == fill == pytest.approx(0.05 + 1.5 * spec.mean_size_m)
    assert np.all(strip.pos[:, 2] > 0) and strip.pos[:, 2].max() < fill
    assert abs(np.median(strip.surface_z_m) - fill) < spec.size_range_m[1]  # levelled, not heaped
    a, b = get_bed(spec, SMALL, 0), get_bed(spec, SMALL, 1)
    assert a.index == 0 and b.index == 1 and len(a.pos) > 10 and len(b.pos) > 10
    for bed in (a, b):
        assert np.all(np.abs(bed.pos[:, 0]) < SMALL.tray_length_m / 2)
    # window k holds the strip's particles whose centres lie in its section: none in both
    ca, cb = strip.window_center_m(0, SMALL), strip.window_center_m(1, SMALL)
    in_a = np.abs(strip.pos[:, 0] - ca) < SMALL.tray_length_m / 2
    in_b = np.abs(strip.pos[:, 0] - cb) < SMALL.tray_length_m / 2
    assert not np.any(in_a & in_b) and in_a.sum() == len(a.pos) and in_b.sum() == len(b.pos)
    np.testing.assert_allclose(a.pos + [ca, 0, 0], strip.pos[in_a])
    # bed 2 is the next strip's first window: another settle, another arrangement
    c = get_bed(spec, SMALL, 2)
    assert strip_path(spec, SMALL, 1).exists()
    assert not (len(c.pos) == len(a.pos) and np.allclose(c.pos, a.pos))
    again = get_bed(spec, SMALL, 0)  # from the cache file
    np.testing.assert_array_equal(again.pos, a.pos)
    np.testing.assert_array_equal(again.quat, a.quat)


def test_corrupt_stale_and_tampered_strips_are_refused_and_rebuilt(tmp_cache):
    spec = get_terrain("wood_blocks")
    first = get_strip(spec, SMALL, 0)
    path = strip_path(spec, SMALL, 0)
    good = path.read_bytes()
    path.write_bytes(good[:100])  # truncated file
    with pytest.raises(BedCacheError, match="unreadable"):
        load_strip(path, spec, SMALL, 0)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        rebuilt = get_strip(spec, SMALL, 0)
    assert any("Rebuilding bed strip" in str(w.message) for w in caught)
    np.testing.assert_array_equal(rebuilt.pos, first.pos)  # settling is deterministic
    load_strip(path, spec, SMALL, 0)  # the rebuilt file is valid again
    wrong = strip_path(spec, SMALL, 5)
    wrong.write_bytes(good)
    with pytest.raises(BedCacheError, match="stale"):
        load_strip(wrong, spec, SMALL, 5)
    with pytest.warns(UserWarning, match="stale"):
        get_strip(spec, SMALL, 5)  # a whole file of another strip: replaced, not kept as damaged
    assert not wrong.with_name(wrong.name + ".corrupt").exists()
    load_strip(wrong, spec, SMALL, 5)
    with np.load(path) as f:
        arrays = {k: f[k] for k in f.files}
    arrays["pos"] = arrays["pos"] + 0.001
    np.savez(path, **arrays)
    with pytest.raises(BedCacheError, match="checksum"):
        load_strip(path, spec, SMALL, 0)


def test_the_cache_key_names_the_mujoco_version_and_the_settled_bed_only(monkeypatch):
    spec = get_terrain("wood_blocks")
    path = strip_path(spec, CFG, 0)
    assert strip_path(spec, dataclasses.replace(CFG, active_margin_sizes=2.0), 0) == path  # episode-only
    assert strip_path(spec, dataclasses.replace(CFG, floor_clearance_sizes=2.0), 0) != path
    monkeypatch.setattr(beds_module.mujoco, "__version__", "0.0.0")
    assert strip_path(spec, CFG, 0) != path


def test_bad_bed_indices_and_continua_get_clear_errors():
    with pytest.raises(ValueError, match="numbered from 0"):
        get_bed(get_terrain("wood_blocks"), CFG, -1)
    with pytest.raises(ValueError, match="continuum"):
        beds_module.settle_strip(get_terrain("sand"), CFG, 0)


def test_rotational_inertia_scale_acts_in_episode_scenes_only_and_keeps_the_bed_key():
    from excavrl.scene.bucket import ImpedanceGains
    from excavrl.scene.builder import ActiveZone, build_scene
    from excavrl.terrains.particles import sample_shapes

    scaled = dataclasses.replace(get_terrain("wood_blocks"), rotational_inertia_scale=3.0)
    plain = dataclasses.replace(scaled, rotational_inertia_scale=1.0)
    cfg = SceneConfig()
    shapes = sample_shapes(scaled, 3, np.random.default_rng(0))
    pos = np.array([[-0.05, 0.0, 0.04], [0.0, 0.0, 0.04], [0.05, 0.0, 0.04]])
    quat = np.tile([1.0, 0.0, 0.0, 0.0], (3, 1))
    slab = cfg.slab_width_m(scaled.mean_size_m)
    scene = build_scene(cfg, ImpedanceGains(), scaled, shapes, pos, quat, slab,
                        active=ActiveZone(0.0, 0.1, 0.0, 0.1, 0.0))
    m = scene.model
    for i in range(3):
        b = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, f"p{i}")
        adr = m.body_dofadr[b]
        np.testing.assert_allclose(m.dof_armature[adr:adr + 6], 2.0 * m.body_inertia[b].max())
    settling = build_scene(cfg, ImpedanceGains(), scaled, shapes, pos, quat, slab, with_bucket=False)
    assert settling.dof_armature.max() == 0.0  # inertia does not move a static equilibrium
    assert strip_path(scaled, cfg, 0) == strip_path(plain, cfg, 0)
    assert scaled.content_hash() != plain.content_hash()  # but it is other episode physics
    with pytest.raises(ValueError, match="rotational_inertia_scale"):
        dataclasses.replace(plain, rotational_inertia_scale=0.5)


def test_prepare_beds_settles_each_uncached_strip_once_and_no_continuum(monkeypatch, tmp_path):
    from excavrl.envs import beds as eb

    asked = []
    monkeypatch.setattr(eb, "run_tasks", lambda fn, tasks, *a, **k: asked.append(list(tasks)) or [])
    monkeypatch.setattr(eb, "strip_path", lambda spec, scene, strip: tmp_path / f"{spec.name}-{strip}.npz")
    (tmp_path / "wood_blocks-16.npz").write_bytes(b"")  # already cached
    # Seeds 0-3 reset onto evaluation beds 64-67 (strip 16), seeds 4-7 onto 68-71 (strip 17).
    episodes = [("sand", 0), ("wood_blocks", 0), ("wood_blocks", 1), ("wood_blocks", 4), ("wood_blocks", 5),
                ("marble_chips", 6)]
    assert eb.prepare_beds(episodes, workers=2, split="evaluation") == 2
    assert asked == [[("marble_chips", 17), ("wood_blocks", 17)]]
