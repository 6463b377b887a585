"""The SimPy link emulator: times every transfer from its bits and the link rate.

One phase (all uplinks of a round, or all downlinks) runs its transfers in parallel, one per
UAV-helper pair on orthogonal bands (the paper). A transfer of `timed_bits` at rate R takes
tau = timed_bits / R of airtime; if tau <= max_delay_s it is delivered at t_send + tau,
otherwise it is aborted at t_send + max_delay_s and the receiver keeps the copy it holds. The
phase ends when every transfer is delivered or aborted. The emulator knows nothing of zenoh: a
delivery callback lets the orchestrator forward the real bytes at the simulated delivery time.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import simpy

import netmodel as nm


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
        r = self.radio
        pl, los = nm.link_pathloss_db(
            r.los_model, d2d, self.altitude_m, r.bs_height_m, r.carrier_ghz,
            shadowing=r.shadowing, rng=self.rng,
        )
        pl = np.atleast_1d(pl)
        los = np.broadcast_to(np.atleast_1d(los), pl.shape).copy()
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


@dataclass
class Transfer:
    """One message on one link. `payload` travels with it so delivery can forward it."""

    direction: str  # "ul" or "dl"
    uav: int
    round: int
    payload_bits: int
    header_bits: int
    timed_bits: int
    rate_bps: float
    pathloss_db: float
    snr_db: float
    los: bool
    tx_power_dbm: float
    max_delay_s: float
    payload: bytes = b""
    t_send_s: float = 0.0
    t_deliver_s: float | None = None
    airtime_s: float = 0.0
    delivered: bool = False
    wall_transport_s: float | None = None
    age_s: float | None = None
    switch_s: float | None = None  # dl: when the UAV's new action takes effect, after t_k

    def record(self) -> dict:
        """The /link trace record (JSON-ready)."""
        return {
            "round": self.round,
            "direction": self.direction,
            "uav": self.uav,
            "t_send_s": self.t_send_s,
            "t_deliver_s": self.t_deliver_s,
            "airtime_s": self.airtime_s,
            "payload_bits": self.payload_bits,
            "header_bits": self.header_bits,
            "timed_bits": self.timed_bits,
            "rate_bps": self.rate_bps,
            "pathloss_db": _finite_or_none(self.pathloss_db),
            "snr_db": _finite_or_none(self.snr_db),
            "los": bool(self.los),
            "tx_power_dbm": self.tx_power_dbm,
            "max_delay_s": self.max_delay_s,
            "delivered": self.delivered,
            "age_s": self.age_s,
            "wall_transport_s": self.wall_transport_s,
            "switch_s": self.switch_s,
        }

    @property
    def energy_j(self) -> float:
        """P_T times the airtime spent (an aborted transfer spends it up to the cap)."""
        return float(nm.airtime_energy_j(self.tx_power_dbm, self.airtime_s))


def _finite_or_none(x: float) -> float | None:
    return float(x) if np.isfinite(x) else None


@dataclass
class PhaseResult:
    t_start_s: float
    t_end_s: float
    transfers: list[Transfer] = field(default_factory=list)

    @property
    def duration_s(self) -> float:
        return self.t_end_s - self.t_start_s


def make_transfers(
    direction: str,
    round_index: int,
    link: LinkState,
    payload_bits: np.ndarray | list[int],
    header_bits: np.ndarray | list[int],
    tx_power_dbm: float,
    max_delay_s: float,
    timed: str = "payload+header",
    uavs: list[int] | None = None,
    payloads: list[bytes] | None = None,
) -> list[Transfer]:
    """One Transfer per UAV (or per listed UAV) with the channel of `link`."""
    uavs = list(range(len(link.rate_bps))) if uavs is None else list(uavs)
    out = []
    for i, n in enumerate(uavs):
        pb, hb = int(payload_bits[i]), int(header_bits[i])
        out.append(
            Transfer(
                direction=direction, uav=n, round=round_index, payload_bits=pb, header_bits=hb,
                timed_bits=pb + hb if timed == "payload+header" else pb,
                rate_bps=float(link.rate_bps[n]), pathloss_db=float(link.pathloss_db[n]),
                snr_db=float(link.snr_db[n]), los=bool(link.los[n]),
                tx_power_dbm=float(tx_power_dbm), max_delay_s=float(max_delay_s),
                payload=payloads[i] if payloads is not None else b"",
            )
        )
    return out


class LinkEmulator:
    """Runs phases of parallel transfers on a SimPy clock that only moves forward."""

    def __init__(self, env: simpy.Environment | None = None):
        self.env = env or simpy.Environment()

    @property
    def now(self) -> float:
        return float(self.env.now)

    def run_phase(
        self,
        transfers: list[Transfer],
        on_deliver: Callable[[Transfer], None] | None = None,
    ) -> PhaseResult:
        """Start every transfer now, advance the clock until all are delivered or aborted.

        Each transfer is one SimPy timeout of its airtime (tau = timed_bits / rate when
        tau <= max_delay_s, else the cap); ``on_deliver`` runs at the simulated delivery time,
        in time order (ties in list order). The phase ends with the last of them.
        """
        start = self.now
        if not transfers:
            return PhaseResult(start, start, transfers)
        taus = np.atleast_1d(nm.transfer_time_s(
            [t.timed_bits for t in transfers], [t.rate_bps for t in transfers]))
        env = self.env
        events = []
        for t, tau in zip(transfers, taus.tolist(), strict=True):
            t.t_send_s = start
            # The transfer ends at the earlier of its delivery and the cap (env.any_of in effect).
            t.delivered = tau <= t.max_delay_s
            t.airtime_s = tau if t.delivered else t.max_delay_s
            ev = env.timeout(t.airtime_s, t)
            ev.callbacks.append(self._end_of_transfer(on_deliver))
            events.append(ev)
        env.run(until=env.all_of(events))
        return PhaseResult(start, self.now, transfers)

    def _end_of_transfer(self, on_deliver):
        def done(ev) -> None:
            t = ev.value
            if t.delivered:
                t.t_deliver_s = self.now
                if on_deliver is not None:
                    on_deliver(t)
        return done

    def advance_to(self, t_s: float) -> None:
        """Move the clock to t_s (the end of the control interval)."""
        if t_s > self.now:
            self.env.run(until=t_s)


class HeldCopies:
    """What a receiver holds per sender: the latest delivered payload and when it was made."""

    def __init__(self, n: int):
        self.payload: list[bytes | None] = [None] * n
        self.generated_at_s = np.full(n, np.nan)
        self.received_at_s = np.full(n, np.nan)

    def deliver(self, sender: int, payload: bytes, generated_at_s: float, at_s: float) -> None:
        self.payload[sender] = payload
        self.generated_at_s[sender] = generated_at_s
        self.received_at_s[sender] = at_s

    def age_s(self, at_s: float) -> np.ndarray:
        """Age of each held copy's information at `at_s` (nan where nothing was ever held)."""
        return at_s - self.generated_at_s

    def has(self, sender: int) -> bool:
        return self.payload[sender] is not None
