"""How many /link records per second TraceWriter writes (and read_trace reads back).

    python benchmarks/bench_trace.py [--n 50000] [--compression auto|zstd|lz4|none]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

from cosim.trace.reader import read_trace
from cosim.trace.writer import TraceWriter


def make_record(k: int) -> dict:
    t = 0.5 * (k // 8)
    return {
        "round": k // 8, "direction": "ul" if k % 8 < 4 else "dl", "uav": k % 4,
        "t_send_s": t, "t_deliver_s": t + 0.38, "airtime_s": 0.38, "payload_bits": 2016,
        "header_bits": 256, "timed_bits": 2272, "rate_bps": 5305.2 + k % 7,
        "pathloss_db": 104.1, "snr_db": 3.25, "los": True, "tx_power_dbm": 40.0,
        "max_delay_s": 1.0, "delivered": True, "age_s": 0.38, "wall_transport_s": 1.2e-4,
        "switch_s": t + 0.76, "t_start_s": t, "bandwidth_hz": 5e6, "packets": 1,
        "retransmissions": 0,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--n", type=int, default=50_000)
    ap.add_argument("--compression", default="auto")
    args = ap.parse_args()
    records = [make_record(k) for k in range(args.n)]
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "bench.mcap"
        t0 = time.perf_counter()
        with TraceWriter(path, compression=args.compression) as tw:
            for rec in records:
                tw.link(rec)
        t_write = time.perf_counter() - t0
        size = path.stat().st_size
        t0 = time.perf_counter()
        n_read = len(read_trace(path, ["/link"])["/link"])
        t_read = time.perf_counter() - t0
    assert n_read == args.n
    print(f"compression={tw.compression.name.lower()} n={args.n}")
    print(f"write: {args.n / t_write:,.0f} /link records/s ({t_write * 1e6 / args.n:.1f} us each,"
          f" incl. finish)")
    print(f"read:  {args.n / t_read:,.0f} records/s")
    print(f"file:  {size / args.n:.1f} bytes/record ({size / 1e6:.2f} MB)")


if __name__ == "__main__":
    main()
