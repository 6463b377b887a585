"""Per-step time of the plant (``World.step``): one environment as ``cosim run`` steps it, and a
batch as training and the batched evaluation do.

The shipped crossing scenario rebuilt for N (its circle and jitter grown with sqrt(N / 16),
antipodal destinations, a horizon no step reaches), gaussian wind, random actions; with
``--switch`` (the default) every UAV switches 0.02 s into the 0.1 s step, as the radio's
downlinks make it, and one environment carries the flight-energy meter as both engines of
``cosim run`` attach it. Inference mode and one torch thread, as ``cosim run``. Prints the
median over ``--blocks`` blocks of ``--calls`` steps of the wall time per step and of the
thread's CPU time per step (steadier on a busy machine).

    python benchmarks/bench_plant_step.py [--no-switch] [--blocks 31] [--calls 40]
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch

from cosim import scenario as S
from cosim.plant.flight_energy import FlightMeter
from cosim.plant.world import World
from cosim.scenario.overrides import apply_overrides

CONFIGS = ((1, 4), (1, 16), (1, 64), (64, 16))  # (E, N)


def world_for(n_envs: int, n_uavs: int) -> World:
    # the circle grows with N by the scenario's own crossing_reference_uavs (cosim.scenario.scale)
    base = S.load(S.builtin_path("crossing")).model_dump(mode="json", exclude={"sweep"})
    scn = S.from_dict(apply_overrides(base, {
        "world.num_uavs": n_uavs, "world.horizon_s": 4e4,
        "world.start.crossing_destination_jitter": 0.0}))
    world = World(scn.world, n_envs=n_envs)
    if n_envs == 1:
        FlightMeter(world, scn.energy)
    world.reset(torch.Generator().manual_seed(0))
    return world


def per_step_us(n_envs: int, n_uavs: int, switch: bool, blocks: int,
                calls: int) -> tuple[float, float]:
    """(wall, CPU) microseconds per step, medians over the blocks."""
    g = torch.Generator().manual_seed(1)
    with torch.inference_mode():
        world = world_for(n_envs, n_uavs)
        actions = [torch.rand(n_envs, n_uavs, 2, generator=g) * 2 - 1 for _ in range(8)]
        sw = torch.full((n_envs, n_uavs), 0.02, dtype=torch.float64) if switch else None
        for k in range(10):
            world.step(actions[k & 7], 0.1, switch_s=sw)
        wall, cpu = [], []
        for _ in range(blocks):
            t, c = time.perf_counter(), time.thread_time()
            for k in range(calls):
                world.step(actions[k & 7], 0.1, switch_s=sw)
            wall.append((time.perf_counter() - t) / calls)
            cpu.append((time.thread_time() - c) / calls)
    return 1e6 * statistics.median(wall), 1e6 * statistics.median(cpu)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--no-switch", action="store_true", help="switch_s=None (training)")
    ap.add_argument("--blocks", type=int, default=31)
    ap.add_argument("--calls", type=int, default=40)
    args = ap.parse_args()
    torch.set_num_threads(1)
    switch = not args.no_switch
    print(f"torch {torch.__version__}, 1 thread, dt 0.1 s, switch "
          f"{'0.02 s' if switch else 'none'}; per World.step, medians of {args.blocks} x "
          f"{args.calls} steps")
    print(f"{'E':>4} {'N':>4} {'wall us/step':>13} {'CPU us/step':>12}")
    for n_envs, n_uavs in CONFIGS:
        wall, cpu = per_step_us(n_envs, n_uavs, switch, args.blocks, args.calls)
        print(f"{n_envs:>4} {n_uavs:>4} {wall:>13.1f} {cpu:>12.1f}")


if __name__ == "__main__":
    main()
