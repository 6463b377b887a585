"""Access to the band in one phase (all uplinks of a round, or all downlinks).

- ``orthogonal`` (the paper): each UAV-helper pair has its own band of ``radio.bandwidth_hz``;
  every transfer starts at the phase start.
- ``fdma``: the total band ``radio.bandwidth_hz`` is split equally among the phase's transfers
  (landed UAVs have none, so take no share); every transfer starts at the phase start, on its
  share B / n. Power: the BS has one amplifier, so on the downlink its P_T
  (``radio.downlink.power_dbm``) is the total, split equally over the n shares (P_T / n each:
  the power spectral density stays P_T / B, so the SNR on a share is the SNR the whole band
  would have at full power, and the rate of each falls as 1 / n); on the uplink each UAV has
  its own amplifier and sends its full P_T on its share.
- ``tdma``: one band of ``radio.bandwidth_hz``; the phase's transfers are served one after
  another in the order of ``radio.schedule``: ``round_robin`` (by UAV index, starting at UAV
  k mod N in round k, the next one up with a transfer) or ``shortest_first`` (by airtime on the
  band; ties by UAV index). Each transfer uses the full band and the full P_T of its direction
  while it is on air. With packets (cosim.link.packets) a transfer keeps the band from its turn
  until its last packet is through or its cap, its retransmissions included; shortest first
  orders by the airtime without erasures (the scheduler cannot know them).

The delay cap counts from the phase start for every transfer. A transfer that cannot end by it
is sent and cut at the cap (its airtime up to there spent), as on orthogonal bands; in tdma the
band is then busy until the cap, so the transfers after it in the order are never started
(airtime 0, aborted at the cap, no start time).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ["ACCESS_MODES", "SCHEDULES", "Access", "Slot"]

ACCESS_MODES = ("orthogonal", "fdma", "tdma")
SCHEDULES = ("round_robin", "shortest_first")


@dataclass(frozen=True)
class Slot:
    """When a transfer is on air, relative to the phase start."""

    start_s: float | None  # None: never started (tdma, after the band was held to the cap)
    airtime_s: float
    delivered: bool  # delivered at start_s + airtime_s, else aborted at the cap


@dataclass(frozen=True)
class Access:
    """How a phase's transfers share the spectrum; ``bandwidth_hz`` is ``radio.bandwidth_hz``
    (None: each channel's own band, orthogonal access only)."""

    mode: str = "orthogonal"
    schedule: str = "round_robin"
    bandwidth_hz: float | None = None

    def __post_init__(self):
        if self.mode not in ACCESS_MODES:
            raise ValueError(f"access must be one of {ACCESS_MODES} (got {self.mode!r})")
        if self.schedule not in SCHEDULES:
            raise ValueError(f"schedule must be one of {SCHEDULES} (got {self.schedule!r})")
        if self.mode != "orthogonal" and not (self.bandwidth_hz and self.bandwidth_hz > 0):
            raise ValueError(f"access {self.mode!r} needs the total bandwidth_hz > 0")

    @classmethod
    def of(cls, radio) -> Access:
        """The access of a scenario's ``radio`` section."""
        return cls(radio.access, radio.schedule, float(radio.bandwidth_hz))

    def share_hz(self, n_transfers: int) -> float | None:
        """The band each of a phase's ``n_transfers`` transfers uses (None: orthogonal, the
        channel's own per-pair band)."""
        if self.mode == "fdma":
            return self.bandwidth_hz / max(n_transfers, 1)
        if self.mode == "tdma":
            return self.bandwidth_hz
        return None

    def power_dbm(self, direction: str, power_dbm: float, n_transfers: int) -> float:
        """The transmit power of each of a phase's ``n_transfers`` transfers in ``direction``
        (``"ul"``, ``"dl"``) when the direction's P_T is ``power_dbm``: fdma downlink, the
        BS's P_T split equally over the shares (P_T - 10 log10 n dBm); else P_T."""
        if self.mode == "fdma" and direction == "dl" and n_transfers > 1:
            return float(power_dbm) - 10.0 * math.log10(n_transfers)
        return float(power_dbm)

    def order(self, uavs: list[int], taus: list[float], round_index: int,
              n_uavs: int) -> list[int]:
        """Indices into ``uavs`` in the order the tdma schedule serves them."""
        idx = range(len(uavs))
        if self.schedule == "shortest_first":
            return sorted(idx, key=lambda i: (taus[i], uavs[i]))
        n = max(n_uavs, max(uavs, default=-1) + 1, 1)
        first = round_index % n
        return sorted(idx, key=lambda i: ((uavs[i] - first) % n, uavs[i]))

    def slots(self, uavs: list[int], taus, caps, round_index: int = 0,
              n_uavs: int = 0, order_taus=None) -> list[Slot]:
        """One :class:`Slot` per transfer (in the given order) from the airtime it needs on
        its share (``taus``) and its cap: delivered at ``start + tau`` when that is within
        the cap, else aborted at the cap. ``order_taus``: the airtimes shortest first orders
        by (default ``taus``)."""
        taus = [float(t) for t in np.atleast_1d(taus)]
        order_taus = taus if order_taus is None else [float(t) for t in order_taus]
        caps = [float(c) for c in caps]
        if self.mode != "tdma":
            return [Slot(0.0, t, True) if t <= c else Slot(0.0, c, False)
                    for t, c in zip(taus, caps, strict=True)]
        out: list[Slot | None] = [None] * len(uavs)
        busy = 0.0  # offset at which the band is free again
        for i in self.order(uavs, order_taus, round_index, n_uavs):
            if busy >= caps[i]:
                out[i] = Slot(None, 0.0, False)
                continue
            if busy + taus[i] <= caps[i]:
                out[i] = Slot(busy, taus[i], True)
                busy += taus[i]
            else:
                out[i] = Slot(busy, caps[i] - busy, False)
                busy = caps[i]
        return out  # type: ignore[return-value]
