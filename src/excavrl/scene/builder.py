"""Assemble tray, particles and bucket into one MuJoCo model with MjSpec.

Everything is referred to by name. Particle bodies are named `p{i}` (dynamic) and
their geoms `pg{i}`; frozen particles are static geoms `pf{i}` of the world body.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from ..terrains.particles import ParticleShapes
from ..terrains.spec import TerrainSpec
from .bucket import ImpedanceGains, add_bucket, add_impedance
from .config import SceneConfig

_GEOM = mujoco.mjtGeom
WALL_THICKNESS_M = 0.05  # thick: a deep contact never flips its normal through a wall
TRAY_HEIGHT_M = 0.16

_COLORS = {
    "sand": (0.86, 0.74, 0.52, 1.0),
    "pea_pebbles": (0.62, 0.58, 0.52, 1.0),
    "marble_chips": (0.93, 0.93, 0.9, 1.0),
    "red_mulch": (0.55, 0.2, 0.12, 1.0),
    "wood_blocks": (0.8, 0.62, 0.38, 1.0),
    "fragmented_rocks": (0.45, 0.45, 0.47, 1.0),
}


def terrain_rgba(spec: TerrainSpec) -> tuple[float, float, float, float]:
    return _COLORS.get(spec.name, (0.6, 0.5, 0.4, 1.0))


def set_options(spec: mujoco.MjSpec, cfg: SceneConfig, timestep_s: float | None = None) -> None:
    """Solver settings chosen by measurement (docs/physics.md, 'Solver')."""
    opt = spec.option
    opt.timestep = cfg.timestep_s if timestep_s is None else timestep_s
    opt.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    opt.cone = mujoco.mjtCone.mjCONE_ELLIPTIC
    opt.solver = mujoco.mjtSolver.mjSOL_CG
    opt.iterations = cfg.solver_iterations
    opt.ls_iterations = 6
    opt.ccd_iterations = cfg.ccd_iterations
    if not cfg.multi_point_convex:
        opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_MULTICCD
    spec.visual.global_.offwidth = 1280
    spec.visual.global_.offheight = 960


def add_tray(spec: mujoco.MjSpec, cfg: SceneConfig, slab_width_m: float, length_m: float,
             front_alpha: float = 0.12) -> None:
    """Tray bottom and four walls, `length_m` long inside; the -y wall is see-through for the camera."""
    wb = spec.worldbody
    L, W, H, t = length_m, slab_width_m, TRAY_HEIGHT_M, WALL_THICKNESS_M
    fr = (cfg.wall_friction, 0.005, 0.0001)
    parts = {
        "tray_bottom": ((0, 0, -t / 2), (L / 2 + t, W / 2 + t, t / 2), 1.0),
        "tray_wall_back": ((0, W / 2 + t / 2, H / 2), (L / 2 + t, t / 2, H / 2), 1.0),
        "tray_wall_front": ((0, -W / 2 - t / 2, H / 2), (L / 2 + t, t / 2, H / 2), front_alpha),
        "tray_wall_east": ((L / 2 + t / 2, 0, H / 2), (t / 2, W / 2, H / 2), 1.0),
        "tray_wall_west": ((-L / 2 - t / 2, 0, H / 2), (t / 2, W / 2, H / 2), 1.0),
    }
    for name, (pos, size, alpha) in parts.items():
        wb.add_geom(name=name, type=_GEOM.mjGEOM_BOX, pos=pos, size=size, friction=fr,
                    rgba=(0.55, 0.58, 0.62, alpha))
    wb.add_geom(name="floor_visual", type=_GEOM.mjGEOM_PLANE, pos=(0, 0, -t), size=(1, 1, 0.01),
                contype=0, conaffinity=0, rgba=(0.82, 0.83, 0.85, 1))
    wb.add_light(name="key_light", pos=(0.1, -0.6, 0.8), dir=(-0.1, 0.6, -0.8),
                 diffuse=(0.8, 0.8, 0.8), castshadow=False)
    wb.add_light(name="fill_light", pos=(0, 0, 1.0), dir=(0, 0, -1), diffuse=(0.4, 0.4, 0.4),
                 castshadow=False)


def _particle_geom_kwargs(terrain: TerrainSpec, shapes: ParticleShapes, i: int, mesh: str | None):
    rolling = terrain.rolling_friction_m
    kw = dict(
        friction=(terrain.friction, rolling, rolling) if rolling else (terrain.friction, 0.005, 0.0001),
        solref=(terrain.solref_timeconst_s, terrain.solref_dampratio),
        density=terrain.density_kg_m3,
        rgba=terrain_rgba(terrain),
        condim=6 if rolling else 3,
    )
    if shapes.shape == "capsule":
        kw.update(type=_GEOM.mjGEOM_CAPSULE, size=shapes.size[i])
    elif shapes.shape == "box":
        kw.update(type=_GEOM.mjGEOM_BOX, size=shapes.size[i])
    else:
        kw.update(type=_GEOM.mjGEOM_MESH, meshname=mesh)
    return kw


def add_particles(spec: mujoco.MjSpec, terrain: TerrainSpec, shapes: ParticleShapes,
                  pos: np.ndarray, quat: np.ndarray, dynamic: np.ndarray) -> None:
    """Add particles; `dynamic[i]` False makes particle i static world geometry."""
    rng_shade = np.random.default_rng(len(shapes))
    for i in range(len(shapes)):
        mesh = None
        if shapes.shape == "hull":
            mesh = f"hull{i}"
            spec.add_mesh(name=mesh, uservert=shapes.hull_vertices[i].ravel().tolist())
        kw = _particle_geom_kwargs(terrain, shapes, i, mesh)
        shade = 0.85 + 0.3 * rng_shade.random()
        kw["rgba"] = tuple(min(1.0, c * shade) for c in kw["rgba"][:3]) + (1.0,)
        if dynamic[i]:
            body = spec.worldbody.add_body(name=f"p{i}", pos=pos[i], quat=quat[i])
            body.add_freejoint(name=f"pj{i}")
            body.add_geom(name=f"pg{i}", **kw)
        else:
            kw.pop("density")
            spec.worldbody.add_geom(name=f"pf{i}", pos=pos[i], quat=quat[i], **kw)


def add_camera(spec: mujoco.MjSpec, center_x: float, height: float) -> None:
    """A side camera looking through the transparent front wall (+y direction)."""
    spec.worldbody.add_camera(name="side", pos=(center_x, -0.55, height + 0.01),
                              xyaxes=(1, 0, 0, 0, 0.05, 1), fovy=32)


def add_continuum_visual(spec: mujoco.MjSpec, terrain: TerrainSpec, surface_x: np.ndarray,
                         surface_z: np.ndarray, slab_width_m: float) -> None:
    """Draw a continuum's surface profile as thin visual columns (no collision)."""
    edges = np.linspace(surface_x[0], surface_x[-1], 61)
    for k in range(60):
        x = 0.5 * (edges[k] + edges[k + 1])
        h = float(np.interp(x, surface_x, surface_z))
        spec.worldbody.add_geom(
            name=f"surface_visual_{k}", type=_GEOM.mjGEOM_BOX, pos=(x, 0, h / 2),
            size=(0.5 * (edges[k + 1] - edges[k]), slab_width_m / 2, h / 2), contype=0,
            conaffinity=0, group=1, rgba=terrain_rgba(terrain)[:3] + (0.55,))  # see the bucket


@dataclass(frozen=True)
class ActiveZone:
    """Which particles stay dynamic in an episode: those the bucket can reach, with a margin.

    x is in the tray's frame (m). Everywhere, a particle is dynamic if its centre lies within
    `half_length_m` of `center_x` (the bucket's whole reach plus the margin). A particle that
    lies entirely below `deep_below_z_m` (the plane the teeth reach at the bed's design
    depth, m above the bottom) must also lie within `deep_half_length_m` of `deep_center_x`
    (the teeth's reach plus the margin): down there only the teeth ever come, so the rest of
    that layer is frozen, still a margin away from anything the bucket touches.
    """

    center_x: float
    half_length_m: float
    deep_center_x: float
    deep_half_length_m: float
    deep_below_z_m: float
    # A particle reaching within this of x = 0 +- window_half_m stays frozen: the bed is cut
    # from a strip there, and a dynamic particle pressed into the tray's end wall is thrown
    # out through it. None: no end walls to keep clear of (settling).
    window_half_m: float | None = None

    def dynamic(self, shapes: ParticleShapes, pos: np.ndarray, quat: np.ndarray) -> np.ndarray:
        half = shapes.world_half_extents(quat)
        near = np.abs(pos[:, 0] - self.center_x) < self.half_length_m
        deep = pos[:, 2] + half[:, 2] < self.deep_below_z_m
        near_teeth = np.abs(pos[:, 0] - self.deep_center_x) < self.deep_half_length_m
        inside = True if self.window_half_m is None else np.abs(pos[:, 0]) + half[:, 0] < self.window_half_m
        return near & (~deep | near_teeth) & inside


@dataclass
class Scene:
    """A compiled episode scene and the handles the controller needs."""

    model: mujoco.MjModel
    data: mujoco.MjData
    dof: np.ndarray  # dof addresses of slide_x, slide_z, hinge_pitch
    qpos: np.ndarray  # qpos addresses of the same joints
    teeth_site: int
    bucket_body: int
    bucket_geoms: np.ndarray
    n_dynamic_particles: int
    slab_width_m: float
    tray_length_m: float
    gains: ImpedanceGains


def scale_rotational_inertia(spec: mujoco.MjSpec, compiled: mujoco.MjModel, scale: float) -> None:
    """Give each dynamic particle's free joint an armature of (scale - 1) x its largest
    principal moment of inertia (read from `compiled`, a compile of `spec`).

    Armature adds to every axis alike, so the rotational inertia grows by an isotropic
    term (frame-independent) and the mass by the same number in kg (< 0.1% here).
    Why: with soft contacts at 1 ms steps, light particles squeezed between the bucket
    and their neighbours were spun up to 50-90 rad/s (docs/physics.md, 'Terrains').
    """
    if scale == 1.0:
        return
    for j in spec.joints:
        if j.name.startswith("pj"):
            b = mujoco.mj_name2id(compiled, mujoco.mjtObj.mjOBJ_BODY, "p" + j.name[2:])
            j.armature = (scale - 1.0) * float(compiled.body_inertia[b].max())


def build_scene(cfg: SceneConfig, gains: ImpedanceGains, terrain: TerrainSpec,
                shapes: ParticleShapes | None, pos: np.ndarray | None, quat: np.ndarray | None,
                slab_width_m: float, active: ActiveZone | None = None, with_bucket: bool = True,
                surface: tuple[np.ndarray, np.ndarray] | None = None,
                tray_length_m: float | None = None) -> Scene | mujoco.MjModel:
    """Compile tray + particles (+ bucket) into a model ready to step.

    Particles outside the `active` zone are frozen (static); None keeps every particle
    dynamic (settling). The tray is
    `tray_length_m` long (default `cfg.tray_length_m`, one bed). Without the bucket
    (settling) the bare compiled model is returned.
    """
    spec = mujoco.MjSpec()
    spec.modelname = f"excavrl_{terrain.name}"
    set_options(spec, cfg)
    length = cfg.tray_length_m if tray_length_m is None else tray_length_m
    add_tray(spec, cfg, slab_width_m, length)
    n_dyn = 0
    if shapes is not None and len(shapes):
        dynamic = np.ones(len(shapes), bool) if active is None else active.dynamic(shapes, pos, quat)
        n_dyn = int(dynamic.sum())
        add_particles(spec, terrain, shapes, pos, quat, dynamic)
    if surface is not None and (shapes is None or not len(shapes)):
        add_continuum_visual(spec, terrain, surface[0], surface[1], slab_width_m)
    if not with_bucket:
        return spec.compile()
    add_bucket(spec, cfg.bucket)  # actuators follow once its mass is known
    add_camera(spec, 0.0 if active is None else active.deep_center_x, cfg.fill_height_m(terrain.mean_size_m))
    # Compile once to learn the bucket's mass, then add the impedance actuators.
    probe = spec.compile()
    scale_rotational_inertia(spec, probe, terrain.rotational_inertia_scale)
    bid = mujoco.mj_name2id(probe, mujoco.mjtObj.mjOBJ_BODY, "bucket")
    mass = float(probe.body_mass[bid])
    ipos = probe.body_ipos[bid]
    pitch_inertia = float(probe.body_inertia[bid].max() + mass * (ipos[0] ** 2 + ipos[2] ** 2))
    add_impedance(spec, gains, mass, pitch_inertia)
    model = spec.compile()
    data = mujoco.MjData(model)
    jids = [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, j)
            for j in ("slide_x", "slide_z", "hinge_pitch")]
    bucket_geoms = np.flatnonzero(model.geom_bodyid == bid)
    return Scene(
        model=model, data=data,
        dof=np.array([model.jnt_dofadr[j] for j in jids]),
        qpos=np.array([model.jnt_qposadr[j] for j in jids]),
        teeth_site=mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, "teeth"),
        bucket_body=bid, bucket_geoms=bucket_geoms, n_dynamic_particles=n_dyn,
        slab_width_m=slab_width_m, tray_length_m=length, gains=gains,
    )
