"""The seed ranges: every episode's env seed is a base below plus an index, and the ranges
never overlap, so no two uses of the testbed share a bed and first contact point by accident.

    0 ..            scripted demonstrations (`collect`: base_seed + i)
    1_000_000 ..    simulated teleoperation (`collect`, `data check-extraction`, `data compare-sources`)
    2_000_000 ..    human teleoperation (`teleop`)
    3_000_000 ..    online fine-tuning episodes, 10_000 per training seed
    4_000_000 ..    the fixed-action baseline's search (`pipeline.fixed_action`)
    5_000_000 ..    evaluation trials (shared by every method: comparisons are paired)
"""

from __future__ import annotations

SEED_RANGE_WIDTH = 1_000_000  # the bases below are this far apart
SCRIPTED_SEED_BASE = 0
TELEOP_SEED_BASE = 1_000_000  # the simulated operator
HUMAN_TELEOP_SEED_BASE = 2_000_000
ONLINE_SEED_BASE = 3_000_000
ONLINE_SEEDS_PER_TRAINING_SEED = 10_000  # fine-tuning with training seed s uses ONLINE_SEED_BASE + 10_000 s + i
FIXED_ACTION_SEED_BASE = 4_000_000
EVAL_SEED_BASE = 5_000_000


def online_seed_base(training_seed: int) -> int:
    """The first env seed of the online episodes of a fine-tuning with `training_seed`."""
    return ONLINE_SEED_BASE + ONLINE_SEEDS_PER_TRAINING_SEED * training_seed

