import warnings

import numpy as np
import pytest

from excavrl.scene.beds import BedCacheError, bed_path, get_bed, load_bed
from excavrl.scene.config import SceneConfig
from excavrl.terrains import get_terrain

CFG = SceneConfig()


def test_continuum_bed_round_trips_through_the_cache(tmp_cache):
    spec = get_terrain("sand")
    bed = get_bed(spec, CFG, 3)
    path = bed_path(spec, CFG, 3)
    assert path.exists() and path.parent == tmp_cache
    again = load_bed(path, spec, CFG, 3)
    np.testing.assert_array_equal(again.surface_z_m, bed.surface_z_m)
    assert again.rft_scale == bed.rft_scale
    assert get_bed(spec, CFG, 4).rft_scale != bed.rft_scale  # another seed, another bed


def test_settled_particle_bed_is_flat_inside_the_tray_and_reloads_identically(tmp_cache):
    spec = get_terrain("wood_blocks")
    bed = get_bed(spec, CFG, 0)
    assert len(bed.pos) > 30
    assert np.all(np.abs(bed.pos[:, 0]) < CFG.tray_length_m / 2)
    assert np.all(bed.pos[:, 2] > 0)
    assert bed.pos[:, 2].max() < CFG.fill_height_m + spec.size_range_m[1]
    again = get_bed(spec, CFG, 0)
    np.testing.assert_array_equal(again.pos, bed.pos)
    np.testing.assert_array_equal(again.quat, bed.quat)


def test_corrupt_cache_entry_is_detected_and_rebuilt(tmp_cache):
    spec = get_terrain("sand")
    bed = get_bed(spec, CFG, 1)
    path = bed_path(spec, CFG, 1)
    path.write_bytes(path.read_bytes()[:100])  # truncated file
    with pytest.raises(BedCacheError, match="unreadable"):
        load_bed(path, spec, CFG, 1)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        rebuilt = get_bed(spec, CFG, 1)
    assert any("Rebuilding bed" in str(w.message) for w in caught)
    np.testing.assert_array_equal(rebuilt.surface_z_m, bed.surface_z_m)
    load_bed(path, spec, CFG, 1)  # the rebuilt file is valid again


def test_stale_entry_for_another_seed_is_refused(tmp_cache):
    spec = get_terrain("sand")
    get_bed(spec, CFG, 2)
    wrong = bed_path(spec, CFG, 5)
    wrong.write_bytes(bed_path(spec, CFG, 2).read_bytes())
    with pytest.raises(BedCacheError, match="stale"):
        load_bed(wrong, spec, CFG, 5)


def test_tampered_arrays_fail_the_checksum(tmp_cache):
    spec = get_terrain("sand")
    get_bed(spec, CFG, 6)
    path = bed_path(spec, CFG, 6)
    with np.load(path) as f:
        arrays = {k: f[k] for k in f.files}
    arrays["surface_z_m"] = arrays["surface_z_m"] + 0.001
    np.savez(path, **arrays)
    with pytest.raises(BedCacheError, match="checksum"):
        load_bed(path, spec, CFG, 6)


def test_rotational_inertia_scale_acts_in_episode_scenes_only_and_keeps_the_bed_key():
    import dataclasses

    import mujoco

    from excavrl.scene.bucket import ImpedanceGains
    from excavrl.scene.builder import build_scene
    from excavrl.terrains.particles import sample_shapes

    scaled = dataclasses.replace(get_terrain("wood_blocks"), rotational_inertia_scale=3.0)
    plain = dataclasses.replace(scaled, rotational_inertia_scale=1.0)
    cfg = SceneConfig()
    shapes = sample_shapes(scaled, 3, np.random.default_rng(0))
    pos = np.array([[-0.05, 0.0, 0.04], [0.0, 0.0, 0.04], [0.05, 0.0, 0.04]])
    quat = np.tile([1.0, 0.0, 0.0, 0.0], (3, 1))
    slab = cfg.slab_width_m(scaled.mean_size_m)
    scene = build_scene(cfg, ImpedanceGains(), scaled, shapes, pos, quat, slab, active_center_x=0.0)
    m = scene.model
    for i in range(3):
        b = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, f"p{i}")
        adr = m.body_dofadr[b]
        np.testing.assert_allclose(m.dof_armature[adr:adr + 6], 2.0 * m.body_inertia[b].max())
    settling = build_scene(cfg, ImpedanceGains(), scaled, shapes, pos, quat, slab, with_bucket=False)
    assert settling.dof_armature.max() == 0.0  # inertia does not move a static equilibrium
    assert bed_path(scaled, cfg, 0) == bed_path(plain, cfg, 0)
    assert scaled.content_hash() != plain.content_hash()  # but it is other episode physics
    with pytest.raises(ValueError, match="rotational_inertia_scale"):
        dataclasses.replace(plain, rotational_inertia_scale=0.5)
