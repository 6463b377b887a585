"""How many UAVs one band serves: the largest N whose downlinks all fit the delay cap, per
method, from the link model alone (no simulation; exact, instant).

Each UAV sits at the crossing benchmark's centre distance from the BS (707 m, LoS, UMi-AV),
every UAV of the N flying. The DL phase carries one message per UAV of the method's size
(float32 payload, `radio.timed_bits: payload`): Vanilla (N - 1) x 63 floats, MHA_3 and ISHA_3
63, ISHA_1 21. Access as in `cosim.link.access`:

- fdma: the total band B and the BS's power split over the N transfers: each DL takes
  bits / ((B / N) log2(1 + SNR)), SNR that of the whole band at full power;
- tdma: one band at full power, the N transfers one after another: the last ends at
  N x bits / (B log2(1 + SNR)).

Both give the same N_max (the phase carries N messages at the band's rate either way). Two
noise levels: the paper's P_N = -100 dBm/Hz (74 dB above thermal: the link is power-limited,
so the band barely matters) and thermal noise with a 9 dB noise figure (-165 dBm/Hz: the link
is band-limited).

    python benchmarks/bench_band_capacity.py [--powers-dbm 28 32 ...] [--power-dbm 32]
        [--bands-hz 1e4 ...] [--cap-s 0.5] [--distance-m 707]
"""

from __future__ import annotations

import argparse

import numpy as np

from cosim.link.access import Access
from helper.method import Method
from netmodel.link import rate_bps
from netmodel.pathloss import pathloss_db

METHODS = ("vanilla", "mha3", "isha3", "isha1")


def dl_time_s(method: str, n: int, access: Access, power_dbm: float, pl_db: float,
              noise_dbm_per_hz: float) -> float:
    """Delivery time of the last DL of an N-UAV phase (seconds from the phase start)."""
    bits = 32 * Method.parse(method).message_dim(n)
    share = access.share_hz(n)
    rate = rate_bps(access.power_dbm("dl", power_dbm, n), pl_db, share, noise_dbm_per_hz)
    return bits / rate * (n if access.mode == "tdma" else 1)


def n_max(method: str, access: Access, power_dbm: float, pl_db: float, noise: float,
          cap_s: float, limit: int = 4096) -> int:
    """The largest N (2..limit) whose DL phase fits ``cap_s``; 1 when not even N = 2 fits."""
    best = 1
    for n in range(2, limit + 1):
        if dl_time_s(method, n, access, power_dbm, pl_db, noise) > cap_s:
            break
        best = n
    return best


def _row(method: str, cells: list[int]) -> str:
    return (f"| {method} | {32 * Method.parse(method).message_dim(8)} | "
            + " | ".join(f"{c}" if c < 4096 else "≥ 4096" for c in cells) + " |")


def _both(method, band_hz, power_dbm, pl, noise, cap_s) -> int:
    fd = n_max(method, Access("fdma", bandwidth_hz=band_hz), power_dbm, pl, noise, cap_s)
    td = n_max(method, Access("tdma", bandwidth_hz=band_hz), power_dbm, pl, noise, cap_s)
    assert abs(fd - td) <= 1, (method, band_hz, fd, td)  # the same phase load either way
    return fd


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--cap-s", type=float, default=0.5, help="DL delay cap (0.5)")
    ap.add_argument("--distance-m", type=float, default=707.0)
    ap.add_argument("--powers-dbm", type=float, nargs="+", default=[28, 32, 36, 40, 46])
    ap.add_argument("--power-dbm", type=float, default=32.0, help="BS power of the band table")
    ap.add_argument("--bands-hz", type=float, nargs="+", default=[1e4, 1e5, 1e6, 5e6, 4e7])
    args = ap.parse_args()
    pl = float(pathloss_db(np.array(args.distance_m), 50.0, h_bs_m=10.0, fc_ghz=2.0, los=True))
    cap = args.cap_s
    print(f"# largest N whose DL phase fits the {cap} s cap ({args.distance_m:g} m, LoS path "
          f"loss {pl:.1f} dB; fdma and tdma alike)\n")
    print("The paper's P_N = -100 dBm/Hz, total band 5 MHz (40 MHz gives the same N +- 1: "
          "power-limited), by BS power\n")
    print("| method | DL bits at N = 8 | " + " | ".join(
        f"{p:g} dBm" for p in args.powers_dbm) + " |")
    print("|---|---:|" + "---:|" * len(args.powers_dbm))
    for method in METHODS:
        cells = [_both(method, 5e6, p, pl, -100.0, cap) for p in args.powers_dbm]
        wide = [_both(method, 4e7, p, pl, -100.0, cap) for p in args.powers_dbm]
        assert all(abs(a - b) <= 1 for a, b in zip(cells, wide, strict=True)), (cells, wide)
        print(_row(method, cells))
    print(f"\nThermal noise with a 9 dB noise figure (-165 dBm/Hz), BS {args.power_dbm:g} dBm, "
          "by total band\n")
    print("| method | DL bits at N = 8 | " + " | ".join(
        f"{b / 1e6:g} MHz" for b in args.bands_hz) + " |")
    print("|---|---:|" + "---:|" * len(args.bands_hz))
    for method in METHODS:
        print(_row(method, [_both(method, b, args.power_dbm, pl, -165.0, cap)
                            for b in args.bands_hz]))


if __name__ == "__main__":
    main()
