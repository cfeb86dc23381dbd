"""The Gymnasium environment: bucket penetration into a bed of rigid objects.

Version history
    v0: in development until the first release; its physics still changes with
        calibration, recorded in each terrain's spec_version, the scene config saved beside
        every result and the physics key (which names the MuJoCo version).
        2026-12-17: beds are windows of settled strips, 64 training and 64 evaluation beds
        per terrain (`bed_split`), filled to the target plus 1.5 median particles with no
        frozen bottom layer; particles beyond the bucket's reach plus one particle are
        frozen; chipped-block hulls; a 2 ms physics step; one 100 N force halt; 0.42 m beds,
        the first contact drawn over 10 cm around the point that centres the reach on the bed.
        2026-12-13: pea pebbles v2 (rolling resistance); wood blocks and red mulch scale
        their particles' rotational inertia x2 in episodes.

Observation (9 float32): c = (x, z, pitch) of the wrist relative to the origin pose
(m, m, rad); their velocities (m/s, m/s, rad/s); the estimated terrain wrench
(F_x N, F_z N, M_pitch N m). Action (8 float32 in [-1, 1]): the primitive parameters of
Table 1, see excavrl.primitives. Reward per step:
    r = -w_1 (d_target - d)^2 - w_2 ||(F_x, F_z, M_pitch)||^2,
floored at -step_cost_bound(); a jam adds -step_cost_bound() for every remaining step of
the horizon, so jamming never scores better than not jamming. `info` names each term
(reward_depth, reward_force, reward_floor, reward_jam; they sum to the reward).
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import mujoco
import numpy as np

from ..control.reflex import reflex_triggered
from ..control.wrench import WrenchEstimator
from ..primitives import PARAMETER_HIGH, PrimitiveExecutor, action_to_params
from ..scene.beds import Bed, get_bed
from ..scene.bucket import profile_points
from ..scene.builder import ActiveZone, Scene, build_scene
from ..scene.rft import RFTBucket
from ..terrains import get_terrain
from .config import PenetrationConfig

OBS_HIGH = np.array([0.5, 0.5, np.pi, 2.0, 2.0, 20.0, 1000.0, 1000.0, 1000.0], np.float32)
MAX_APPROACH_S = 3.0
BLOWUP_LINEAR_M_S = 5.0  # no particle or bucket is thrown this fast by a 0.1 m/s bucket
BLOWUP_ANGULAR_RAD_S = 1000.0  # a 1 cm particle spinning this fast has a 10 m/s rim
ESCAPE_MARGIN_M = 0.02  # a particle this far outside the tray has tunnelled out


class PenetrationEnv(gym.Env):
    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(self, terrain: str | None = None, config: PenetrationConfig | None = None,
                 render_mode: str | None = None, use_cache: bool = True,
                 render_size: tuple[int, int] = (480, 640), bed_split: str = "training"):
        if config is None:
            config = PenetrationConfig(terrain=terrain or "marble_chips")
        elif terrain is not None and terrain != config.terrain:
            config = PenetrationConfig(**{**config.__dict__, "terrain": terrain})
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode={render_mode!r} is not supported: use None or 'rgb_array'.")
        self.config = config
        self.bed_split = bed_split
        self._bed_range = config.bed_range(bed_split)  # raises for an unknown split
        self.spec_terrain = get_terrain(config.terrain)
        self.render_mode = render_mode
        self.render_size = render_size
        self.use_cache = use_cache
        self.observation_space = gym.spaces.Box(-OBS_HIGH, OBS_HIGH, dtype=np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, shape=(8,), dtype=np.float32)
        self.substeps = config.substeps
        self._beds: dict[int, Bed] = {}
        self._rft = RFTBucket(config.scene.bucket) if self.spec_terrain.model == "rft" else None
        pts = profile_points(config.scene.bucket)
        self._tip_local = pts["tip"]
        # What the bucket can reach (x) from the origin: its footprint widened by the largest
        # sweep and the teeth's arc at the largest rotation (Table 1 maxima: d_lim_x, a_lim),
        # and what the teeth alone reach (the only part that goes below the surface's
        # first few centimetres). Particles within a margin of either stay dynamic.
        d_lim, a_lim = PARAMETER_HIGH[2], PARAMETER_HIGH[5]
        arc = float(np.linalg.norm(pts["tip"])) * np.sin(a_lim)
        reach_lo, reach_hi = pts["heel"][0] - d_lim - arc, pts["tip"][0] + d_lim + arc
        margin = config.scene.active_margin_sizes * self.spec_terrain.mean_size_m
        self._reach = (float(0.5 * (reach_lo + reach_hi)), float(0.5 * (reach_hi - reach_lo)) + margin)
        self._teeth_reach = (float(pts["tip"][0]), d_lim + arc + margin)
        # The first contact x that puts the reach's centre on the window's centre.
        self._centred_contact_x = float(pts["tip"][0] - self._reach[0])
        if self.spec_terrain.model == "particles":
            half_window = 0.5 * config.scene.tray_length_m
            needed = self._reach[1] + 0.5 * config.contact_region_m
            if needed > half_window:
                raise ValueError(
                    f"Terrain {config.terrain!r}: the bucket's reach (+-{self._reach[1]:.3f} m) plus half the "
                    f"contact region ({0.5 * config.contact_region_m:.3f} m) exceeds half the bed window "
                    f"(scene.tray_length_m/2 = {half_window:.3f} m): the bucket would reach particles frozen at "
                    "the window's end walls. Lengthen scene.tray_length_m or shrink contact_region_m.")
        self._renderer = None
        self.scene: Scene | None = None
        self.executor = PrimitiveExecutor()

    # ------------------------------------------------------------------ helpers
    def bed(self, index: int) -> Bed:
        if index not in self._beds:
            self._beds[index] = get_bed(self.spec_terrain, self.config.scene, index,
                                        use_cache=self.use_cache)
        return self._beds[index]

    def _joint_state(self) -> tuple[np.ndarray, np.ndarray]:
        d, sc = self.scene.data, self.scene
        return d.qpos[sc.qpos].copy(), d.qvel[sc.dof].copy()

    def _true_wrench(self) -> np.ndarray:
        """Generalized contact force on the bucket joints (+ the continuum's, for sand)."""
        w = self.scene.data.qfrc_constraint[self.scene.dof].copy()
        if self._rft is not None:
            w += self._rft_force
        return w

    def _physics_tick(self, v_ref: np.ndarray, reanchor: np.ndarray | None = None) -> np.ndarray:
        """One 1 kHz controller tick: integrate the reference, step, estimate the wrench."""
        sc, d, dt = self.scene, self.scene.data, self.scene.model.opt.timestep
        if reanchor is not None and reanchor.any():
            q_now = d.qpos[sc.qpos]
            self._ref = np.where(reanchor, q_now, self._ref)
        self._ref = self._ref + v_ref * dt
        if self._origin is not None:
            rel = self._ref - self._origin
            rel = np.clip(rel, self._ws_low, self._ws_high)
            self._ref = self._origin + rel
        d.ctrl[:] = self._ref + self._kd_over_kp * v_ref
        if self._rft is not None:
            self._rft_force = self._rft.generalized_force(
                d.qpos[sc.qpos], d.qvel[sc.dof], self._bed.surface_x_m,
                self._bed.surface_z_m, self._bed.rft_scale)
            d.qfrc_applied[sc.dof] = self._rft_force
        mujoco.mj_step(sc.model, d)
        return self.estimator.update(self._true_wrench())

    def _teeth_z(self) -> float:
        return float(self.scene.data.site_xpos[self.scene.teeth_site][2])

    def _observation(self) -> np.ndarray:
        q, qd = self._joint_state()
        obs = np.concatenate([q - self._origin, qd, self.estimator.value]).astype(np.float32)
        return np.clip(obs, -OBS_HIGH, OBS_HIGH)

    def _unstable(self) -> str | None:
        d = self.scene.data
        if d.warning[mujoco.mjtWarning.mjWARN_BADQACC].number > 0:
            return "MuJoCo reset the simulation (bad acceleration)"
        if not (np.all(np.isfinite(d.qpos)) and np.all(np.isfinite(d.qvel))):
            return "non-finite state"
        if (np.abs(d.qvel[self._linear_dofs]).max() > BLOWUP_LINEAR_M_S
                or np.abs(d.qvel[self._angular_dofs]).max(initial=0.0) > BLOWUP_ANGULAR_RAD_S):
            return "velocity blow-up"
        if self.scene.n_dynamic_particles:
            xp = d.xpos[self._particle_bodies]
            half_l = self.scene.tray_length_m / 2 + ESCAPE_MARGIN_M
            half_w = self.scene.slab_width_m / 2 + ESCAPE_MARGIN_M
            if (np.abs(xp[:, 0]).max() > half_l or np.abs(xp[:, 1]).max() > half_w
                    or xp[:, 2].min() < -ESCAPE_MARGIN_M):
                return "particle left the tray (tunnelling)"
        return None

    def _warnings(self) -> int:
        return int(sum(w.number for w in self.scene.data.warning))

    # ------------------------------------------------------------------ gym API
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        cfg, rng = self.config, self.np_random
        options = options or {}
        if "bed" in options:
            bed_index = int(options["bed"])
        elif seed is not None:
            bed_index = cfg.bed_for_seed(seed, self.bed_split)
        else:
            bed_index = self._bed_range[int(rng.integers(len(self._bed_range)))]
        contact_x = float(options.get(
            "contact_x", self._centred_contact_x + rng.uniform(-0.5, 0.5) * cfg.contact_region_m))
        self._bed = self.bed(bed_index)
        self._last_bed, self._last_contact_x = bed_index, contact_x
        spec = self.spec_terrain
        wrist_x = contact_x - float(self._tip_local[0])
        active = ActiveZone(center_x=wrist_x + self._reach[0], half_length_m=self._reach[1],
                            deep_center_x=wrist_x + self._teeth_reach[0], deep_half_length_m=self._teeth_reach[1],
                            deep_below_z_m=self._bed.fill_height_m - cfg.scene.design_depth_m,
                            window_half_m=0.5 * cfg.scene.tray_length_m)
        self.scene = build_scene(cfg.scene, cfg.gains, spec, self._bed.shapes, self._bed.pos,
                                 self._bed.quat, self._bed.slab_width_m, active=active,
                                 surface=(self._bed.surface_x_m, self._bed.surface_z_m))
        m, d = self.scene.model, self.scene.data
        self._particle_bodies = np.array([
            i for i in range(m.nbody) if mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, i)
            and mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, i).startswith("p")], int)
        free = [m.body_dofadr[b] for b in self._particle_bodies]
        self._linear_dofs = np.array(
            list(self.scene.dof[:2]) + [a + k for a in free for k in range(3)], int)
        self._angular_dofs = np.array([a + k for a in free for k in range(3, 6)], int)
        kp = m.actuator_gainprm[:, 0]
        kv = -m.actuator_biasprm[:, 2]
        self._kd_over_kp = kv / kp
        # Start with the lowest bucket point 5 mm above the highest surface under it.
        pts = profile_points(cfg.scene.bucket)
        lo_x, hi_x = wrist_x + pts["heel"][0], wrist_x + pts["tip"][0]
        sel = (self._bed.surface_x_m >= lo_x - 0.01) & (self._bed.surface_x_m <= hi_x + 0.01)
        surface_top = float(self._bed.surface_z_m[sel].max())
        z_start = surface_top + 0.005 - float(pts["tip"][1])
        d.qpos[self.scene.qpos] = (wrist_x, z_start, 0.0)
        mujoco.mj_forward(m, d)
        self.estimator = WrenchEstimator(cfg.sensor, m.opt.timestep, rng)
        self._rft_force = np.zeros(3)
        self._origin = None
        self._ref = np.array([wrist_x, z_start, 0.0])
        # Approach: descend slowly until the contact force exceeds the threshold.
        v_down = np.array([0.0, -cfg.approach_speed_m_s, 0.0])
        steps = int(MAX_APPROACH_S / m.opt.timestep)
        self.approach_contact = False
        for _ in range(steps):
            w = self._physics_tick(v_down)
            if np.hypot(w[0], w[1]) > cfg.contact_threshold_N:
                self.approach_contact = True
                break
        q, _ = self._joint_state()
        self._origin = q.copy()
        self._ref = q.copy()
        self._ws_low = np.array([-cfg.workspace_x_m, -cfg.workspace_down_m,
                                 -cfg.workspace_pitch_rad])
        self._ws_high = np.array([cfg.workspace_x_m, cfg.workspace_up_m, cfg.workspace_pitch_rad])
        self.surface_z = self._teeth_z()
        self.executor.reset()
        self.t = 0
        self.max_force = float(np.hypot(*self.estimator.value[:2]))
        self._warn0 = 0
        self.sim_time_s = float(d.time)
        info = self._info(jammed=False, success=False, unstable=None)
        info.update(bed=bed_index, contact_x_m=contact_x,
                    n_dynamic_particles=self.scene.n_dynamic_particles,
                    approach_contact=self.approach_contact)
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
        return self._observation(), info

    def step(self, action):
        """One 10 Hz agent step with the primitives' parameters."""
        params = action_to_params(action)
        self.executor.set_params(params)
        return self._advance(self.executor.velocity, params, self.executor.reacted)

    def step_velocity(self, velocity) -> tuple:
        """One agent step tracking a raw bucket velocity (v_x m/s, v_z m/s, w rad/s).

        No primitive reacts: the reference moves whatever the force (as a fixed
        trajectory or a teleoperator's joystick does); only the reflex can stop it.
        """
        v = np.asarray(velocity, dtype=np.float64)
        if v.shape != (3,) or not np.all(np.isfinite(v)):
            raise ValueError(f"velocity must be 3 finite floats (v_x, v_z, w), got {velocity!r}.")
        return self._advance(lambda rel, w: v, np.full(8, np.nan), None)

    def _advance(self, velocity_fn, params, reacted):
        if self.scene is None or self._origin is None:
            raise RuntimeError("Call reset() before step().")
        jammed = False
        unstable = None
        q, _ = self._joint_state()
        w = self.estimator.value
        thresholds = self.config.reflex.thresholds()
        for k in range(self.substeps):
            v_ref = velocity_fn(q - self._origin, w)
            w = self._physics_tick(v_ref, reacted)
            q = self.scene.data.qpos[self.scene.qpos]
            f = float(np.hypot(w[0], w[1]))
            if f > self.max_force:
                self.max_force = f
            if reflex_triggered(w, thresholds):
                jammed = True
                break
            if k % 20 == 19 and not np.all(np.isfinite(q)):
                break
        unstable = self._unstable()
        self.t += 1
        cfg = self.config
        depth = self.surface_z - self._teeth_z()
        terms = {k: float(v) for k, v in cfg.reward_terms(depth, w, self.t, jammed).items()}
        reward = sum(terms.values())
        success = (not jammed) and depth >= cfg.target_depth_m
        terminated = bool(jammed or success or unstable)
        truncated = bool(not terminated and self.t >= cfg.horizon_steps)
        info = self._info(jammed=jammed, success=success, unstable=unstable)
        info.update(**terms, params=params)
        return self._observation(), float(reward), terminated, truncated, info

    def _info(self, jammed: bool, success: bool, unstable: str | None) -> dict[str, Any]:
        depth = self.surface_z - self._teeth_z() if self._origin is not None else 0.0
        return {
            "depth_m": float(depth),
            "teeth_height_m": self._teeth_z(),  # above the rigid tray bottom (how near the floor)
            "wrench": self.estimator.value.copy(),
            "max_contact_force_N": float(self.max_force),
            "jammed": bool(jammed),
            "success": bool(success),
            "unstable": unstable is not None,
            "unstable_reason": unstable or "",
            "mujoco_warnings": self._warnings(),
            "sim_time_s": float(self.scene.data.time),
            "step": int(getattr(self, "t", 0)),
        }

    def render(self):
        if self.render_mode != "rgb_array" or self.scene is None:
            return None
        if self._renderer is None:
            try:
                self._renderer = mujoco.Renderer(self.scene.model, *self.render_size)
            except Exception as exc:
                raise RuntimeError(
                    f"MuJoCo could not open an offscreen OpenGL context ({exc}). Set "
                    "MUJOCO_GL=egl (Debian: apt-get install libegl1) or MUJOCO_GL=osmesa "
                    "(apt-get install libosmesa6) before starting Python."
                ) from exc
        self._renderer.update_scene(self.scene.data, camera="side")
        return self._renderer.render().copy()

    def close(self):
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
