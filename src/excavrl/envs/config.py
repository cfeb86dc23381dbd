"""Configuration of the penetration task (validated at construction)."""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field

import numpy as np

from ..control.reflex import ReflexConfig
from ..control.wrench import WrenchSensorConfig
from ..runtime.files import short_hash
from ..scene.bucket import ImpedanceGains
from ..scene.config import SceneConfig
from ..terrains import get_terrain


@dataclass(frozen=True)
class PenetrationConfig:
    """The episode, the reward and everything below them."""

    terrain: str = "marble_chips"  # terrain id (see `excavrl terrains`)
    agent_rate_hz: float = 10.0  # policy decisions per second
    horizon_steps: int = 150  # truncation: 15 s at 10 Hz (demonstrations take 4-12 s)
    target_depth_m: float = 0.05  # d_target: success when the teeth are this deep
    depth_weight: float = 400.0  # w_1 of the paper
    force_weight: float = 0.0004  # w_2 of the paper, on ||(F_x, F_z, M_pitch)||^2
    contact_threshold_N: float = 3.0  # the approach stops when ||F|| exceeds this
    approach_speed_m_s: float = 0.03  # slow descent before the episode starts
    # First contact x is drawn uniformly over this extent (the x-extent of the paper's
    # 10 x 15 cm region), placed so that the bucket's reach (its sweep and rotation at
    # Table 1's largest limits, plus one particle) is centred on the bed window: everything
    # the bucket can reach then lies inside the window, away from the end walls where a bed
    # is cut from its strip (the window is long enough on every terrain: scene.tray_length_m).
    contact_region_m: float = 0.10
    # Distinct settled beds per terrain: beds 0.. train (data collection, fine-tuning),
    # the next `evaluation_beds` evaluate; no evaluation runs on a bed that made training data.
    training_beds: int = 64
    evaluation_beds: int = 64
    # Workspace of the reference relative to the origin: the robot will not go further.
    workspace_x_m: float = 0.06
    workspace_up_m: float = 0.05
    workspace_down_m: float = 0.10
    workspace_pitch_rad: float = 0.35
    min_depth_for_bound_m: float = -0.15  # lowest depth assumed by the per-step reward floor
    scene: SceneConfig = field(default_factory=SceneConfig)
    gains: ImpedanceGains = field(default_factory=ImpedanceGains)
    sensor: WrenchSensorConfig = field(default_factory=WrenchSensorConfig)
    reflex: ReflexConfig = field(default_factory=ReflexConfig)

    def __post_init__(self) -> None:
        spec = get_terrain(self.terrain)  # raises with the list of valid ids
        if spec.model == "particles" and spec.solref_timeconst_s < 2 * self.scene.timestep_s:
            raise ValueError(
                f"Terrain {spec.name!r}: solref_timeconst_s={spec.solref_timeconst_s} s is below two physics "
                f"steps (scene.timestep_s={self.scene.timestep_s} s); MuJoCo would stiffen nothing and the "
                "contacts can chatter. Use a time constant of at least 2 (better 3-4) physics steps."
            )
        checks = {
            "agent_rate_hz": 0 < self.agent_rate_hz <= 100,
            "horizon_steps": 1 <= self.horizon_steps <= 10000,
            "target_depth_m": 0 < self.target_depth_m <= self.scene.design_depth_m,
            "depth_weight": self.depth_weight >= 0,
            "force_weight": self.force_weight >= 0,
            "contact_threshold_N": 0 < self.contact_threshold_N < 40,
            "approach_speed_m_s": 0 < self.approach_speed_m_s <= 0.1,
            "contact_region_m": 0 <= self.contact_region_m <= 0.5 * self.scene.tray_length_m,
            "training_beds": 1 <= self.training_beds <= 100000,
            "evaluation_beds": 1 <= self.evaluation_beds <= 100000,
        }
        for name, ok in checks.items():
            if not ok:
                raise ValueError(
                    f"PenetrationConfig.{name}={getattr(self, name)!r} is out of range; "
                    "see the field's comment in excavrl/envs/config.py for valid values."
                )
        if self.training_beds % self.scene.strip_beds:
            raise ValueError(
                f"PenetrationConfig.training_beds={self.training_beds} is not a multiple of "
                f"scene.strip_beds={self.scene.strip_beds}: evaluation beds would share a settled strip "
                "with training beds. Choose a multiple."
            )
        steps = 1.0 / (self.agent_rate_hz * self.scene.timestep_s)
        if abs(steps - round(steps)) > 1e-6:
            raise ValueError(
                f"agent_rate_hz={self.agent_rate_hz} and timestep_s={self.scene.timestep_s} "
                f"give {steps:.3f} physics steps per agent step; choose them so it is an integer."
            )

    def bed_range(self, split: str) -> range:
        """The bed indices of `split` ("training" or "evaluation")."""
        if split == "training":
            return range(self.training_beds)
        if split == "evaluation":
            return range(self.training_beds, self.training_beds + self.evaluation_beds)
        raise ValueError(f"Unknown bed split {split!r}: choose 'training' or 'evaluation'.")

    def bed_for_seed(self, seed: int, split: str = "training") -> int:
        """The bed a reset with `seed` uses: round robin over the split, so consecutive
        seeds fill one settled strip before the next is needed."""
        beds = self.bed_range(split)
        return beds[seed % len(beds)]

    @property
    def substeps(self) -> int:
        """Physics (= controller) steps per agent step."""
        return int(round(1.0 / (self.agent_rate_hz * self.scene.timestep_s)))

    def step_cost_bound(self) -> float:
        """Largest per-step cost of a non-jammed step (the reward's floor is its negative)."""
        th = self.reflex.thresholds()
        depth_gap = self.target_depth_m - self.min_depth_for_bound_m
        return float(self.depth_weight * depth_gap**2 + self.force_weight * (th**2).sum())

    def reward_terms(self, depth_m, wrench, step, jammed) -> dict:
        """The reward's named terms for the step that reached `depth_m` and `wrench`.

        r = -w_1 (d_target - d)^2 - w_2 ||W||^2, floored at -B (B = step_cost_bound()), and a
        jam adds -B per remaining step of the horizon (`step` counts from 1). Works on
        scalars and on arrays (rows = steps), so logs are scored exactly as the env scores.
        """
        depth = np.asarray(depth_m, dtype=np.float64)
        w = np.asarray(wrench, dtype=np.float64)
        bound = self.step_cost_bound()
        r_depth = -self.depth_weight * (self.target_depth_m - depth) ** 2
        r_force = -self.force_weight * np.sum(w * w, axis=-1)
        raw = r_depth + r_force
        r_floor = np.maximum(raw, -bound) - raw
        remaining = np.maximum(self.horizon_steps - np.asarray(step), 0)
        r_jam = np.where(np.asarray(jammed, dtype=bool), -bound * remaining, 0.0)
        return {"reward_depth": r_depth, "reward_force": r_force, "reward_floor": r_floor, "reward_jam": r_jam}

    def to_dict(self) -> dict:
        return asdict(self)


def physics_payload(terrain: str, config: PenetrationConfig | None = None) -> dict:
    """What names the physics of an episode on `terrain`: its spec's content hash, the env
    config (default: this excavrl's) and MuJoCo's version. Results of different payloads are
    never mixed (check-sim, collected datasets, the pipeline)."""
    import mujoco

    config = PenetrationConfig(terrain=terrain) if config is None else config
    return {"spec": get_terrain(terrain).content_hash(), "env": config.to_dict(), "mujoco": mujoco.__version__}


def physics_key(terrain: str, config: PenetrationConfig | None = None) -> str:
    """A short hash of `physics_payload`: recorded with every episode and check-sim row."""
    payload = json.dumps(physics_payload(terrain, config), sort_keys=True)
    return short_hash(payload)
