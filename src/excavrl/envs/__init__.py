"""The Gymnasium environment `excavrl/Penetration-v0`."""

from .config import PenetrationConfig
from .penetration import PenetrationEnv

__all__ = ["PenetrationConfig", "PenetrationEnv"]
