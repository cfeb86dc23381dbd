import dataclasses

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
