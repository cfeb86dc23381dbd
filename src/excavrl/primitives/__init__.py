"""Sweep, rotate, penetrate: their semantics and the action mapping."""

from .primitives import (
    PARAMETER_HIGH,
    PARAMETER_LOW,
    PARAMETER_NAMES,
    PARAMETER_UNITS,
    VELOCITY_LIMITS,
    PrimitiveExecutor,
    action_to_params,
    params_to_action,
)

__all__ = ["PARAMETER_HIGH", "PARAMETER_LOW", "PARAMETER_NAMES", "PARAMETER_UNITS",
           "VELOCITY_LIMITS", "PrimitiveExecutor", "action_to_params", "params_to_action"]
