"""How much a perfect message could be worth in a geometry, before any training.

Two hand-written controllers fly the same held-out starts of a scenario:

* **straight**: full acceleration towards the own destination (what a UAV does that knows
  nothing of the others);
* **full knowledge**: steer to the destination at full speed, pushed away from every other
  flying UAV within ``--radius`` metres (weighted by how deep inside it is, with a sideways part
  that breaks head-on symmetry). It knows every UAV's position, which is what a perfect
  message could carry.

The gap between their collision risks bounds what the helper's messages can win; where it is
small (fast UAVs that cannot turn away in time), no training will show a value of
communication. Cheap: a few seconds per geometry on one core.

    python benchmarks/bench_message_ceiling.py [SCENARIO] [--set KEY=VALUE ...] [--starts 200]
"""

from __future__ import annotations

import argparse

import torch

from cosim import scenario as scn_mod
from cosim.plant.world import World


def fly(scn, knowing: bool, starts: int, radius: float, gain: float, seed: int) -> dict:
    w = World(scn.world, n_envs=starts)
    w.reset(torch.Generator().manual_seed(seed))
    vmax = scn.world.max_speed_mps
    eye = torch.eye(scn.world.num_uavs, dtype=torch.bool)
    while not bool(w.done.all()):
        p, v = w.position, w.velocity
        d = w.destination - p
        desired = vmax * d / torch.linalg.vector_norm(d, dim=-1, keepdim=True).clamp_min(1e-6)
        if knowing:
            rel = p[:, :, None, :] - p[:, None, :, :]  # (E, N, N, 2): from UAV m to UAV n
            dist = torch.linalg.vector_norm(rel, dim=-1)
            near = (dist < radius) & ~eye & ~w.arrived[:, None, :]
            depth = ((radius - dist) / radius).masked_fill(~near, 0.0)
            push = (rel / dist.clamp_min(1e-3)[..., None] * depth[..., None]).sum(2)
            side = torch.stack((-push[..., 1], push[..., 0]), dim=-1)
            desired = desired + gain * vmax * (push + 0.5 * side)
        # a velocity controller; World clips the action's norm to 1 (full acceleration)
        w.step((desired - v) / 5.0, 0.1)
    s = w.summary()
    return {k: float(s[k]) for k in ("collision_risk", "arrived_fraction", "travel_time_mean_s")}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scenario", nargs="?", default="scenarios/crossing.yaml")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--starts", type=int, default=200, help="held-out starts (200)")
    ap.add_argument("--radius", type=float, default=40.0, help="repulsion radius, m (40)")
    ap.add_argument("--gain", type=float, default=1.5, help="repulsion gain (1.5)")
    ap.add_argument("--seed", type=int, default=5)
    args = ap.parse_args()
    torch.set_num_threads(1)
    scn = scn_mod.load(args.scenario, args.set)
    print(f"{args.scenario} {' '.join(args.set)}: {args.starts} starts, N = "
          f"{scn.world.num_uavs}, {scn.world.max_speed_mps} m/s")
    print(f"{'controller':16} {'collision risk':>15} {'arrived':>8} {'travel time (s)':>16}")
    for name, knowing in (("straight", False), ("full knowledge", True)):
        r = fly(scn, knowing, args.starts, args.radius, args.gain, args.seed)
        print(f"{name:16} {r['collision_risk']:15.4f} {r['arrived_fraction']:8.3f} "
              f"{r['travel_time_mean_s']:16.2f}")


if __name__ == "__main__":
    main()
