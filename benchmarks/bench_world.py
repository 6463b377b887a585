"""Throughput of the batched world: env steps per second.

One env step = all E x N UAVs advanced by 0.1 s (one sub-step) with rewards and metrics.
Reported: env steps/s (E steps per world.step call) and UAV steps/s (x N).

    python benchmarks/bench_world.py [--threads 1] [--seconds 1.0] [--wind gaussian]
"""

from __future__ import annotations

import argparse
import time

import torch

from cosim.plant.world import World
from cosim.scenario import WindConfig, WorldConfig


def bench(n_envs: int, n_uavs: int, wind: str, seconds: float, dtype: torch.dtype) -> float:
    cfg = WorldConfig(
        num_uavs=n_uavs,
        area_m=(4000.0, 4000.0) if n_uavs > 16 else (1000.0, 1000.0),
        wind=WindConfig(model=wind),
        horizon_s=1e9,  # never done during the benchmark
    )
    world = World(cfg, n_envs=n_envs, dtype=dtype)
    g = torch.Generator().manual_seed(0)
    world.reset(g)
    act = torch.rand(n_envs, n_uavs, 2, generator=g, dtype=dtype) * 2 - 1
    for _ in range(20):  # warm-up
        world.step(act, 0.1)
    calls = 0
    t0 = time.perf_counter()
    while True:
        for _ in range(20):
            world.step(act, 0.1)
        calls += 20
        elapsed = time.perf_counter() - t0
        if elapsed >= seconds:
            break
    return calls * n_envs / elapsed


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--seconds", type=float, default=1.0)
    ap.add_argument("--wind", default="gaussian", choices=["none", "gaussian", "ou"])
    ap.add_argument("--float64", action="store_true")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    dtype = torch.float64 if args.float64 else torch.float32
    print(
        f"torch {torch.__version__}, threads {torch.get_num_threads()}, wind {args.wind}, "
        f"{'float64' if args.float64 else 'float32'}, dt 0.1 s"
    )
    print(f"{'N':>4} {'E':>5} {'env steps/s':>14} {'UAV steps/s':>14} {'ms/call':>9}")
    for n_uavs in (4, 64):
        for n_envs in (1, 64, 256):
            sps = bench(n_envs, n_uavs, args.wind, args.seconds, dtype)
            ms = 1e3 * n_envs / sps
            print(f"{n_uavs:>4} {n_envs:>5} {sps:>14,.0f} {sps * n_uavs:>14,.0f} {ms:>9.3f}")


if __name__ == "__main__":
    main()
