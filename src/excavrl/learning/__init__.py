"""Learning from episodes: context encoders, IQL, behavioural cloning, online fine-tuning.

Data flow: `list[Episode]` -> `train_encoders` (two LSTM VAEs, then frozen) ->
`train_iql` / `train_bc` on s = (c_t, z_t, z_demo) -> checkpoints -> `load_policy`
(a policy the environment runs) -> `finetune` (online IQL with an env-rollout callable).
"""

from .bc import BCAgent, BCConfig
from .checkpoint import CheckpointError
from .encoders import ContextEncoders, EncoderConfig, TrajectoryEncoderState
from .iql import IQLAgent, IQLConfig
from .normalization import Normalizer
from .train import (
    FinetuneConfig,
    FinetuneResult,
    Policy,
    TrainingDiverged,
    finetune,
    load_agent,
    load_encoders,
    load_policy,
    train_bc,
    train_encoders,
    train_iql,
    z_demo_for,
)

__all__ = [
    "BCAgent", "BCConfig", "CheckpointError", "ContextEncoders", "EncoderConfig", "FinetuneConfig", "FinetuneResult",
    "IQLAgent", "IQLConfig", "Normalizer", "Policy", "TrainingDiverged", "TrajectoryEncoderState", "finetune",
    "load_agent", "load_encoders", "load_policy", "train_bc", "train_encoders", "train_iql", "z_demo_for",
]
