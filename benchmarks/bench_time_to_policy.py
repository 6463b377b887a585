"""Time to a passing policy: how long `cosim train` takes until a method meets the bar.

The bar (issue "training fast enough to iterate"): arrival >= 0.95 and collision risk <= 0.05.
Each method is trained with the real CLI, one method at a time (so they do not share the
cores), for at most ``--minutes``. The training validates every ``training.checkpoint_every``
episodes (``validation.csv``); the benchmark watches that file and stops the training cleanly
(SIGINT, as Ctrl-C) at the first validation that meets the bar, then checks the kept policy
with ``cosim evaluate --episodes 50`` (other starts than the validation's; under the emulated
channel for a training with ``--set training.channel=emulated``, which also validates under
it). Reported per method: the training's own clock at that validation (it counts checkpoints
and validations), the real time since launch (adds start-up), updates and episodes, and the
evaluation.

    python benchmarks/bench_time_to_policy.py [--minutes 15] [--threads 2]
        [--methods vanilla mha3 isha3 isha1] [--scenario FILE] [--set KEY=VALUE ...]
        [--out DIR]

Run it on a quiet machine: it measures wall time. The README's table ("Train a policy in
minutes") is this benchmark with the paper's settings and with
``--set training.n_step=5 --set training.share_parameters=true``.
"""

from __future__ import annotations

import argparse
import csv
import json
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ARRIVAL_BAR, RISK_BAR = 0.95, 0.05
METHODS = ("vanilla", "mha3", "isha3", "isha1")
# the environment's own `cosim` (beside this Python), else the one on PATH
COSIM = str(Path(sys.executable).with_name("cosim")) if Path(sys.executable).with_name(
    "cosim").exists() else (shutil.which("cosim") or "cosim")


def _first_pass(validation: Path) -> dict | None:
    if not validation.exists():
        return None
    with validation.open() as f:
        for row in csv.DictReader(f):
            if (float(row["arrived_fraction"]) >= ARRIVAL_BAR
                    and float(row["collision_risk"]) <= RISK_BAR):
                return row
    return None


def _best_arrival(validation: Path) -> str:
    """The best validation arrival and its updates, for a method that missed the bar."""
    if not validation.exists():
        return "-"
    with validation.open() as f:
        rows = list(csv.DictReader(f))
    if not rows:
        return "-"
    best = max(rows, key=lambda r: float(r["arrived_fraction"]))
    return f"{float(best['arrived_fraction']):.3f} ({best['updates']} upd)"


def train_until_bar(args, method: str, out: Path) -> dict:
    cmd = [COSIM, "train", args.scenario, "--method", method,
           "--out", str(out), "--threads", str(args.threads), "--time-budget",
           str(args.minutes)] + [x for kv in args.set for x in ("--set", kv)]
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    passed = None
    while proc.poll() is None:
        time.sleep(2.0)
        passed = passed or _first_pass(out / "validation.csv")
        if passed is not None:
            real = time.perf_counter() - t0
            proc.send_signal(signal.SIGINT)  # a clean stop: checkpoint and policies kept
            break
    _, err = proc.communicate()
    if passed is None:  # the run ended (budget) before the watcher saw the last validation
        passed = _first_pass(out / "validation.csv")
        real = time.perf_counter() - t0
    if proc.returncode not in (0, 130) and passed is None:
        raise SystemExit(f"{method}: cosim train failed (exit {proc.returncode}):\n{err}")
    return {"passed": passed, "real_s": real}


def evaluate(args, method: str, policy: Path) -> dict:
    # a policy trained under the radio is checked under the radio it was trained with
    channel = "emulated" if "training.channel=emulated" in args.set else "perfect"
    cmd = [COSIM, "evaluate", args.scenario, "--method", method,
           "--policy", str(policy), "--episodes", "50", "--json", "--channel", channel] + [
        x for kv in args.set for x in ("--set", kv)]
    out = subprocess.run(cmd, capture_output=True, text=True, check=True)
    return json.loads(out.stdout)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, default=15.0, help="budget per method (15)")
    ap.add_argument("--threads", type=int, default=2, help="cosim train --threads (2)")
    ap.add_argument("--methods", nargs="+", default=list(METHODS))
    ap.add_argument("--scenario", default="scenarios/paper.yaml")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--out", default=None, help="keep the trainings here (default: a temp dir)")
    args = ap.parse_args()
    root = Path(args.out) if args.out else Path(tempfile.mkdtemp(prefix="time-to-policy-"))
    rows = []
    for m in args.methods:
        res = train_until_bar(args, m, root / m)
        p = res["passed"]
        best = root / m / "policy_best.pt"  # absent when the scenario validates nothing
        ev = evaluate(args, m, best if best.exists() else root / m / "policy.pt")
        rows.append((m, p, res["real_s"], ev))
        print(f"{m}: {'bar at ' + p['wall_s'] + ' s' if p else 'no pass'}", flush=True)
    print(f"\nbar: arrival >= {ARRIVAL_BAR}, risk <= {RISK_BAR}; budget {args.minutes} min, "
          f"{args.threads} thread(s); {args.scenario} {' '.join(args.set)}; runs in {root}")
    print(f"{'method':8} {'train clock':>12} {'real':>8} {'updates':>8} {'episodes':>9} "
          f"{'eval arrived':>13} {'eval risk':>10} {'pass':>5}  best validation arrival")
    for m, p, real, ev in rows:
        arr, risk = ev["arrived_fraction"], ev["collision_risk"]
        ok = p is not None and arr >= ARRIVAL_BAR and risk <= RISK_BAR
        clock = f"{float(p['wall_s']) / 60:.1f} min" if p else "-"
        upd, eps = (p["updates"], p["episode"]) if p else ("-", "-")
        print(f"{m:8} {clock:>12} {real / 60:7.1f}m {upd:>8} {eps:>9} {arr:13.3f} "
              f"{risk:10.4f} {'yes' if ok else 'no':>5}  "
              f"{_best_arrival(root / m / 'validation.csv')}")


if __name__ == "__main__":
    main()
