"""Packets on a link: segmentation, a block-error waterfall, and erasure draws.

Block-error model: a packet sent at SNR x (dB) is erased with probability

    BLER(x) = 1 / (1 + exp(s * (x - x0)))

a logistic waterfall with its 50 % point at the threshold x0 (dB) and slope s (1/dB): it falls
from 90 % to 10 % over 2 ln 9 / s dB, and its 10 % point lies at x0 + ln 9 / s.

Erasures are independent from packet to packet and from try to try; a packet is resent until it
gets through, so its number of tries is geometric with success probability 1 - BLER.
"""

from __future__ import annotations

import math

import numpy as np

from .pathloss import _out

__all__ = ["LN9", "block_error_rate", "required_snr_db", "threshold_for_target_db",
           "segment_bits", "packet_tries", "tries_on_air"]

LN9 = math.log(9.0)  # the 10 % point lies ln 9 / s above the threshold


def block_error_rate(snr_db, threshold_db, slope_per_db):
    """BLER(x) = 1 / (1 + exp(s (x - x0))), evaluated without overflow (exactly 0 or 1 far out
    on the curve; 1 at x = -inf, 0 at x = +inf)."""
    s = np.asarray(slope_per_db, dtype=float)
    if np.any(s <= 0):
        raise ValueError(f"slope_per_db must be > 0 (got {slope_per_db})")
    with np.errstate(invalid="ignore", over="ignore"):
        z = s * (np.asarray(snr_db, dtype=float) - np.asarray(threshold_db, dtype=float))
        e = np.exp(-np.abs(z))
        return _out(np.where(z >= 0, e / (1.0 + e), 1.0 / (1.0 + e)))


def required_snr_db(spectral_efficiency):
    """The SNR (dB) at which the Shannon rate reaches ``spectral_efficiency`` bit/s/Hz:
    10 log10(2^eta - 1)."""
    eta = np.asarray(spectral_efficiency, dtype=float)
    with np.errstate(divide="ignore"):
        return _out(10.0 * np.log10(np.expm1(eta * math.log(2.0))))


def threshold_for_target_db(snr_at_target_db, slope_per_db, target: float = 0.1):
    """The threshold x0 that puts the curve's ``target`` point (BLER = target) at
    ``snr_at_target_db``: x0 = x_target - ln((1 - target) / target) / s."""
    if not 0.0 < target < 1.0:
        raise ValueError(f"target must be in (0, 1) (got {target})")
    return _out(np.asarray(snr_at_target_db, dtype=float)
                - math.log((1.0 - target) / target) / np.asarray(slope_per_db, dtype=float))


def segment_bits(bits: int, packet_payload_bits: int, header_bits: int = 0) -> np.ndarray:
    """The on-air bits of each packet of a message of ``bits``: full packets of
    ``packet_payload_bits`` and a last one with the remainder, each plus ``header_bits``. A
    message of 0 bits is one header-only packet."""
    if packet_payload_bits <= 0 or header_bits < 0 or bits < 0:
        raise ValueError("need packet_payload_bits > 0, header_bits >= 0 and bits >= 0")
    n = max(1, -(-int(bits) // int(packet_payload_bits)))
    payload = np.full(n, int(packet_payload_bits), dtype=np.int64)
    payload[-1] = int(bits) - (n - 1) * int(packet_payload_bits)
    return payload + int(header_bits)


def packet_tries(rng: np.random.Generator, bler: float, n: int) -> np.ndarray:
    """Tries each of ``n`` packets needs to get through when each try is erased with
    probability ``bler``: geometric on {1, 2, ...}, by inversion of exactly ``n`` uniform draws
    whatever ``bler`` is (so later draws never depend on it); inf where ``bler`` = 1."""
    u = rng.random(n)
    q = float(bler)
    if not 0.0 <= q <= 1.0:
        raise ValueError(f"bler must be in [0, 1] (got {bler})")
    if q == 0.0:
        return np.ones(n)
    if q == 1.0:
        return np.full(n, np.inf)
    # P(tries > k) = P(1 - u < q^k) = q^k
    return np.maximum(1.0, np.ceil(np.log1p(-u) / math.log(q)))


def tries_on_air(packet_bits: np.ndarray, tries: np.ndarray, rate_bps: float,
                 airtime_s: float) -> tuple[int, int]:
    """(tries that went on air, packets that went on air) when the packets are sent one after
    another, each try right after the last (ideal feedback), and the link stops after
    ``airtime_s``: a try counts once it has started (a try cut by the end counts)."""
    bits = np.asarray(packet_bits, dtype=float)
    tries = np.asarray(tries, dtype=float)
    if airtime_s <= 0.0:
        return 0, 0
    if not rate_bps > 0.0:  # no rate: the first try is on air until the end
        return 1, 1
    sent = airtime_s * rate_bps  # bits on air
    ends = np.cumsum(bits * tries)  # where each packet's last try ends
    k = int(np.searchsorted(ends, sent, side="left"))  # the packet on air at the end
    if k >= len(bits):  # all of them got through
        return int(tries.sum()), len(bits)
    before = ends[k - 1] if k else 0.0
    n_k = max(0, math.ceil((sent - before) / bits[k] - 1e-9))
    return int(tries[:k].sum()) + n_k, k + (n_k > 0)
