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


def test_world_half_extents_match_the_rotated_geometry():
    import mujoco

    rng = np.random.default_rng(3)
    for name in ("pea_pebbles", "red_mulch", "fragmented_rocks"):
        shapes = sample_shapes(get_terrain(name), 20, rng)
        quat = rng.normal(size=(20, 4))
        quat /= np.linalg.norm(quat, axis=1, keepdims=True)
        half = shapes.world_half_extents(quat)
        for i in range(20):
            rot = np.zeros(9)
            mujoco.mju_quat2Mat(rot, quat[i])
            rot = rot.reshape(3, 3)
            if shapes.shape == "hull":
                expect = np.abs(shapes.hull_vertices[i] @ rot.T).max(axis=0)
            elif shapes.shape == "box":
                corners = np.array(np.meshgrid([-1, 1], [-1, 1], [-1, 1])).reshape(3, -1).T * shapes.size[i]
                expect = np.abs(corners @ rot.T).max(axis=0)
            else:
                r, h = shapes.size[i, :2]
                expect = r + h * np.abs(rot[:, 2])
            np.testing.assert_allclose(half[i], expect, atol=1e-12)


@pytest.mark.parametrize("name,low,high", [("marble_chips", 0.55, 0.72), ("fragmented_rocks", 0.4, 0.58)])
def test_chipped_block_hulls_span_their_box_and_fill_about_half_of_it(name, low, high):
    """A crushed fragment fills about half its length x width x thickness box; the hull's
    volume is MuJoCo's own (mass / density)."""
    import mujoco

    spec = get_terrain(name)
    shapes = sample_shapes(spec, 64, np.random.default_rng(1))
    np.testing.assert_allclose(np.ptp(shapes.hull_vertices, axis=1), 2 * shapes.size, rtol=1e-12)
    mj = mujoco.MjSpec()
    for i in range(64):
        mj.add_mesh(name=f"h{i}", uservert=shapes.hull_vertices[i].ravel().tolist())
        body = mj.worldbody.add_body(pos=(i, 0, 0))
        body.add_freejoint()
        body.add_geom(type=mujoco.mjtGeom.mjGEOM_MESH, meshname=f"h{i}", density=1000.0)
    model = mj.compile()
    fill = model.body_mass[1:] / 1000.0 / (8 * np.prod(shapes.size, axis=1))
    assert low < fill.mean() < high


def test_the_active_zone_freezes_what_the_bucket_cannot_reach():
    """Dynamic: within the reach (plus margin); below the target plane, within the teeth's
    reach (plus margin) as well. Everything else is static world geometry."""
    from excavrl.scene.bucket import ImpedanceGains
    from excavrl.scene.builder import ActiveZone, build_scene
    from excavrl.scene.config import SceneConfig
    from excavrl.terrains.particles import ParticleShapes

    spec = get_terrain("red_mulch")
    shapes = ParticleShapes("box", np.tile([0.025, 0.01, 0.004], (6, 1)), None)
    pos = np.array([[0.0, 0, 0.06],    # near the surface, inside the reach: dynamic
                    [-0.10, 0, 0.06],  # near the surface, inside the reach, behind the teeth: dynamic
                    [0.14, 0, 0.06],   # beyond the reach: frozen
                    [0.02, 0, 0.01],   # deep, under the teeth: dynamic
                    [-0.10, 0, 0.01],  # deep, inside the reach but not the teeth's: frozen
                    [-0.10, 0, 0.018]])  # its top (22 mm) pokes above the 20 mm plane: dynamic
    quat = np.tile([1.0, 0, 0, 0], (6, 1))
    cfg = SceneConfig()
    zone = ActiveZone(center_x=0.0, half_length_m=0.12, deep_center_x=0.03, deep_half_length_m=0.08,
                      deep_below_z_m=0.02)
    np.testing.assert_array_equal(zone.dynamic(shapes, pos, quat), [True, True, False, True, False, True])
    # a bed's end walls: p1 (x = -0.10, 25 mm half-length) would touch a wall at -0.12
    walled = dataclasses.replace(zone, window_half_m=0.12)
    np.testing.assert_array_equal(walled.dynamic(shapes, pos, quat), [True, False, False, True, False, False])
    scene = build_scene(cfg, ImpedanceGains(), spec, shapes, pos, quat, cfg.slab_width_m(), active=zone)
    names = {scene.model.body(i).name for i in range(scene.model.nbody)}
    assert scene.n_dynamic_particles == 4 and {"p0", "p1", "p3", "p5"} <= names and not {"p2", "p4"} & names


def test_rolling_friction_gives_six_dimensional_contacts_and_keeps_old_hashes():
    from excavrl.scene.bucket import ImpedanceGains
    from excavrl.scene.builder import ActiveZone, build_scene
    from excavrl.scene.config import SceneConfig

    pea = get_terrain("pea_pebbles")
    assert pea.rolling_friction_m > 0
    shapes = sample_shapes(pea, 3, np.random.default_rng(0))
    pos = np.array([[0.0, 0, 0.04], [0.03, 0, 0.04], [-0.03, 0, 0.04]])
    quat = np.tile([1.0, 0, 0, 0], (3, 1))
    cfg = SceneConfig()
    for spec, condim in ((pea, 6), (dataclasses.replace(pea, rolling_friction_m=0.0), 3)):
        scene = build_scene(cfg, ImpedanceGains(), spec, shapes, pos, quat, cfg.slab_width_m(),
                            active=ActiveZone(0.0, 0.1, 0.0, 0.1, 0.0))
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
