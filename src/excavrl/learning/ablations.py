"""Ablations: a learned policy with one thing taken away, evaluated beside the full one.

Each is named in `ReproduceConfig.ablations`. Most are retrained by the pipeline's
`ablations` stage for every training seed, with the same data, updates and evaluation
seeds as the policy it ablates; one that only changes an input (`zero_z_demo`) runs the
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
    general_zero_z_demo    the general policy's own weights given z_demo = 0 (the prior's
                           mean: no terrain information): what z_demo tells the policy
"""

from __future__ import annotations

from dataclasses import dataclass, field


@dataclass(frozen=True)
class Ablation:
    name: str
    kind: str  # the policy it ablates: "iql" (one per training terrain) or "general" (all training terrains)
    encoders: bool = True  # False: trained and run on s = c
    iql: dict = field(default_factory=dict)  # IQLConfig fields that differ from the full policy's
    zero_z_demo: bool = False  # True: not retrained; the full policy evaluated with z_demo = 0

    @property
    def trains(self) -> bool:
        """Whether it has weights of its own (False: it runs the ablated policy's)."""
        return not self.zero_z_demo

    def __post_init__(self) -> None:
        if self.kind not in ("iql", "general"):
            raise ValueError(f"Ablation {self.name!r}: kind {self.kind!r} is not 'iql' or 'general'.")


ABLATIONS = {a.name: a for a in (
    Ablation("iql_no_encoders", "iql", encoders=False),
    Ablation("general_no_encoders", "general", encoders=False),
    Ablation("iql_unjammed_scale", "iql", iql={"reward_scaling": "unjammed_range"}),
    Ablation("iql_no_reward_scale", "iql", iql={"reward_scaling": "none"}),
    Ablation("general_unjammed_scale", "general", iql={"reward_scaling": "unjammed_range"}),
    Ablation("general_zero_z_demo", "general", zero_z_demo=True),
)}


def get_ablation(name: str) -> Ablation:
    try:
        return ABLATIONS[name]
    except KeyError:
        raise ValueError(f"Unknown ablation {name!r}; valid: {', '.join(ABLATIONS)}.") from None
