"""Ablations: a learned policy with one thing taken away, evaluated beside the full one.

Each is named in `ReproduceConfig.ablations`. Most are retrained by the pipeline's
`ablations` stage for every training seed, with the same data, updates and evaluation
seeds as the policy it ablates; one that only changes an input (its `z_demo`) runs the
full policy's own weights. The report pairs each with the policy it ablates (Table 4).
What each one asks:

    iql_no_encoders        per-terrain IQL on s = c (the 9-dim context, no z_t, no z_demo):
                           what the two encoders add to a specialist
    general_no_encoders    the general policy on s = c: what they add when one policy
                           serves every terrain (on the held-out terrain too)
    iql_unjammed_scale     per-terrain IQL with the reward scale from the trajectories that
                           did not jam (one jammed demo sets the reference's range)
    iql_no_reward_scale    per-terrain IQL with rewards unscaled
    general_unjammed_scale the general policy with the unjammed reward scale
    iql_prior_latent_scale per-terrain IQL with z_t and z_demo on their prior's unit scale
                           instead of standardised by its one terrain's data (where z_demo's
                           spread is only the demo subsets' noise)
    general_prior_latent_scale  the general policy with the latents on the prior's scale
    general_zero_z_demo    the general policy's own weights given z_demo = 0 (the prior's
                           mean: no terrain information): how much the policy depends on
                           z_demo (zero lies off the terrains' z_demo it was trained on)
    general_other_z_demo   its own weights given another training terrain's z_demo
                           (`z_demo_donor`): whether it acts on the terrain z_demo names,
                           with an input it was trained on
"""

from __future__ import annotations

from dataclasses import dataclass, field


@dataclass(frozen=True)
class Ablation:
    name: str
    kind: str  # the policy it ablates: "iql" (one per training terrain) or "general" (all training terrains)
    encoders: bool = True  # False: trained and run on s = c
    iql: dict = field(default_factory=dict)  # IQLConfig fields that differ from the full policy's
    # The z_demo it runs with: "own" (its terrain's; retrained), or, not retrained, the full
    # policy evaluated with "zero" or with the z_demo of "other_terrain" (`z_demo_donor`).
    z_demo: str = "own"

    @property
    def trains(self) -> bool:
        """Whether it has weights of its own (False: it runs the ablated policy's)."""
        return self.z_demo == "own"

    def __post_init__(self) -> None:
        if self.kind not in ("iql", "general"):
            raise ValueError(f"Ablation {self.name!r}: kind {self.kind!r} is not 'iql' or 'general'.")
        if self.z_demo not in ("own", "zero", "other_terrain"):
            raise ValueError(f"Ablation {self.name!r}: z_demo {self.z_demo!r} is not 'own', 'zero' or 'other_terrain'.")


ABLATIONS = {a.name: a for a in (
    Ablation("iql_no_encoders", "iql", encoders=False),
    Ablation("general_no_encoders", "general", encoders=False),
    Ablation("iql_unjammed_scale", "iql", iql={"reward_scaling": "unjammed_range"}),
    Ablation("iql_no_reward_scale", "iql", iql={"reward_scaling": "none"}),
    Ablation("general_unjammed_scale", "general", iql={"reward_scaling": "unjammed_range"}),
    Ablation("iql_prior_latent_scale", "iql", iql={"latent_scaling": "prior"}),
    Ablation("general_prior_latent_scale", "general", iql={"latent_scaling": "prior"}),
    Ablation("general_zero_z_demo", "general", z_demo="zero"),
    Ablation("general_other_z_demo", "general", z_demo="other_terrain"),
)}


def z_demo_donor(terrain: str, training_terrains: tuple[str, ...]) -> str:
    """The terrain whose z_demo `general_other_z_demo` gives on `terrain`: the next training
    terrain in the config's order (the last gets the first's); a held-out terrain gets the
    first training terrain's (`ReproduceConfig` asks for two or more)."""
    if terrain not in training_terrains:
        return training_terrains[0]
    return training_terrains[(training_terrains.index(terrain) + 1) % len(training_terrains)]


def get_ablation(name: str) -> Ablation:
    try:
        return ABLATIONS[name]
    except KeyError:
        raise ValueError(f"Unknown ablation {name!r}; valid: {', '.join(ABLATIONS)}.") from None
