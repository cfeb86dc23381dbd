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
    tray_length_m: float = 0.36  # interior, along x (the bucket's working plane)
    side_gap_m: float = 0.012  # free space between a bucket side plate and a tray wall
    fill_height_m: float = 0.07  # bed surface above the tray bottom: a shallow tray, 2 cm under the target
    wall_friction: float = 0.2  # smooth acrylic walls: keep the slab from carrying load
    timestep_s: float = 0.001  # physics = controller period: the 1 kHz impedance loop
    solver_iterations: int = 15  # CG iterations: 10 let a still hull pile blow up, 15 held it
    ccd_iterations: int = 8  # convex-collision iterations (MuJoCo default 35): -15% step time
    # Particles farther than this from the centre of the bucket's reach (x) at reset, or
    # with their centre below `frozen_below_m` and their highest point below
    # `frozen_top_below_m`, are frozen into static geometry: frozen particles cost no
    # solver time, and the frozen bottom layer confines the bed like the deep tray of the
    # paper. None of these changes the settled bed (EPISODE_ONLY_FIELDS).
    active_half_length_m: float = 0.10
    frozen_below_m: float = 0.015
    # The teeth stop at the target depth, 0.02 m above the bottom of a 0.07 m fill: a
    # bottom particle poking above that plane stays dynamic, or a tilted frozen strip
    # would be an immovable floor just short of the target (docs/physics.md, 'Active zone').
    # None: the centre alone decides.
    frozen_top_below_m: float | None = 0.02

    def __post_init__(self) -> None:
        _positive("SceneConfig", tray_length_m=self.tray_length_m, side_gap_m=self.side_gap_m,
                  fill_height_m=self.fill_height_m, timestep_s=self.timestep_s,
                  active_half_length_m=self.active_half_length_m)
        if not 0.0 <= self.frozen_below_m < self.fill_height_m:
            raise ValueError(f"SceneConfig.frozen_below_m={self.frozen_below_m} is invalid: expected "
                             f"0 <= frozen_below_m < fill_height_m ({self.fill_height_m} m).")
        top = self.frozen_top_below_m
        if top is not None and not 0.0 <= top < self.fill_height_m:
            raise ValueError(f"SceneConfig.frozen_top_below_m={top} is invalid: expected None or "
                             f"0 <= frozen_top_below_m < fill_height_m ({self.fill_height_m} m).")
        if self.fill_height_m < 0.06:
            raise ValueError(
                f"SceneConfig.fill_height_m={self.fill_height_m} is too shallow: the target "
                "depth is 0.05 m; use >= 0.06 m."
            )
        if not 1e-4 <= self.timestep_s <= 0.004:
            raise ValueError(
                f"SceneConfig.timestep_s={self.timestep_s} is invalid: expected 1e-4..4e-3 s."
            )
        if not 1 <= self.ccd_iterations <= 200:
            raise ValueError(f"SceneConfig.ccd_iterations={self.ccd_iterations} is invalid: 1..200.")
        if not 1 <= self.solver_iterations <= 200:
            raise ValueError(
                f"SceneConfig.solver_iterations={self.solver_iterations} is invalid: 1..200."
            )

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
EPISODE_ONLY_FIELDS = ("active_half_length_m", "frozen_below_m", "frozen_top_below_m")
