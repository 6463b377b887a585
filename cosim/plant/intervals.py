"""How a control interval is cut into the plant's equal sub-steps: one interval for every
environment (the fixed-interval training and evaluation, the co-simulation of one episode) or
one per environment (the batched control round with the radio, where each environment's
interval emerges from its own links).

An interval ``dt`` is integrated in ``ceil(dt / substep_s)`` equal sub-steps of ``dt / n``.
Per-environment intervals give each environment exactly the sub-steps (count, length) it
would get alone with its own float interval: the same IEEE operations on float64 values, so a
batch of environments with different intervals equals the separate runs bit for bit
(``tests/test_batched_world.py``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

__all__ = ["Substeps", "substeps"]


@dataclass(frozen=True)
class Substeps:
    """The sub-steps of one plant step. ``dt``, ``h``, ``count``: Python numbers for one
    interval, ``(E,)`` float64 / int64 tensors for one per environment; ``n``: the loop's
    length (the largest count)."""

    dt: float | torch.Tensor
    h: float | torch.Tensor
    count: int | torch.Tensor
    n: int

    @property
    def per_env(self) -> bool:
        return isinstance(self.h, torch.Tensor)

    def on(self, i: int) -> torch.Tensor | None:
        """``(E,)`` bool: the environments that have a sub-step ``i`` (None: all do)."""
        return self.count > i if self.per_env else None

    def time_h(self) -> float | torch.Tensor:
        """``h`` for float64 time arithmetic against ``(E, N)`` tensors."""
        return self.h[:, None] if self.per_env else self.h

    def state_h(self, dtype: torch.dtype) -> float | torch.Tensor:
        """``h`` for the state update against ``(E, N, 2)`` tensors of ``dtype``: as a Python
        float torch rounds it to ``dtype`` inside each op; per environment the same rounding,
        done once."""
        return self.h.to(dtype)[:, None, None] if self.per_env else self.h


def substeps(dt_s: Any, substep_s: float, n_envs: int, device: Any = "cpu") -> Substeps:
    """The sub-steps of an interval ``dt_s`` (a number, or ``(n_envs,)`` numbers); a
    ValueError for a non-positive or non-finite interval."""
    if np.ndim(dt_s) == 0 and not isinstance(dt_s, bool):  # a number (or a 0-d array)
        dt = float(dt_s)
        if not (dt > 0 and math.isfinite(dt)):
            raise ValueError(f"dt_s must be a positive finite number, got {dt_s!r}")
        n = max(1, math.ceil(dt / substep_s - 1e-9))
        return Substeps(dt, dt / n, n, n)
    dt = torch.as_tensor(dt_s, dtype=torch.float64, device=device).reshape(-1)
    if dt.shape != (n_envs,):
        raise ValueError(f"dt_s must be a number or hold one interval per environment "
                         f"({n_envs}), got shape {tuple(dt.shape)}")
    if not bool(((dt > 0) & torch.isfinite(dt)).all()):
        raise ValueError("dt_s must hold positive finite intervals")
    count = torch.ceil(dt / substep_s - 1e-9).clamp(min=1.0)
    return Substeps(dt, dt / count, count.to(torch.int64), int(count.max()))
