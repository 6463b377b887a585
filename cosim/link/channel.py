"""Channel state: the rate, path loss, SNR and LoS of every UAV's link at one instant.

:class:`RadioChannel` is the scenario's UMi-AV channel (``netmodel``: TR 36.777 path loss, LoS
model, optional shadowing) between the UAVs and the base station; :class:`FixedRateChannel`
gives every UAV the same rate (tests, what-if studies). Any object with ``state(positions_m,
power_dbm) -> LinkState`` can stand in for them.

A UAV farther than the TR's aerial validity (4 km ground distance) from the BS is out of the
model's range: no formula is evaluated there. Its path loss is infinite and its rate 0, so its
transfers are aborted at their cap like any link too weak to carry them, and the run goes on
(a policy that flies away must not end the co-simulation).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

import netmodel as nm

__all__ = ["LinkState", "RadioChannel", "FixedRateChannel"]


@dataclass(frozen=True)
class LinkState:
    """Channel of every UAV at one instant, arrays of shape (N,)."""

    rate_bps: np.ndarray
    pathloss_db: np.ndarray
    snr_db: np.ndarray
    los: np.ndarray


class RadioChannel:
    """UMi-AV channel between UAVs at `altitude_m` and the base station of a scenario."""

    def __init__(self, radio, altitude_m: float, rng: np.random.Generator):
        self.radio = radio
        self.altitude_m = float(altitude_m)
        self.rng = rng
        self._bs = np.asarray(radio.bs_position_m, dtype=float)

    @property
    def deterministic(self) -> bool:
        """True when the path loss depends on the positions only (no LoS or shadowing draws)."""
        return self.radio.los_model != "probabilistic" and not self.radio.shadowing

    def _pathloss(self, positions_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        pos = np.asarray(positions_m, dtype=float)
        key = None
        if self.deterministic:  # same positions, same loss: skip the TR formulas
            key = pos.tobytes()
            cached = getattr(self, "_cache", None)
            if cached is not None and cached[0] == key:
                return cached[1], cached[2]
        d2d = np.linalg.norm(pos[..., :2] - self._bs, axis=-1)
        out = d2d > nm.AERIAL_MAX_D2D_M  # out of the model's range (module docstring)
        r = self.radio
        # the out-of-range UAVs draw as if at the edge, so every other UAV's draws stay as they
        # would be without them
        pl, los = nm.link_pathloss_db(
            r.los_model, np.minimum(d2d, nm.AERIAL_MAX_D2D_M), self.altitude_m, r.bs_height_m,
            r.carrier_ghz, shadowing=r.shadowing, rng=self.rng,
        )
        pl = np.where(out, np.inf, np.atleast_1d(pl))
        los = np.broadcast_to(np.atleast_1d(los), pl.shape) & ~out
        if key is not None:
            self._cache = (key, pl, los)
        return pl, los

    def state(self, positions_m: np.ndarray, power_dbm: float) -> LinkState:
        pl, los = self._pathloss(positions_m)
        r = self.radio
        return LinkState(
            rate_bps=np.atleast_1d(nm.rate_bps(power_dbm, pl, r.bandwidth_hz, r.noise_dbm_per_hz)),
            pathloss_db=pl,
            snr_db=np.atleast_1d(nm.snr_db(power_dbm, pl, r.bandwidth_hz, r.noise_dbm_per_hz)),
            los=los,
        )


class FixedRateChannel:
    """A channel with the same rate for every UAV, for tests and what-if studies."""

    def __init__(self, rate_bps: float):
        self.rate = float(rate_bps)

    def state(self, positions_m: np.ndarray, power_dbm: float) -> LinkState:
        n = len(positions_m)
        return LinkState(
            rate_bps=np.full(n, self.rate),
            pathloss_db=np.full(n, np.nan),
            snr_db=np.full(n, np.nan),
            los=np.ones(n, dtype=bool),
        )
