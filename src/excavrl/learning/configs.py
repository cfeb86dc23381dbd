"""Validation and JSON for the learning configs (frozen dataclasses, one comment per field)."""

from __future__ import annotations

import dataclasses
from typing import Any


def validate(cfg: Any, checks: dict[str, tuple[bool, str]]) -> None:
    """Raise ValueError naming the first field whose check fails, its value and the valid range."""
    for name, (ok, valid) in checks.items():
        if not ok:
            raise ValueError(f"{type(cfg).__name__}.{name}={getattr(cfg, name)!r} is invalid: expected {valid}.")


def to_json(cfg: Any) -> dict:
    return dataclasses.asdict(cfg)


def from_json(cls: type, d: dict) -> Any:
    """Rebuild a config from `to_json`; lists become tuples, unknown keys are an error."""
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(d) - names)
    if unknown:
        raise ValueError(f"{cls.__name__}: unknown field(s) {', '.join(unknown)}; valid: {', '.join(sorted(names))}.")
    return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in d.items()})
