import dataclasses
import hashlib
import json

import numpy as np
import pytest

from excavrl.terrains import TerrainSpec, get_terrain, register, terrain_names
from excavrl.terrains.particles import sample_shapes

PAPER_TERRAINS = ["sand", "pea_pebbles", "marble_chips", "red_mulch", "wood_blocks",
                  "fragmented_rocks"]


def test_all_paper_terrains_registered_and_fragmented_rocks_held_out():
    assert list(terrain_names())[:6] == PAPER_TERRAINS
    assert get_terrain("fragmented_rocks").held_out
    assert not any(get_terrain(t).held_out for t in PAPER_TERRAINS[:5])


def test_unknown_terrain_error_lists_valid_ids():
    with pytest.raises(ValueError, match="Valid terrains: sand, pea_pebbles"):
        get_terrain("gravel")


@pytest.mark.parametrize("field,value,match", [
    ("name", "Marble Chips", "lower-case"),
    ("model", "fluid", "choose 'particles' or 'rft'"),
    ("shape", "cone", "choose one of capsule, box, hull"),
    ("size_range_m", (0.03, 0.02), "min <= max"),
    ("density_kg_m3", 1.0, "kg/m"),
    ("friction", 0.0, "friction"),
])
def test_invalid_spec_values_name_the_field(field, value, match):
    base = get_terrain("wood_blocks")
    with pytest.raises(ValueError, match=match):
        dataclasses.replace(base, **{field: value})


def test_content_hash_tracks_physics_not_prose():
    base = get_terrain("wood_blocks")
    assert dataclasses.replace(base, description="other words").content_hash() == base.content_hash()
    assert dataclasses.replace(base, friction=0.41).content_hash() != base.content_hash()


def test_a_user_terrain_is_one_spec():
    spec = TerrainSpec(name="test_gravel", description="t", model="particles", shape="box",
                       size_range_m=(0.02, 0.03))
    register(spec, replace=True)
    assert get_terrain("test_gravel") is spec
    with pytest.raises(ValueError, match="already registered"):
        register(spec)


@pytest.mark.parametrize("name", PAPER_TERRAINS[1:])
def test_sampled_shapes_respect_the_size_range(name):
    spec = get_terrain(name)
    shapes = sample_shapes(spec, 200, np.random.default_rng(0))
    if shapes.shape == "capsule":
        longest = 2 * (shapes.size[:, 0] + shapes.size[:, 1])
    elif shapes.shape == "box":
        longest = 2 * shapes.size.max(axis=1)
    else:
        longest = np.ptp(shapes.hull_vertices[:, :, 0], axis=1)
    lo, hi = spec.size_range_m
    assert longest.min() >= 0.69 * lo and longest.max() <= hi * 1.0001
    assert np.all(shapes.volume() > 0)


def test_particle_top_matches_the_rotated_geometry():
    import mujoco

    rng = np.random.default_rng(3)
    for name in ("pea_pebbles", "red_mulch", "fragmented_rocks"):
        shapes = sample_shapes(get_terrain(name), 20, rng)
        quat = rng.normal(size=(20, 4))
        quat /= np.linalg.norm(quat, axis=1, keepdims=True)
        pos = rng.uniform(0, 0.05, size=(20, 3))
        top = shapes.top_z(pos, quat)
        for i in range(20):
            rot = np.zeros(9)
            mujoco.mju_quat2Mat(rot, quat[i])
            rz = rot.reshape(3, 3)[2]
            if shapes.shape == "hull":
                expect = (shapes.hull_vertices[i] @ rz).max()
            elif shapes.shape == "box":
                corners = np.array(np.meshgrid([-1, 1], [-1, 1], [-1, 1])).reshape(3, -1).T * shapes.size[i]
                expect = (corners @ rz).max()
            else:
                r, h = shapes.size[i, :2]
                expect = r + h * abs(rz[2])
            assert top[i] == pytest.approx(pos[i, 2] + expect, abs=1e-12)


def test_bottom_particles_freeze_unless_they_poke_into_the_reach():
    """Frozen: far from the reach, or centre low and top below the teeth's target plane."""
    from excavrl.scene.bucket import ImpedanceGains
    from excavrl.scene.builder import build_scene
    from excavrl.scene.config import SceneConfig
    from excavrl.terrains.particles import ParticleShapes

    spec = get_terrain("red_mulch")
    size = np.tile([0.025, 0.01, 0.004], (4, 1))  # a 50 x 20 x 8 mm strip
    shapes = ParticleShapes("box", size, None)
    flat, tilted = [1, 0, 0, 0], [np.cos(0.6), 0, np.sin(0.6), 0]  # tilted 69 deg about y
    pos = np.array([[0.0, 0, 0.006], [0.06, 0, 0.012], [0.0, 0, 0.04], [0.15, 0, 0.04]])
    quat = np.array([flat, tilted, flat, flat], float)
    top = shapes.top_z(pos, quat)
    assert top[0] < 0.02 < top[1]
    cfg = SceneConfig()
    scene = build_scene(cfg, ImpedanceGains(), spec, shapes, pos, quat, cfg.slab_width_m(),
                        active_center_x=0.0)
    # flat low strip and far strip frozen; the tilted one pokes above 0.02 m and stays free
    assert scene.n_dynamic_particles == 2
    names = {scene.model.body(i).name for i in range(scene.model.nbody)}
    assert {"p1", "p2"} <= names and not {"p0", "p3"} & names
    centre_only = dataclasses.replace(cfg, frozen_top_below_m=None)
    scene = build_scene(centre_only, ImpedanceGains(), spec, shapes, pos, quat, cfg.slab_width_m(),
                        active_center_x=0.0)
    assert scene.n_dynamic_particles == 1
    with pytest.raises(ValueError, match="frozen_top_below_m"):
        SceneConfig(frozen_top_below_m=0.5)


def test_rolling_friction_gives_six_dimensional_contacts_and_keeps_old_hashes():
    from excavrl.scene.bucket import ImpedanceGains
    from excavrl.scene.builder import build_scene
    from excavrl.scene.config import SceneConfig

    pea = get_terrain("pea_pebbles")
    assert pea.rolling_friction_m > 0
    shapes = sample_shapes(pea, 3, np.random.default_rng(0))
    pos = np.array([[0.0, 0, 0.04], [0.03, 0, 0.04], [-0.03, 0, 0.04]])
    quat = np.tile([1.0, 0, 0, 0], (3, 1))
    cfg = SceneConfig()
    for spec, condim in ((pea, 6), (dataclasses.replace(pea, rolling_friction_m=0.0), 3)):
        scene = build_scene(cfg, ImpedanceGains(), spec, shapes, pos, quat, cfg.slab_width_m(),
                            active_center_x=0.0)
        g = scene.model.geom("pg0")
        assert int(g.condim[0]) == condim
        if condim == 6:
            assert g.friction[2] == pytest.approx(pea.rolling_friction_m)
    # a field added later leaves the hash of a spec at its neutral value unchanged
    wood = get_terrain("wood_blocks")
    old_payload = {k: v for k, v in wood.to_dict().items()
                   if k not in ("description", "sources", "rolling_friction_m")}
    old_hash = hashlib.sha256(json.dumps(old_payload, sort_keys=True).encode()).hexdigest()[:16]
    assert wood.content_hash() == old_hash
    assert wood.content_hash() != dataclasses.replace(wood, rolling_friction_m=0.001).content_hash()
    with pytest.raises(ValueError, match="rolling_friction_m"):
        dataclasses.replace(wood, rolling_friction_m=-1.0)
