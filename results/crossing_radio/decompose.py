"""Where the radio costs the perfect-channel policies their safety: the long control interval or
the stale downlinks?

Each perfect-channel policy (cosim/policies/crossing/) flies the same held-out starts four ways:
the perfect channel at its 0.1 s training interval; the perfect channel with every action held
for 0.6 s (fresh messages, the gate powers' interval); the emulated radio at the method's gate
power (about 0.61 s intervals, part of the downlinks stale); the emulated radio at 48 dBm (every
downlink on time). The first two differ only in the interval, the second and third mostly in the
stale downlinks. Writes decompose.csv beside this file and prints the README's table.

    python results/crossing_radio/decompose.py [--episodes 200] [--seeds 0 1]
"""

from __future__ import annotations

import argparse

import pandas as pd
from study import GATE_POWER, HERE, METHODS, PERFECT, SCENARIO  # this folder's study

from cosim import scenario as scn_mod
from cosim.jobs.evaluate import evaluate
from cosim.jobs.train import set_threads


def conditions(method: str) -> list[tuple[str, str, list[str]]]:
    """``(label, channel, --set overrides)`` of the four ways a policy flies."""
    gate = GATE_POWER[method]
    return [("perfect channel, 0.1 s", "perfect", []),
            ("perfect channel, 0.6 s", "perfect", ["control.training_interval_s=0.6"]),
            ("radio, gate power", "emulated", [f"radio.downlink.power_dbm={gate}"]),
            ("radio, 48 dBm", "emulated", ["radio.downlink.power_dbm=48"])]


def table(df: pd.DataFrame) -> str:
    """The README's table: one row per method, risk [95 %] (arrived) per condition."""
    labels = list(dict.fromkeys(df.condition))
    out = ["| method (gate power) | starts | " + " | ".join(labels) + " |",
           "|---|---|" + "---|" * len(labels)]
    for (m, seed), g in df.groupby(["method", "seed"], sort=False):
        cells = []
        for lab in labels:
            r = g[g.condition == lab].iloc[0]
            lo, hi = r.collision_risk_ci95
            cells.append(f"{r.collision_risk:.4f} [{lo:.4f}, {hi:.4f}] ({r.arrived_fraction:.3f})")
        out.append(f"| {m} ({GATE_POWER[m]} dBm) | seed {seed} | " + " | ".join(cells) + " |")
    return "\n".join(out)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=200)
    ap.add_argument("--seeds", nargs="+", type=int, default=[0, 1],
                    help="streams of held-out starts (0: the evaluation stream)")
    ap.add_argument("--methods", nargs="+", default=list(METHODS))
    args = ap.parse_args()
    set_threads(1)
    rows = []
    for m, seed in ((m, seed) for m in args.methods for seed in args.seeds):
        for label, channel, sets in conditions(m):
            res = evaluate(scn_mod.load(SCENARIO, sets), m, policy_path=str(PERFECT / f"{m}.pt"),
                           episodes=args.episodes, seed=seed, channel=channel)
            rows.append({"method": m, "seed": seed, "condition": label, "channel": channel,
                         "collision_risk": res["collision_risk"],
                         "collision_risk_ci95": res["collision_risk_ci95"],
                         "arrived_fraction": res["arrived_fraction"],
                         "travel_time_mean_s": res["travel_time_mean_s"],
                         "stale_dl_fraction": res.get("stale_dl_fraction", 0.0)})
            print(f"{m:8} seed {seed} {label:22} risk {res['collision_risk']:.4f}", flush=True)
    df = pd.DataFrame(rows)
    df.to_csv(HERE / "decompose.csv", index=False)
    print("\n" + table(df))


if __name__ == "__main__":
    main()
