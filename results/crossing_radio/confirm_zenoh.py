"""The gate's direction confirmed in the co-simulation: both policy families flown by `cosim run`
over zenoh (agent and helper nodes with their own sessions, the SimPy emulator), the same episode
seeds for both (so the same starts), and compared with `cosim report A B` (paired over the
episodes). Prints the README's table; the runs stay under --runs.

    python results/crossing_radio/confirm_zenoh.py --radio-dir DIR [--episodes 30]
        [--powers isha1=28,48 ...]
"""

from __future__ import annotations

import argparse
import subprocess
import sys
from pathlib import Path

import pandas as pd
from study import GATE_POWER, PERFECT, ROOT, SCENARIO  # this folder's study

COSIM = str(Path(sys.executable).parent / "cosim")  # the console script beside this python
DEFAULT_POWERS = {m: (p, 48) for m, p in sorted(GATE_POWER.items())}  # the gate's, all fresh


def _run(policy: Path, method: str, power: float, episodes: int, out: Path) -> None:
    if (out / "complete.json").exists():  # resumable: a finished run is kept
        return
    subprocess.run([COSIM, "run", str(SCENARIO), "--no-sweep",
                    "--episodes", str(episodes), "--no-trace", "--policy", str(policy),
                    "--set", f"method={method}", "--set", f"radio.downlink.power_dbm={power}",
                    "--out", str(out), "--force"], check=True, stdout=subprocess.DEVNULL)


def _ci(lo: float, hi: float) -> str:
    return f"[{lo:+.4f}, {hi:+.4f}]"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--radio-dir", required=True, help="the family under test (<method>.pt)")
    ap.add_argument("--perfect-dir", default=str(PERFECT), help="the family compared against")
    ap.add_argument("--episodes", type=int, default=30)
    ap.add_argument("--runs", default=str(ROOT / "runs" / "confirm_zenoh"))
    ap.add_argument("--powers", nargs="+", default=[f"{m}={','.join(map(str, p))}"
                                                    for m, p in DEFAULT_POWERS.items()],
                    help="METHOD=P1,P2 (dBm)")
    args = ap.parse_args()
    runs = Path(args.runs)
    print("| method | DL (dBm) | episodes | risk, radio-trained | risk, compared | Δ risk [95 %] | "
          "arrived % radio / compared | travel (s) radio / compared | interval (s) | "
          "stale DL % |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for spec in args.powers:
        method, powers = spec.split("=")
        for p in (float(x) for x in powers.split(",")):
            a, b = runs / f"{method}_{p:g}_compared", runs / f"{method}_{p:g}_radio"
            _run(Path(args.perfect_dir) / f"{method}.pt", method, p, args.episodes, a)
            _run(Path(args.radio_dir) / f"{method}.pt", method, p, args.episodes, b)
            cmp_dir = a / f"compare_{b.name}"
            subprocess.run([COSIM, "report", str(a), str(b)], check=True,
                           stdout=subprocess.DEVNULL)
            r = pd.read_csv(cmp_dir / "compare.csv").iloc[0]
            sig = "**" if r.d_collision_risk_lo > 0 or r.d_collision_risk_hi < 0 else ""
            print(f"| {method} | {p:g} | {int(r.pairs)} | {r.b_collision_risk:.4f} | "
                  f"{r.a_collision_risk:.4f} | {sig}{r.d_collision_risk:+.4f} "
                  f"{_ci(r.d_collision_risk_lo, r.d_collision_risk_hi)}{sig} | "
                  f"{r.b_arrived_pct:.1f} / {r.a_arrived_pct:.1f} | "
                  f"{r.b_travel_time_mean_s:.2f} / {r.a_travel_time_mean_s:.2f} | "
                  f"{r.b_mean_interval_s:.3f} / {r.a_mean_interval_s:.3f} | "
                  f"{r.b_stale_dl_pct:.0f} / {r.a_stale_dl_pct:.0f} |", flush=True)


if __name__ == "__main__":
    main()
