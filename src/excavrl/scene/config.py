"""Geometry and solver settings of the simulated testbed (SI units)."""

from __future__ import annotations

from dataclasses import asdict, dataclass


def _positive(owner: str, **fields: float) -> None:
    for name, value in fields.items():
        if not value > 0:
            raise ValueError(f"{owner}.{name}={value!r} is invalid: it must be > 0.")


@dataclass(frozen=True)
class BucketGeometry:
    """An excavator-style bucket of steel plates; the wrist (flange) is the frame origin.

    At pitch 0 the floor slopes down toward the lip at `floor_angle_rad` below horizontal,
    so the teeth are the lowest point: the attitude a bucket starts a penetration in.
    """

    width_m: float = 0.07  # inner width between the side plates (y)
    floor_length_m: float = 0.08  # heel to lip, along the floor
    back_height_m: float = 0.06  # wrist to heel, along the back plate
    floor_angle_rad: float = 0.61  # 35 deg below horizontal
    plate_thickness_m: float = 0.004  # 4 mm steel plate
    teeth_count: int = 4
    teeth_length_m: float = 0.015  # beyond the lip
    teeth_width_m: float = 0.008
    steel_density_kg_m3: float = 7850.0
    steel_friction: float = 0.45  # steel on stone/wood; MuJoCo uses the max of the pair

    def __post_init__(self) -> None:
        _positive("BucketGeometry", width_m=self.width_m, floor_length_m=self.floor_length_m,
                  back_height_m=self.back_height_m, plate_thickness_m=self.plate_thickness_m,
                  teeth_length_m=self.teeth_length_m, teeth_width_m=self.teeth_width_m)
        if not 0.1 <= self.floor_angle_rad <= 1.3:
            raise ValueError(
                f"BucketGeometry.floor_angle_rad={self.floor_angle_rad} is invalid: "
                "expected 0.1..1.3 rad."
            )
        if not 1 <= self.teeth_count <= 12 or self.teeth_count * self.teeth_width_m > self.width_m:
            raise ValueError(
                f"BucketGeometry.teeth_count={self.teeth_count} with teeth_width_m="
                f"{self.teeth_width_m} does not fit the width {self.width_m} m."
            )


@dataclass(frozen=True)
class SceneConfig:
    """The tray, the particle bed and the physics solver."""

    bucket: BucketGeometry = BucketGeometry()
    # The bed one episode holds, along x (the bucket's working plane): the reach of the
    # bucket on the largest particles (+-0.156 m) plus half the contact region (0.05 m) fits.
    tray_length_m: float = 0.42
    side_gap_m: float = 0.012  # free space between a bucket side plate and a tray wall
    # The bed is deep enough that a jam reads the terrain, not the tray: under the plane
    # the teeth reach at `design_depth_m` (the task's target) lie `floor_clearance_sizes`
    # median particle lengths of dynamic material above the rigid bottom. 1.5, not 1: a
    # settled surface lies up to ~0.3 particle below its mean, and the requirement is at
    # least one particle under the target in 95% of plunges (1.25 left 2-4% short).
    design_depth_m: float = 0.05
    floor_clearance_sizes: float = 1.5
    continuum_fill_height_m: float = 0.07  # a continuum (RFT) has no bottom to reach: drawing only
    strip_beds: int = 4  # beds cut, side by side, from one long settled strip
    wall_friction: float = 0.2  # smooth acrylic walls: keep the slab from carrying load
    # Physics = controller period: the impedance law runs on every step (500 Hz). The
    # particles' contact time constants are at least 3-4 steps (docs/physics.md, 'Solver').
    timestep_s: float = 0.002
    solver_iterations: int = 15  # CG iterations: a still pile stays at rest (`excavrl bench beds`)
    ccd_iterations: int = 8  # convex-collision iterations (MuJoCo default 35): -15% step time
    # Convex pairs (hulls) collide at several points (MuJoCo's multi-CCD) instead of one.
    multi_point_convex: bool = True
    # Particles more than this many median particle lengths (x) beyond what the bucket can
    # reach from its first contact (below the target plane: what its teeth can reach) are
    # frozen into static geometry (builder.ActiveZone): frozen particles cost no solver
    # time. It does not change the settled bed (EPISODE_ONLY_FIELDS).
    active_margin_sizes: float = 1.0

    def __post_init__(self) -> None:
        _positive("SceneConfig", tray_length_m=self.tray_length_m, side_gap_m=self.side_gap_m,
                  design_depth_m=self.design_depth_m, floor_clearance_sizes=self.floor_clearance_sizes,
                  continuum_fill_height_m=self.continuum_fill_height_m, timestep_s=self.timestep_s)
        if not self.active_margin_sizes >= 0:
            raise ValueError(f"SceneConfig.active_margin_sizes={self.active_margin_sizes} is invalid: expected >= 0.")
        if self.continuum_fill_height_m <= self.design_depth_m:
            raise ValueError(f"SceneConfig.continuum_fill_height_m={self.continuum_fill_height_m} is too shallow: "
                             f"it must exceed design_depth_m ({self.design_depth_m} m).")
        if not 1e-4 <= self.timestep_s <= 0.004:
            raise ValueError(
                f"SceneConfig.timestep_s={self.timestep_s} is invalid: expected 1e-4..4e-3 s."
            )
        if not 1 <= self.strip_beds <= 64:
            raise ValueError(f"SceneConfig.strip_beds={self.strip_beds} is invalid: expected 1..64.")
        if not 1 <= self.ccd_iterations <= 200:
            raise ValueError(f"SceneConfig.ccd_iterations={self.ccd_iterations} is invalid: 1..200.")
        if not 1 <= self.solver_iterations <= 200:
            raise ValueError(
                f"SceneConfig.solver_iterations={self.solver_iterations} is invalid: 1..200."
            )

    def fill_height_m(self, mean_particle_size_m: float) -> float:
        """Bed surface above the tray bottom (m) for particles of this median length
        (0 = a continuum): the design depth plus the floor clearance."""
        if mean_particle_size_m <= 0:
            return self.continuum_fill_height_m
        return self.design_depth_m + self.floor_clearance_sizes * mean_particle_size_m

    def slab_width_m(self, mean_particle_size_m: float = 0.0) -> float:
        """Tray interior width (y): the bucket plus a gap on each side.

        The gap is at least half a particle, so particles can pass beside the bucket
        instead of being forced under it by the walls.
        """
        gap = max(self.side_gap_m, 0.5 * mean_particle_size_m)
        return self.bucket.width_m + 2 * self.bucket.plate_thickness_m + 2 * gap

    def to_dict(self) -> dict:
        return asdict(self)

    def bed_dict(self) -> dict:
        """The fields that shape a settled bed (its cache key): all but EPISODE_ONLY_FIELDS."""
        return {k: v for k, v in asdict(self).items() if k not in EPISODE_ONLY_FIELDS}


# Applied when an episode's scene is built; they do not shape the settled bed.
EPISODE_ONLY_FIELDS = ("active_margin_sizes",)
