"""Terrain specifications: one frozen record per material.

A terrain is data. Adding one means writing a `TerrainSpec` and registering it
(`excavrl.terrains.register`); the scene builder, bed cache, environment and CLI pick
it up from there. Every physical constant carries its unit in the field name or
comment; the values and their sources are documented in `docs/physics.md`.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from typing import Literal

from ..runtime.files import short_hash

ModelKind = Literal["particles", "rft"]
ShapeKind = Literal["capsule", "box", "hull"]

_SHAPES = ("capsule", "box", "hull")
# Fields added after beds were first cached, with the value that reproduces the old
# physics: left out of the content hash at that value, so existing caches stay valid.
_ADDED_LATER = {"rolling_friction_m": 0.0, "rotational_inertia_scale": 1.0}
# Fields that act only during an episode, never while a bed settles (inertia does not
# move a static equilibrium): left out of the bed cache key.
EPISODE_ONLY_FIELDS = ("rotational_inertia_scale",)



def _check_range(name: str, value: tuple[float, float], low: float, high: float) -> None:
    if len(value) != 2 or not (low <= value[0] <= value[1] <= high):
        raise ValueError(
            f"TerrainSpec.{name}={value!r} is invalid: expected (min, max) with "
            f"{low} <= min <= max <= {high}."
        )


@dataclass(frozen=True)
class TerrainSpec:
    """Everything the simulator needs to know about one terrain material."""

    name: str  # terrain id, e.g. "marble_chips" (lower-case, underscores)
    description: str  # one line for `excavrl terrains`
    model: ModelKind  # "particles": rigid bodies in a tray; "rft": resistive-force continuum
    # --- simulated particles (model == "particles") -------------------------------
    shape: ShapeKind | None = None  # capsule (rounded), box (blocks, strips), hull (angular)
    size_range_m: tuple[float, float] = (0.0, 0.0)  # longest dimension of a simulated particle
    aspect_range: tuple[float, float] = (1.0, 1.0)  # middle / longest dimension
    flatness_range: tuple[float, float] = (1.0, 1.0)  # shortest / longest dimension
    irregularity: float = 0.0  # hull only: 0 = a box; corners chipped by up to this fraction per axis
    hull_points: int = 8  # hull only: 8 corners (sharpest) + extra surface points (more facets)
    density_kg_m3: float = 2650.0  # solid density of one particle
    friction: float = 0.5  # Coulomb sliding friction coefficient, particle-particle
    # Rolling (and torsional) resistance (m: resisting torque / normal force), 0 = none. Coarse-grained
    # DEM uses it for the shape irregularity a smooth primitive lacks; costs 6 rows per
    # contact instead of 3.
    rolling_friction_m: float = 0.0
    solref_timeconst_s: float = 0.004  # contact stiffness time constant (>= 2 timesteps)
    # Rotational inertia scaling (DEM practice for quasi-static flow): during episodes every
    # particle's rotational inertia gains (scale - 1) x its largest principal moment on each
    # axis, so light particles pinched by the bucket are not spun up by the soft contacts.
    rotational_inertia_scale: float = 1.0
    solref_dampratio: float = 1.0  # contact damping ratio (1 = critical)
    physical_size_range_m: tuple[float, float] = (0.0, 0.0)  # the real material's sizes
    # --- resistive force theory continuum (model == "rft") --------------------------
    rft_scale: float = 0.0  # zeta: scales the generic RFT coefficients of Li et al. 2013
    rft_scale_spread: float = 0.0  # relative per-bed variation of zeta (packing state)
    surface_roughness_m: float = 0.0  # std of the random surface height field
    # --- bookkeeping ----------------------------------------------------------------
    held_out: bool = False  # excluded from training by default (unseen terrain)
    sources: str = ""  # where the numbers come from
    spec_version: int = 1  # bump when the physics of this terrain changes (invalidates caches)

    def __post_init__(self) -> None:
        if not self.name or not self.name.replace("_", "").isalnum() or self.name.lower() != self.name:
            raise ValueError(
                f"TerrainSpec.name={self.name!r} is invalid: use lower-case letters, digits "
                "and underscores, e.g. 'marble_chips'."
            )
        if self.model not in ("particles", "rft"):
            raise ValueError(
                f"TerrainSpec.model={self.model!r} is invalid: choose 'particles' or 'rft'."
            )
        if self.model == "particles":
            if self.shape not in _SHAPES:
                raise ValueError(
                    f"TerrainSpec.shape={self.shape!r} is invalid for a particle terrain: "
                    f"choose one of {', '.join(_SHAPES)}."
                )
            _check_range("size_range_m", self.size_range_m, 0.004, 0.2)
            _check_range("aspect_range", self.aspect_range, 0.05, 1.0)
            _check_range("flatness_range", self.flatness_range, 0.05, 1.0)
            if not 0.0 <= self.irregularity <= 0.9:
                raise ValueError(
                    f"TerrainSpec.irregularity={self.irregularity} is invalid: expected 0..0.9 "
                    "(0 = a box; 0.9 = corners chipped by up to 90% per axis)."
                )
            if not 8 <= self.hull_points <= 64:
                raise ValueError(
                    f"TerrainSpec.hull_points={self.hull_points} is invalid: expected 8..64 "
                    "(the 8 corners of a chipped block, plus facet points)."
                )
            if not 50.0 <= self.density_kg_m3 <= 20000.0:
                raise ValueError(
                    f"TerrainSpec.density_kg_m3={self.density_kg_m3} is invalid: "
                    "expected 50..20000 kg/m^3."
                )
            if not 0.0 < self.friction <= 2.0:
                raise ValueError(f"TerrainSpec.friction={self.friction} is invalid: expected (0, 2].")
            if not 0.0 <= self.rolling_friction_m <= 0.01:
                raise ValueError(f"TerrainSpec.rolling_friction_m={self.rolling_friction_m} is invalid: "
                                 "expected 0..0.01 m (0 = no rolling resistance).")
            if not 1.0 <= self.rotational_inertia_scale <= 10.0:
                raise ValueError(f"TerrainSpec.rotational_inertia_scale={self.rotational_inertia_scale} is "
                                 "invalid: expected 1..10 (1 = the solid's own inertia).")
            if not 0.0 < self.solref_timeconst_s <= 0.1:
                raise ValueError(
                    f"TerrainSpec.solref_timeconst_s={self.solref_timeconst_s} is invalid: "
                    "expected (0, 0.1] s (and at least two physics timesteps)."
                )
        else:
            if not 0.0 < self.rft_scale <= 10.0:
                raise ValueError(
                    f"TerrainSpec.rft_scale={self.rft_scale} is invalid for an 'rft' terrain: "
                    "expected (0, 10]."
                )
            if not 0.0 <= self.rft_scale_spread < 1.0:
                raise ValueError(
                    f"TerrainSpec.rft_scale_spread={self.rft_scale_spread} is invalid: "
                    "expected [0, 1)."
                )
            if not 0.0 <= self.surface_roughness_m <= 0.01:
                raise ValueError(
                    f"TerrainSpec.surface_roughness_m={self.surface_roughness_m} is invalid: "
                    "expected 0..0.01 m."
                )

    @property
    def mean_size_m(self) -> float:
        """Mean longest dimension of a simulated particle (0 for continua)."""
        return 0.5 * (self.size_range_m[0] + self.size_range_m[1])

    def to_dict(self) -> dict:
        return asdict(self)

    def content_hash(self, episode_fields: bool = True) -> str:
        """Hash of every physical field; `episode_fields=False` leaves out those that do not
        shape a settled bed (the bed cache key: a changed spec never reuses an old bed)."""
        skip = ("description", "sources") + (() if episode_fields else EPISODE_ONLY_FIELDS)
        payload = {k: v for k, v in self.to_dict().items() if k not in skip
                   and not (k in _ADDED_LATER and v == _ADDED_LATER[k])}
        return short_hash(json.dumps(payload, sort_keys=True))
