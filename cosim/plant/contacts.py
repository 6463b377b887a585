"""Pair distances between a world's UAVs and their contacts (closer than ``collision_radius_m``).

One masked ``(E, N, N)`` distance tensor per sample serves the negative reward, the nearest
neighbour and the contacts: inf to oneself and to inactive (landed, or in a done environment)
UAVs, so their terms vanish without masked writes. :class:`Contacts` keeps the contact state
between samples, to count *onsets* (:mod:`cosim.plant.metrics`).
"""

from __future__ import annotations

import math

import torch

from cosim.plant.metrics import EpisodeMetrics

__all__ = ["Contacts", "pair_distances"]


def pair_distances(p: torch.Tensor) -> torch.Tensor:
    """``(..., N, N)`` distances (per axis differences: no ``(..., N, N, 2)`` tensor)."""
    x, y = p[..., 0], p[..., 1]
    dx = x[..., :, None] - x[..., None, :]
    dy = y[..., :, None] - y[..., None, :]
    return torch.sqrt(dx * dx + dy * dy)  # same arithmetic as the in-place pass below


class Contacts:
    """Contact state ``(E, N, N)`` (upper triangle: each pair once) and the scratch tensors of
    the distance passes of one world."""

    def __init__(
        self, n_envs: int, n_uavs: int, radius_m: float, dtype: torch.dtype,
        device: torch.device,
    ) -> None:
        E, N = n_envs, n_uavs
        fk = dict(dtype=dtype, device=device)
        self.radius_m = radius_m
        self.upper = torch.ones(N, N, dtype=torch.bool, device=device).triu(1)
        self._eye_inf = torch.zeros(N, N, **fk).fill_diagonal_(math.inf)
        self._buf_d = torch.empty(E, N, N, **fk)  # masked pair distances
        self.scratch = torch.empty(E, N, N, **fk)  # overwritten by every pass
        self.contact = torch.zeros(E, N, N, dtype=torch.bool, device=device)
        self.any = False

    def reset(self, idx: torch.Tensor, p: torch.Tensor, active: torch.Tensor) -> None:
        """Contacts at the start of new episodes in environments ``idx`` (positions ``p``,
        ``active`` ``(k, N)``), so that a pair starting in contact is no onset."""
        self.contact[idx] = (
            (pair_distances(p) < self.radius_m)
            & active[:, :, None]
            & active[:, None, :]
            & self.upper
        )
        self.any = bool(self.contact.any())

    def masked_distances(
        self, p: torch.Tensor, active: torch.Tensor, out: bool = False
    ) -> torch.Tensor:
        """``[e, n, m]`` pair distance with inf where m == n or m is inactive: one tensor for
        r-, the nearest neighbour and contacts (rsqrt(inf) = 0), no masked (E, N, N) writes.
        ``out``: computed in a preallocated buffer (fresh multi-MB temporaries are several
        times slower on CPU at N = 64); valid until the next call with ``out``."""
        x, y = p[..., 0], p[..., 1]
        d_m = self._buf_d if out else torch.empty_like(self._buf_d)
        tmp = self.scratch
        torch.sub(x[:, :, None], x[:, None, :], out=d_m)
        torch.sub(y[:, :, None], y[:, None, :], out=tmp)
        d_m.square_().addcmul_(tmp, tmp).sqrt_()
        inactive_inf = torch.zeros(active.shape, dtype=p.dtype, device=p.device)
        inactive_inf.masked_fill_(~active, math.inf)
        return d_m.add_(self._eye_inf).add_(inactive_inf[:, None, :])

    def sample(
        self, d_m: torch.Tensor, env_on: torch.Tensor, active: torch.Tensor,
        metrics: EpisodeMetrics,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """One metrics sample on masked distances ``d_m``: risk samples of the ``active`` UAVs
        and contact onsets of the environments that integrated (``env_on``), added to
        ``metrics``. Returns ``(nearest, at_risk, onsets per environment)``."""
        r = self.radius_m
        nearest = d_m.amin(-1)
        at_risk = active & (nearest < r)
        onset_count = torch.zeros(d_m.shape[0], dtype=torch.int64, device=d_m.device)
        # contacts exist iff some UAV is at risk; skip the (E, N, N) pass when none is/was
        if self.any or bool(at_risk.any()):
            contact = (d_m < r) & active[:, :, None] & self.upper
            onsets = contact & ~self.contact
            self.contact = torch.where(env_on[:, None, None], contact, self.contact)
            self.any = bool(self.contact.any())
            if bool(onsets.any()):
                onset_count = torch.count_nonzero(onsets, dim=(-1, -2))
                per_uav = torch.count_nonzero(onsets, dim=-1) + torch.count_nonzero(onsets, dim=-2)
                metrics.add_events(onset_count, per_uav)
        metrics.sample(active, at_risk)
        return nearest, at_risk, onset_count
