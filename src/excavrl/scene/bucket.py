"""The bucket: steel plates on a planar (x, z, pitch) robot wrist, built with MjSpec.

The three joints stand for the Franka's Cartesian motion in the x-z plane (the paper uses
four joints to emulate a 4-DoF excavator). Their armature is the robot's reflected
inertia; the position actuators with damping *are* the Cartesian impedance controller
(force = K (q_ref - q) + D (v_ref - v), evaluated every physics step, i.e. at 1 kHz).
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from .config import BucketGeometry

JOINTS = ("slide_x", "slide_z", "hinge_pitch")

# Reflected inertia of a Franka arm at the flange in the x-z plane: a few kg
# translationally (Khatib's operational-space inertia of a 7-DoF arm near its usual
# pose), ~0.02 kg m^2 about the wrist pitch axis.
REFLECTED_MASS_KG = 2.5
REFLECTED_PITCH_INERTIA_KGM2 = 0.02


@dataclass(frozen=True)
class ImpedanceGains:
    """Cartesian impedance of the controller (what the Franka's impedance mode exposes)."""

    stiffness_xz_N_per_m: float = 3000.0  # Franka Cartesian impedance: up to ~3000 N/m
    stiffness_pitch_Nm_per_rad: float = 100.0
    damping_ratio: float = 1.0  # critical damping with respect to the reflected inertia
    force_limit_N: float = 250.0  # the arm's strength in x and z (actuator saturation)
    moment_limit_Nm: float = 120.0

    def __post_init__(self) -> None:
        for name in ("stiffness_xz_N_per_m", "stiffness_pitch_Nm_per_rad", "damping_ratio",
                     "force_limit_N", "moment_limit_Nm"):
            if not getattr(self, name) > 0:
                raise ValueError(f"ImpedanceGains.{name}={getattr(self, name)} must be > 0.")

    def damping(self, bucket_mass_kg: float, bucket_pitch_inertia: float) -> tuple[float, float]:
        """Damping (N s/m, N m s/rad) for the requested ratio with the moving inertia."""
        m = REFLECTED_MASS_KG + bucket_mass_kg
        i = REFLECTED_PITCH_INERTIA_KGM2 + bucket_pitch_inertia
        d_xz = 2.0 * self.damping_ratio * np.sqrt(self.stiffness_xz_N_per_m * m)
        d_pitch = 2.0 * self.damping_ratio * np.sqrt(self.stiffness_pitch_Nm_per_rad * i)
        return float(d_xz), float(d_pitch)


def profile_points(g: BucketGeometry) -> dict[str, np.ndarray]:
    """Key points of the bucket profile in the wrist frame (x forward, z up), metres."""
    heel = np.array([-0.5 * g.floor_length_m * np.cos(g.floor_angle_rad), -g.back_height_m])
    direction = np.array([np.cos(g.floor_angle_rad), -np.sin(g.floor_angle_rad)])
    lip = heel + g.floor_length_m * direction
    tip = lip + g.teeth_length_m * direction
    back_top = np.array([heel[0], -0.01])
    return {"heel": heel, "lip": lip, "tip": tip, "back_top": back_top, "direction": direction}


def _plate(body, name: str, a: np.ndarray, b: np.ndarray, half_width: float, t: float,
           g: BucketGeometry, y: float = 0.0) -> None:
    """A box plate from profile point a to b (x-z), `half_width` along y."""
    mid = 0.5 * (a + b)
    d = b - a
    length = float(np.linalg.norm(d))
    angle = float(np.arctan2(d[1], d[0]))  # rotation of the plate's x axis in the x-z plane
    # rotation about -y by `angle` maps +x onto (cos, sin) in x-z
    quat = np.array([np.cos(-angle / 2), 0.0, np.sin(-angle / 2), 0.0])
    body.add_geom(
        name=name, type=mujoco.mjtGeom.mjGEOM_BOX, pos=(mid[0], y, mid[1]), quat=quat,
        size=(0.5 * length, half_width, 0.5 * t), density=g.steel_density_kg_m3,
        friction=(g.steel_friction, 0.005, 0.0001), rgba=(0.55, 0.57, 0.6, 1.0),
    )


def add_bucket(spec: mujoco.MjSpec, g: BucketGeometry) -> None:
    """Add the bucket body, its three joints and the impedance actuators to `spec`."""
    pts = profile_points(g)
    body = spec.worldbody.add_body(name="bucket", pos=(0.0, 0.0, 0.0), gravcomp=1.0)
    body.add_joint(name="slide_x", type=mujoco.mjtJoint.mjJNT_SLIDE, axis=(1, 0, 0),
                   armature=REFLECTED_MASS_KG)
    body.add_joint(name="slide_z", type=mujoco.mjtJoint.mjJNT_SLIDE, axis=(0, 0, 1),
                   armature=REFLECTED_MASS_KG)
    # +pitch rotates the teeth forward-down (about +y: x turns toward -z)
    body.add_joint(name="hinge_pitch", type=mujoco.mjtJoint.mjJNT_HINGE, axis=(0, 1, 0),
                   armature=REFLECTED_PITCH_INERTIA_KGM2)
    t = g.plate_thickness_m
    half_w = 0.5 * g.width_m + t
    _plate(body, "bucket_floor", pts["heel"], pts["lip"], half_w, t, g)
    _plate(body, "bucket_back", pts["back_top"], pts["heel"], half_w, t, g)
    # Side plates: convex hulls of the profile polygon, extruded by the plate thickness.
    poly = np.array([pts["back_top"], pts["heel"], pts["lip"], [pts["lip"][0], -0.01]])
    for side, y in (("left", 0.5 * g.width_m + 0.5 * t), ("right", -0.5 * g.width_m - 0.5 * t)):
        verts = np.array([[px, dy, pz] for px, pz in poly for dy in (-0.5 * t, 0.5 * t)])
        spec.add_mesh(name=f"bucket_side_{side}", uservert=verts.ravel().tolist())
        body.add_geom(name=f"bucket_side_{side}", type=mujoco.mjtGeom.mjGEOM_MESH,
                      meshname=f"bucket_side_{side}", pos=(0, y, 0),
                      density=g.steel_density_kg_m3,
                      friction=(g.steel_friction, 0.005, 0.0001),
                      # the camera-side plate is drawn see-through (rendering only)
                      rgba=(0.5, 0.52, 0.55, 0.45 if side == "right" else 1.0))
    # Teeth: short plates continuing the floor past the lip.
    spacing = g.width_m / g.teeth_count
    for i in range(g.teeth_count):
        y = -0.5 * g.width_m + spacing * (i + 0.5)
        _plate(body, f"bucket_tooth_{i}", pts["lip"] - 0.002 * pts["direction"], pts["tip"],
               0.5 * g.teeth_width_m, t, g, y=y)
    body.add_site(name="teeth", pos=(pts["tip"][0], 0.0, pts["tip"][1]), size=(0.003, 0, 0),
                  rgba=(1, 0.2, 0.2, 1))
    body.add_site(name="wrist", pos=(0, 0, 0), size=(0.004, 0, 0), rgba=(0.2, 0.2, 1, 1))
    # Visual flange and rod up to the robot (no collision).
    body.add_geom(name="flange_visual", type=mujoco.mjtGeom.mjGEOM_CYLINDER,
                  fromto=(0, 0, 0.0, 0, 0, 0.12), size=(0.012, 0, 0), contype=0,
                  conaffinity=0, group=1, density=0, rgba=(0.9, 0.9, 0.92, 1))


def add_impedance(spec: mujoco.MjSpec, gains: ImpedanceGains, bucket_mass_kg: float,
                  bucket_pitch_inertia: float) -> None:
    """Position actuators with damping: the Cartesian impedance law on each joint."""
    d_xz, d_pitch = gains.damping(bucket_mass_kg, bucket_pitch_inertia)
    for joint, kp, kv, limit in (
        ("slide_x", gains.stiffness_xz_N_per_m, d_xz, gains.force_limit_N),
        ("slide_z", gains.stiffness_xz_N_per_m, d_xz, gains.force_limit_N),
        ("hinge_pitch", gains.stiffness_pitch_Nm_per_rad, d_pitch, gains.moment_limit_Nm),
    ):
        act = spec.add_actuator(name=f"impedance_{joint}", target=joint,
                                trntype=mujoco.mjtTrn.mjTRN_JOINT)
        act.set_to_position(kp=kp, kv=kv)
        act.ctrllimited = mujoco.mjtLimited.mjLIMITED_FALSE
        act.forcelimited = mujoco.mjtLimited.mjLIMITED_TRUE
        act.forcerange = (-limit, limit)
