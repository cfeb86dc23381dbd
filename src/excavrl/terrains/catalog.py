"""The six terrains of the paper, as data.

Simulated particle sizes are coarse-grained relative to the real materials
(`physical_size_range_m`): a 1 kHz rigid-body simulation pays for every contact, and a
bed of true 6-10 mm pebbles would hold thousands of bodies. Coarse-grained DEM (Sakai &
Koshizuka 2009) keeps density, friction and shape while enlarging particles; the size
ordering of the materials is kept. Numbers and sources: docs/physics.md.
"""

from __future__ import annotations

import json
import os

from .spec import TerrainSpec

TRAINING_TERRAINS = ("sand", "pea_pebbles", "marble_chips", "red_mulch", "wood_blocks")
HELD_OUT_TERRAINS = ("fragmented_rocks",)

_TERRAINS: dict[str, TerrainSpec] = {}


def register(spec: TerrainSpec, *, replace: bool = False) -> TerrainSpec:
    """Make a terrain available by id to the environment, the cache and the CLI."""
    if spec.name in _TERRAINS and not replace:
        raise ValueError(
            f"Terrain {spec.name!r} is already registered; pass replace=True to override it."
        )
    _TERRAINS[spec.name] = spec
    return spec


def get_terrain(name: str) -> TerrainSpec:
    """The spec of terrain `name`, or an error listing the valid ids."""
    try:
        return _TERRAINS[name]
    except KeyError:
        raise ValueError(
            f"Unknown terrain {name!r}. Valid terrains: {', '.join(_TERRAINS)}."
        ) from None


def terrain_names() -> tuple[str, ...]:
    return tuple(_TERRAINS)


register(TerrainSpec(
    name="sand",
    description="Dry sand as a continuum: resistive force theory on the bucket plates",
    model="rft",
    # Li, Zhang & Goldman (Science 2013) generic coefficients times zeta; zeta ~0.6 sits
    # in the range they report for dry granular media of loose-to-medium packing.
    rft_scale=0.6,
    rft_scale_spread=0.15,  # packing varies between manual resets (volume fraction 0.58-0.63)
    surface_roughness_m=0.002,  # a hand-levelled surface, +-2 mm
    physical_size_range_m=(0.00006, 0.002),
    sources="RFT: Li, Zhang, Goldman, Science 339 (2013); grain sizes: USDA sand classes.",
))

register(TerrainSpec(
    name="pea_pebbles",
    description="Rounded river pebbles (capsules), heavy, moderately rough",
    model="particles",
    shape="capsule",
    # Coarse-grained x ~3.3 from 6-10 mm: at 20-26 mm the bed held 230 dynamic capsules and
    # 776 contacts (0.85x real time); 23-30 mm, 170 and 537 (1.19x; docs/physics.md, Speed).
    size_range_m=(0.023, 0.030),
    aspect_range=(0.65, 0.9),  # diameter / length: rounded, slightly elongated
    density_kg_m3=2650.0,  # quartz
    friction=0.5,  # wet/dry rounded gravel, 0.4-0.6
    # Real pebbles are not smooth capsules: rolling resistance stands in for their shape
    # (~0.2 x the 9-11 mm radius). A plunge jammed 1 of 5 times without it, 4 of 5 with it
    # on the same seeds (8 of 20 in check-sim; docs/physics.md), at about half the speed.
    rolling_friction_m=0.0023,
    solref_timeconst_s=0.006,  # 3 physics steps of 2 ms: a still capsule pile stays at rest
    physical_size_range_m=(0.006, 0.010),
    sources="Density: quartz 2650 kg/m^3; friction: gravel-on-gravel 0.4-0.6; rolling "
            "resistance for shape: Wensrich & Katterfeld, Powder Technol. 2012 (mu_r 0.1-0.3).",
    spec_version=4,  # v4: 23-30 mm (v3: 20-26 mm; v2: 4 ms contacts)
))

register(TerrainSpec(
    name="marble_chips",
    description="Angular crushed marble (random convex hulls), heavy, rough",
    model="particles",
    shape="hull",
    # Coarse-grained x ~2.6 from 10-25 mm: at 30-40 mm the active zone held ~270 hulls and
    # 1700 contacts (0.06x real time, measured); 38-48 mm halves both.
    size_range_m=(0.038, 0.048),
    aspect_range=(0.65, 0.9),
    flatness_range=(0.55, 0.8),
    irregularity=0.5,  # chipped blocks filling ~0.63 of their box
    hull_points=12,  # 4 facet points beyond the corners: compact, blocky chips
    density_kg_m3=2700.0,  # calcite
    friction=0.65,  # crushed stone 0.6-0.8
    solref_timeconst_s=0.008,  # 4 physics steps of 2 ms: a still hull pile stays at rest
    physical_size_range_m=(0.010, 0.025),
    sources="Density: calcite 2710 kg/m^3; friction: crushed limestone 0.6-0.8.",
    spec_version=3,  # v3: chipped-block hulls (v2: hulls of points on an ellipsoid)
))

register(TerrainSpec(
    name="red_mulch",
    description="Long thin bark strips (flat boxes), light, very rough, interlocking",
    model="particles",
    shape="box",
    # Length, coarse-grained from 20-50 mm: at 35-55 mm the bed held 266 dynamic strips and
    # 1404 contacts (0.66x real time); 47-74 mm, 172 and 909 (1.12x; docs/physics.md, Speed).
    size_range_m=(0.047, 0.074),
    aspect_range=(0.25, 0.4),  # width / length
    flatness_range=(0.17, 0.24),  # thickness / length (coarse-grained: >= 6 mm for stability)
    density_kg_m3=650.0,  # wet bark solid density 500-800
    friction=0.85,  # fibrous bark 0.6-0.9
    # 6 physics steps of 2 ms: at 8 ms the 47-74 mm strips of a still bed rattle (99th
    # percentile 349 mm/s, 64 rad/s after 0.5 s); at 12 ms 21 mm/s, 3 rad/s (docs/physics.md).
    solref_timeconst_s=0.012,
    rotational_inertia_scale=2.0,  # light strips spun up to 37 rad/s in plunges at 1x
    physical_size_range_m=(0.020, 0.050),
    spec_version=2,  # v2: 47-74 mm strips, 12 ms contacts (v1: 35-55 mm, 8 ms)
    sources="Bark density 500-800 kg/m^3 (USDA Wood Handbook); friction 0.6-0.9.",
))

register(TerrainSpec(
    name="wood_blocks",
    description="Toy building blocks (boxes), light, smooth",
    model="particles",
    shape="box",
    size_range_m=(0.025, 0.045),
    aspect_range=(0.5, 1.0),
    flatness_range=(0.4, 0.8),
    density_kg_m3=550.0,  # beech/pine 450-700
    friction=0.4,  # planed wood on wood 0.3-0.5
    solref_timeconst_s=0.008,  # 4 physics steps: flat faces rattle at 2 ms steps with 6 ms
    spec_version=2,  # v2: 8 ms contacts for the 2 ms physics step (v1: 6 ms)
    rotational_inertia_scale=2.0,  # at 1x blocks still spun up to 90 rad/s (one left the tray)
    physical_size_range_m=(0.020, 0.050),
    sources="Wood density 450-700 kg/m^3; wood-on-wood friction 0.3-0.5 (USDA Wood Handbook).",
))

register(TerrainSpec(
    name="fragmented_rocks",
    description="Large sharp irregular rock fragments (random convex hulls), wide size spread",
    model="particles",
    shape="hull",
    # Coarse-grained x 1.3-2.2 from 20-60 mm, clearly the largest (marble chips 38-48 mm) as
    # the real materials are; 35-65 mm flat shards packed twice the hulls (docs/physics.md).
    size_range_m=(0.045, 0.08),
    aspect_range=(0.45, 0.9),
    flatness_range=(0.3, 0.65),
    irregularity=0.7,  # deeply chipped blocks filling ~0.49 of their box
    hull_points=8,  # the corners alone: 12 facets, sharp edges and corners
    density_kg_m3=2700.0,  # granite/limestone
    friction=0.75,
    # 4 physics steps of 2 ms, the stiffest contact a still hull pile holds at that step
    # (6 ms rattled); as stiff as every other flat-faced terrain.
    solref_timeconst_s=0.008,
    held_out=True,
    physical_size_range_m=(0.020, 0.060),
    sources="Density: granite 2650-2750 kg/m^3; friction: fractured rock 0.6-0.8.",
    spec_version=3,  # v3: chipped-block hulls (v2: 45-80 mm hulls of points on an ellipsoid)
))


def _register_from_environment() -> None:
    """User terrains of a config file (`pipeline.config`) reach every worker process
    through EXCAVRL_TERRAINS (JSON): a process registers them when it imports the catalog."""
    for fields in json.loads(os.environ.get("EXCAVRL_TERRAINS", "[]")):
        register(TerrainSpec(**{k: tuple(v) if isinstance(v, list) else v for k, v in fields.items()}),
                 replace=True)


_register_from_environment()
