"""One open round from two: a partial reset's new rounds and the others' open ones.

An environment wrapper must restart a subset (TorchRL's partial ``_reset``: the environments
that ended, or that a transform truncated) while the others wait, their current round begun,
for their actions. ``BatchedRound.begin(x, only=mask)`` begins a round for ``mask`` alone
(the others untouched); :func:`merge` then takes the new round's rows for ``mask`` and keeps
the open round's for the others.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import torch

from cosim.link.batched import Phase
from cosim.runtime.batched import Pending

__all__ = ["merge"]


def _rows(mask: np.ndarray, new, old):
    """``new`` where ``mask`` along the first axis, else ``old`` (tensors or arrays)."""
    if isinstance(new, torch.Tensor):
        m = torch.from_numpy(mask).reshape(-1, *([1] * (new.dim() - 1)))
        return torch.where(m, new, old)
    new = np.asarray(new)
    if new.ndim == 0 or new.shape[0] != mask.shape[0]:
        return new  # a constant of the phase (its timed bits)
    return np.where(mask.reshape(-1, *([1] * (new.ndim - 1))), new, np.asarray(old))


def _merge_phase(mask: np.ndarray, new: Phase | None, old: Phase | None) -> Phase | None:
    if new is None or old is None:
        return new
    values = {}
    for f in dataclasses.fields(Phase):
        a, b = getattr(new, f.name), getattr(old, f.name)
        values[f.name] = a if a is None or b is None else _rows(mask, a, b)
    return Phase(**values)


def merge(old: Pending, new: Pending, mask: torch.Tensor) -> Pending:
    """One open round: ``new``'s rows for the environments of ``mask``, ``old``'s for the
    others."""
    m = mask.numpy()
    values = {}
    for f in dataclasses.fields(Pending):
        a, b = getattr(new, f.name), getattr(old, f.name)
        if f.name in ("ul", "dl"):
            values[f.name] = _merge_phase(m, a, b)
        else:
            values[f.name] = a if a is None or b is None else _rows(m, a, b)
    return Pending(**values)
