"""The batched control round against the co-simulation: speed, and agreement on random channels.

1. Speed, in one run: the same K episodes of a scenario flown by ``cosim run --transport
   direct`` (the nodes over the direct bus, the SimPy emulator), by the batched round in the
   nodes' arithmetic (``--engine batched``) and by the batched round as training and
   ``cosim evaluate --channel emulated`` run it (the networks as one batch); episodes per
   second and the ratios.
2. Agreement on a random channel (shadowing, each engine drawing from its own generator): K
   co-simulated and K batched episodes, the means of the interval, the stale fractions, the
   collision risk and the travel time with their 95 % intervals, and a two-sample KS distance
   on the per-round intervals against its 1 % critical value.

    python benchmarks/bench_batched_round.py [--episodes 30] [--stat-episodes 200]
        [--scenario scenarios/crossing.yaml] [--method isha3] [--power 32]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np
import pandas as pd
import torch

from cosim import scenario as scn_mod
from cosim.jobs.run import RuntimeOptions, load_policy, run_scenario
from cosim.runtime.batched import BatchedRound
from cosim.runtime.options import episode_seed

ROOT = Path(__file__).resolve().parents[1]


def _fast(scn, policy, k: int) -> None:
    rnd = BatchedRound(scn, policy, k, channel_rng=np.random.default_rng(0))
    rnd.reset([torch.Generator().manual_seed(episode_seed(scn.seed, e)) for e in range(k)])
    while not bool(rnd.done.all()):
        rnd.step()


def speed(args) -> None:
    scn = scn_mod.load(args.scenario, [f"method={args.method}", "sweep={}",
                                       f"radio.downlink.power_dbm={args.power}"])
    policy, _ = load_policy(scn, None)
    k = args.episodes
    out = Path(tempfile.mkdtemp(prefix="bench-batched-"))
    timings = {}
    t = time.perf_counter()
    run_scenario(scn, out / "direct", episodes=k, trace=False, progress=False,
                 options=RuntimeOptions(transport="direct"))
    timings["co-simulation, --transport direct"] = time.perf_counter() - t
    t = time.perf_counter()
    run_scenario(scn, out / "batched", episodes=k, trace=False, progress=False,
                 engine="batched")
    timings["--engine batched (the nodes' arithmetic)"] = time.perf_counter() - t
    t = time.perf_counter()
    with torch.no_grad():
        _fast(scn, policy, k)
    timings["batched round, networks as one batch"] = time.perf_counter() - t
    a = pd.read_csv(out / "direct" / "episodes.csv")
    b = pd.read_csv(out / "batched" / "episodes.csv")
    same = all(a[c].equals(b[c]) for c in a.columns
               if c not in ("wall_s", "transport", "drops", "node_drops"))
    base = timings["co-simulation, --transport direct"]
    print(f"{scn.name}, {args.method}, N = {scn.world.num_uavs}, DL {args.power:g} dBm, "
          f"{k} episodes, torch threads {torch.get_num_threads()}; episodes.csv of the direct "
          f"and the batched engine equal: {same}")
    print(f"{'engine':45} {'wall (s)':>9} {'episodes/s':>11} {'x direct':>9}")
    for name, s in timings.items():
        print(f"{name:45} {s:9.2f} {k / s:11.1f} {base / s:9.2f}")


def _ks(a: np.ndarray, b: np.ndarray) -> float:
    grid = np.sort(np.concatenate((a, b)))
    fa = np.searchsorted(np.sort(a), grid, side="right") / len(a)
    fb = np.searchsorted(np.sort(b), grid, side="right") / len(b)
    return float(np.abs(fa - fb).max())


def agreement(args) -> None:
    scn = scn_mod.load(ROOT / "scenarios" / "crossing.yaml", [
        "radio.shadowing=true", "world.num_uavs=4", "radio.downlink.power_dbm=32", "sweep={}",
        "method=isha3"])
    out = Path(tempfile.mkdtemp(prefix="bench-batched-stat-"))
    k = args.stat_episodes  # the shipped crossing ISHA_3, flying N = 4
    run_scenario(scn, out / "d", episodes=k, trace=False,
                 options=RuntimeOptions(transport="direct"), progress=False)
    run_scenario(scn, out / "b", episodes=k, trace=False, progress=False, engine="batched")
    a, b = (pd.read_csv(out / x / "episodes.csv") for x in ("d", "b"))
    print(f"\nrandom channel (crossing at N = 4, shadowing on, DL 32 dBm, the shipped ISHA_3): "
          f"{k} episodes per engine")
    print(f"{'quantity':22} {'co-simulation':>24} {'batched':>24} {'overlap':>8}")
    for col in ("mean_interval_s", "stale_ul_fraction", "stale_dl_fraction", "collision_risk",
                "travel_time_mean_s"):
        cells, ivs = [], []
        for d in (a, b):
            m, h = d[col].mean(), 1.96 * d[col].std(ddof=1) / np.sqrt(k)
            cells.append(f"{m:.4f} [{m - h:.4f}, {m + h:.4f}]")
            ivs.append((m - h, m + h))
        overlap = ivs[0][0] <= ivs[1][1] and ivs[1][0] <= ivs[0][1]
        print(f"{col:22} {cells[0]:>24} {cells[1]:>24} {str(overlap):>8}")

    def intervals(folder):
        ms = pd.read_parquet(out / folder / "messages.parquet")
        ul = ms[ms.direction == "ul"].groupby(["episode", "round"]).t_send_s.first()
        return ul.groupby(level=0).diff().dropna().to_numpy()

    x, y = intervals("d"), intervals("b")
    crit = 1.63 * np.sqrt((len(x) + len(y)) / (len(x) * len(y)))
    print(f"per-round intervals: KS distance {_ks(x, y):.4f} ({len(x)} and {len(y)} rounds; "
          f"1 % critical value {crit:.4f})")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=30)
    ap.add_argument("--stat-episodes", type=int, default=200)
    ap.add_argument("--scenario", default=str(ROOT / "scenarios" / "crossing.yaml"))
    ap.add_argument("--method", default="isha3")
    ap.add_argument("--power", type=float, default=32.0)
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    speed(args)
    agreement(args)


if __name__ == "__main__":
    main()
