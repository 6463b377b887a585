"""Shared policies trained at N = 16 flown at other N: the crossing benchmark's transfer table.

Each shipped crossing policy (one set of networks for every UAV) flies the same held-out starts
at N = 4, 8, 16, 32, 64 with perfect and with zero messages (perfect channel, the evaluation's
0.1 s interval). The geometry grows with N through `world.start.crossing_reference_uavs`: the
circle radius, its jitter and the horizon scale with sqrt(N / 16), so the density of routes
inside the circle stays that of training. For reference, the two hand-written controllers of
bench_message_ceiling.py fly each N's starts: straight flights (no avoidance) and full
knowledge of every position (what a perfect message could carry).
Vanilla is listed with why it cannot fly another N (its message holds the other N - 1
embeddings).

    python benchmarks/bench_transfer_across_n.py [--n 4 8 16 32 64] [--episodes 100] \
        [--methods none mha3 isha3 isha1] [--json OUT.json] [--set KEY=VALUE ...]
"""

from __future__ import annotations

import argparse
import json
import time

import torch
from bench_message_ceiling import fly as fly_controller

from cosim import scenario as scn_mod
from cosim.errors import UserError
from cosim.jobs.evaluate import paired_differences, rollout, summary_with_intervals
from cosim.policy import load_shipped

KEYS = ("arrived_fraction", "collision_risk", "travel_time_mean")


def _cell(s: dict, key: str, digits: int) -> str:
    value = s[key if key != "travel_time_mean" else "travel_time_mean_s"]
    lo, hi = s[f"{key}_ci95"]
    return f"{value:.{digits}f} [{lo:.{digits}f}, {hi:.{digits}f}]"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--n", type=int, nargs="+", default=[4, 8, 16, 32, 64])
    ap.add_argument("--episodes", type=int, default=100)
    ap.add_argument("--methods", nargs="+", default=["none", "mha3", "isha3", "isha1"])
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--json", default=None, help="write every summary here")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="override a dotted scenario key at every N (repeatable)")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    path = scn_mod.builtin_path("crossing")
    policies = {m: load_shipped(m, "crossing") for m in args.methods}
    out: dict = {"episodes": args.episodes, "rows": []}
    print("| N | circle radius (m) | horizon (s) | method | messages | arrived [95 %] "
          "| collision risk [95 %] | travel time (s) [95 %] | Δ risk zero − perfect [95 %] "
          "| wall (s) |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for n in args.n:
        scn = scn_mod.load(path, [f"world.num_uavs={n}", *args.set])
        w = scn.world
        geo = f"{w.start.crossing_radius_m:.0f} | {w.horizon_s:.1f}"
        try:
            refs = {name: fly_controller(scn, knowing, args.episodes, 40.0, 1.5, 5)
                    for name, knowing in (("straight flights", False), ("full knowledge", True))}
        except UserError as err:  # the starts cannot be placed at this N
            print(f"| {n} | {geo} | (every method) | cannot start: {err} | | | | | |")
            continue
        for name, r in refs.items():
            print(f"| {n} | {geo} | {name} | — | {r['arrived_fraction']:.3f} "
                  f"| {r['collision_risk']:.4f} | {r['travel_time_mean_s']:.2f} | — | — |")
            out["rows"].append({"n": n, "method": name, **r})
        for method, pol in policies.items():
            t0 = time.perf_counter()
            try:
                runs = {a: rollout(scn, pol, args.episodes, messages=a)
                        for a in (("perfect",) if method == "none" else ("perfect", "zero"))}
            except UserError as err:
                print(f"| {n} | {geo} | {method} | cannot fly: {err} | | | | | |")
                continue
            wall = time.perf_counter() - t0
            for abl, m in runs.items():
                s = summary_with_intervals(m)
                d = "—"
                if abl == "zero":
                    p = paired_differences(m, runs["perfect"])
                    lo, hi = p["collision_risk_ci95"]
                    d = f"{p['collision_risk']:+.4f} [{lo:+.4f}, {hi:+.4f}]"
                    s["paired_collision_risk"] = p["collision_risk"]
                    s["paired_collision_risk_ci95"] = [lo, hi]
                print(f"| {n} | {geo} | {method} | {abl if method != 'none' else '(none)'} "
                      f"| {_cell(s, 'arrived_fraction', 3)} | {_cell(s, 'collision_risk', 4)} "
                      f"| {_cell(s, 'travel_time_mean', 2)} | {d} | {wall:.0f} |", flush=True)
                out["rows"].append({"n": n, "method": method, "messages": abl, **s})
    vanilla = load_shipped("vanilla", "crossing")
    other = vanilla.num_uavs // 2
    try:
        vanilla.for_uavs(other)
    except UserError as err:
        print(f"\nvanilla at N = {other}: {err}")
        out["vanilla"] = str(err)
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(out, fh, indent=1, default=float)


if __name__ == "__main__":
    main()
