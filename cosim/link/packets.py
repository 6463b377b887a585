"""Packets, erasures and retransmission on a link (``radio.packet_bytes``; off by default).

With ``radio.packet_bytes`` = P a message of ``timed_bits`` is cut into ceil(timed_bits / 8P)
packets (the last one carries the remainder), each with ``radio.packet_header_bytes`` of header
on air. Each try of a packet is erased with probability BLER(SNR) of the transfer
(``netmodel.block_error_rate``: threshold ``radio.bler_threshold_db``, slope
``radio.bler_slope_per_db``), independently; an erased packet is sent again right away (ideal,
instantaneous feedback), so the packets go on air one after another, each try taking
packet bits / R. The message is delivered when its last packet gets through within the cap;
otherwise the link keeps trying until the cap and the transfer is aborted there. Every try on
air costs airtime, hence energy (P_T x airtime); a try cut by the cap costs its part.

``radio.bler_threshold_db: auto``: the curve whose 10 % point sits at the SNR the Shannon
formula needs for the spectral efficiency the packet is sent at, eta = R / B (x_10 =
10 log10(2^eta - 1), x0 = x_10 - ln 9 / s). The emulator sends at the Shannon rate of the
transfer's own SNR, so x_10 is that SNR and every try is erased with probability 0.1 whatever
the SNR: the 10 % block-error target link adaptation aims at (LTE/NR's CQI). A number fixes the
curve instead (a fixed code and modulation): the erasure probability then follows the SNR.

Draws: a dedicated generator, exactly one uniform per packet of every transfer (in the phase's
transfer order, by UAV index), whether or not it goes on air, so the other streams (channel,
starts, wind) do not move when packets are enabled.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

import netmodel as nm

__all__ = ["AUTO_BLER", "PacketModel", "PacketPlan", "derived_generator"]

AUTO_BLER = 0.1  # the erasure probability of every try under bler_threshold_db: auto


@dataclass(frozen=True)
class PacketPlan:
    """One message's packets: on-air bits of each, the tries each needs (drawn), its BLER."""

    bits: np.ndarray
    tries: np.ndarray
    bler: float
    rate_bps: float

    @property
    def nominal_s(self) -> float:
        """Airtime without erasures: the message plus every packet's header."""
        return _airtime(float(self.bits.sum()), self.rate_bps)

    @property
    def need_s(self) -> float:
        """Airtime until every packet is through (inf when BLER = 1 or the rate is 0)."""
        return _airtime(float(np.where(self.bits > 0, self.bits * self.tries, 0.0).sum()),
                        self.rate_bps)

    def on_air(self, airtime_s: float, delivered: bool) -> tuple[int, int]:
        """(packets, retransmissions) of a transfer that was on air ``airtime_s``."""
        if delivered:
            return len(self.bits), int(self.tries.sum()) - len(self.bits)
        tries, started = nm.tries_on_air(self.bits, self.tries, self.rate_bps, airtime_s)
        return len(self.bits), tries - started


def _airtime(bits: float, rate_bps: float) -> float:
    if bits == 0.0:
        return 0.0
    return bits / rate_bps if rate_bps > 0 else math.inf


@dataclass(frozen=True)
class PacketModel:
    """``packet_bytes`` None or 0: off (the whole-message model: one block, never erased)."""

    packet_bytes: int | None = None
    header_bytes: int = 0
    threshold_db: float | str = "auto"
    slope_per_db: float = 2.0

    def __post_init__(self):
        if self.packet_bytes is not None and self.packet_bytes < 0:
            raise ValueError(f"packet_bytes must be >= 0 (got {self.packet_bytes})")
        if self.header_bytes < 0 or not self.slope_per_db > 0:
            raise ValueError("need header_bytes >= 0 and slope_per_db > 0")
        if isinstance(self.threshold_db, str) and self.threshold_db != "auto":
            raise ValueError(f"threshold_db must be a number or 'auto' "
                             f"(got {self.threshold_db!r})")

    @classmethod
    def of(cls, radio) -> PacketModel:
        """The packet model of a scenario's ``radio`` section."""
        return cls(radio.packet_bytes, radio.packet_header_bytes, radio.bler_threshold_db,
                   radio.bler_slope_per_db)

    @property
    def enabled(self) -> bool:
        return bool(self.packet_bytes)

    def bler(self, snr_db: float) -> float:
        """Erasure probability of each try at ``snr_db`` (module docstring)."""
        if self.threshold_db == "auto":
            return AUTO_BLER
        if math.isnan(snr_db):
            raise ValueError("a fixed bler_threshold_db needs the channel's SNR (this channel "
                             "reports none)")
        return float(nm.block_error_rate(snr_db, float(self.threshold_db), self.slope_per_db))

    def plan(self, timed_bits: int, snr_db: float, rate_bps: float,
             rng: np.random.Generator) -> PacketPlan:
        """Segment a message and draw the tries of each of its packets."""
        bits = nm.segment_bits(int(timed_bits), 8 * int(self.packet_bytes),
                               8 * int(self.header_bytes))
        q = self.bler(float(snr_db))
        return PacketPlan(bits, nm.packet_tries(rng, q, len(bits)), q, float(rate_bps))


def derived_generator(rng: np.random.Generator, key: int) -> np.random.Generator:
    """A generator of its own derived from ``rng``'s seed (its SeedSequence with ``key``
    appended to the spawn key); ``rng``'s own stream is not touched."""
    ss = getattr(rng.bit_generator, "seed_seq", None)
    if not isinstance(ss, np.random.SeedSequence):
        raise ValueError("packets need a generator seeded from a SeedSequence (or a "
                         "packet_rng of their own)")
    return np.random.default_rng(np.random.SeedSequence(
        ss.entropy, spawn_key=(*ss.spawn_key, int(key)), pool_size=ss.pool_size))
