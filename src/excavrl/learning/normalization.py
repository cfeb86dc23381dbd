"""Per-channel statistics of a dataset, applied as (x - mean) / std and stored with checkpoints.

The paper "normalize[s] both the observations and actions space". What this package does:

* Observations (the 9-float context c, and the augmented policy input s = (c, z_t, z_demo))
  are standardised per channel with the mean and std of the training data. The raw
  channels span metres, m/s and newtons (forces are ~1e2 times positions); unscaled,
  the first layer would see only the forces.
* Actions are already normalised: `excavrl.primitives` maps the Table 1 ranges affinely
  onto [-1, 1]^8, which is the action normalisation the paper describes. Actions are
  therefore used as they are, and the actor's tanh mean lives in exactly that box, so
  its output is an env action with no unnormalising step. Standardising them again
  would move targets outside (-1, 1) (a channel with std 0.3 and mean 0 maps +-1 to
  +-3.3), where a tanh mean cannot reach. Their statistics are still computed and
  stored in every checkpoint (`act_norm`), for diagnostics and for layout checks.

A channel whose std is below `min_std` (constant in the data) gets std 1, so it is
centred but not blown up.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch


@dataclass(frozen=True)
class Normalizer:
    """Per-channel mean and std with channel names (all of the same length)."""

    mean: tuple[float, ...]
    std: tuple[float, ...]
    names: tuple[str, ...]

    def __post_init__(self) -> None:
        if not (len(self.mean) == len(self.std) == len(self.names)):
            raise ValueError(f"Normalizer: mean ({len(self.mean)}), std ({len(self.std)}) and names "
                             f"({len(self.names)}) must have the same length.")
        if any(not np.isfinite(s) or s <= 0 for s in self.std):
            raise ValueError(f"Normalizer: every std must be finite and > 0, got {self.std}.")

    @classmethod
    def fit(cls, data: np.ndarray, names: Sequence[str], min_std: float = 1e-6,
            unscaled: Sequence[str] = ()) -> Normalizer:
        """Statistics of `data` (N, D) over its rows; the channels named in `unscaled` keep
        mean 0 and std 1 (passed as they are)."""
        data = np.asarray(data, dtype=np.float64)
        if data.ndim != 2 or data.shape[1] != len(names) or len(data) == 0:
            raise ValueError(f"Normalizer.fit: data has shape {data.shape}, expected (N>0, {len(names)}) "
                             f"for channels {tuple(names)}.")
        unscaled = set(unscaled)
        if unknown := sorted(unscaled - set(names)):
            raise ValueError(f"Normalizer.fit: unscaled channels {unknown} are not among {tuple(names)}.")
        keep = np.array([n in unscaled for n in names], dtype=bool)
        mean = np.where(keep, 0.0, data.mean(0))
        std = data.std(0)
        std = np.where(keep | (std < min_std), 1.0, std)
        return cls(tuple(float(m) for m in mean), tuple(float(s) for s in std), tuple(names))

    @classmethod
    def identity(cls, names: Sequence[str]) -> Normalizer:
        return cls((0.0,) * len(names), (1.0,) * len(names), tuple(names))

    @property
    def dim(self) -> int:
        return len(self.names)

    def normalize(self, x: np.ndarray | torch.Tensor):
        """(x - mean) / std on the last axis; numpy in, float32 numpy out; tensor in, tensor out."""
        if isinstance(x, torch.Tensor):
            mean = torch.tensor(self.mean, dtype=x.dtype)
            std = torch.tensor(self.std, dtype=x.dtype)
            return (x - mean) / std
        return ((np.asarray(x, dtype=np.float64) - self.mean) / self.std).astype(np.float32)

    def unnormalize(self, x: np.ndarray | torch.Tensor):
        if isinstance(x, torch.Tensor):
            return x * torch.tensor(self.std, dtype=x.dtype) + torch.tensor(self.mean, dtype=x.dtype)
        return (np.asarray(x, dtype=np.float64) * self.std + self.mean).astype(np.float32)

    def to_json(self) -> dict:
        return {"names": list(self.names), "mean": list(self.mean), "std": list(self.std)}

    @classmethod
    def from_json(cls, d: dict) -> Normalizer:
        return cls(tuple(float(m) for m in d["mean"]), tuple(float(s) for s in d["std"]), tuple(d["names"]))
