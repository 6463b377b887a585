"""Forward time of the helper's message function per control round.

One control round = one forward of the actor-path ("policy") module of a HelperBank on the
embeddings of all N agents, no batch dimension, under ``torch.inference_mode()`` (execution
path). Reports the median over repeated timings, in microseconds.

Usage:  python benchmarks/bench_helper.py [--threads 1] [--repeats 200] [--ns 4 16 64 256]
"""

from __future__ import annotations

import argparse
import platform
import statistics
import time

import torch

from helper import HelperBank

METHODS = ("vanilla", "mha3", "isha3", "isha1")


def time_forward(fn, x: torch.Tensor, repeats: int, warmup: int) -> tuple[float, float]:
    """(median, interquartile range) of single-forward wall times, in microseconds."""
    with torch.inference_mode():
        for _ in range(warmup):
            fn(x)
        samples = []
        for _ in range(repeats):
            t0 = time.perf_counter_ns()
            fn(x)
            samples.append((time.perf_counter_ns() - t0) / 1e3)
    q1, _, q3 = statistics.quantiles(samples, n=4)
    return statistics.median(samples), q3 - q1


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=1, help="torch.set_num_threads")
    parser.add_argument("--repeats", type=int, default=200)
    parser.add_argument("--warmup", type=int, default=20)
    parser.add_argument("--ns", type=int, nargs="+", default=[4, 16, 64, 256])
    args = parser.parse_args()

    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    print(
        f"torch {torch.__version__}, threads={torch.get_num_threads()}, "
        f"{platform.processor() or platform.machine()}, median of {args.repeats} forwards "
        "(policy module, no batch, inference_mode), microseconds [IQR]"
    )
    header = f"{'N':>5} | " + " | ".join(f"{m:>16}" for m in METHODS)
    print(header)
    print("-" * len(header))
    for n in args.ns:
        cells = []
        for name in METHODS:
            if name.startswith("isha") and int(name[4:]) > n - 1:
                cells.append(f"{'n/a':>16}")
                continue
            bank = HelperBank(name, n)
            x = torch.randn(n, bank.embed_dim)
            med, iqr = time_forward(bank.fns["policy"], x, args.repeats, args.warmup)
            cells.append(f"{med:>9.1f} [{iqr:>4.0f}]")
        print(f"{n:>5} | " + " | ".join(cells))


if __name__ == "__main__":
    main()
