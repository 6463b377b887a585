"""The crossing benchmark's two policy families over the emulated radio: trained under a perfect
channel (cosim/policies/crossing/) and trained under the radio (cosim/policies/crossing_radio/).

For every communicating method and every DL power of the sweep, both policies fly the same
held-out starts through the batched control round (`cosim evaluate --channel emulated
--compare-policy`); the gate's paired differences (radio-trained minus perfect-trained) with
95 % bootstrap intervals, the radio family's value of its messages at 48 dBm (zero / perfect),
and the gate powers again on a second stream of starts (another seed). Writes study.csv,
study.json and study.png beside this file.

    python results/crossing_radio/study.py [--episodes 200] [--methods vanilla mha3 ...]
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import pandas as pd

from cosim import scenario as scn_mod
from cosim.jobs.evaluate import evaluate
from cosim.jobs.train import set_threads

HERE = Path(__file__).resolve().parent
ROOT = HERE.parents[1]
SCENARIO = ROOT / "scenarios" / "crossing_radio.yaml"
RADIO = ROOT / "cosim" / "policies" / "crossing_radio"
PERFECT = ROOT / "cosim" / "policies" / "crossing"
POWERS = (24, 28, 32, 36, 40, 44, 48)
METHODS = ("vanilla", "mha3", "isha3", "isha1")
GATE_POWER = {"isha1": 28, "mha3": 32, "isha3": 32, "vanilla": 44}  # partly stale there


def _row(method, power, seed, res) -> dict:
    other, pr = res["compared"], res["paired"]
    row = {"method": method, "dl_power_dbm": power, "seed": seed, "episodes": res["episodes"]}
    for fam, r in (("radio", res), ("perfect", other)):
        for key in ("collision_risk", "arrived_fraction", "travel_time_mean_s",
                    "mean_interval_s", "stale_dl_fraction", "energy_dl_j"):
            row[f"{fam}_{key}"] = r[key]
        row[f"{fam}_collision_risk_ci95"] = r["collision_risk_ci95"]
    for key in ("collision_risk", "arrived_fraction", "travel_time_mean"):
        row[f"d_{key}"] = pr[key]
        row[f"d_{key}_ci95"] = pr[f"{key}_ci95"]
    row["risk_ratio"] = pr["collision_risk_ratio"]
    return row


def _figure(df: pd.DataFrame, path: Path, none_risk: float | None = None,
            compared: str = "trained under a perfect channel") -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = (("collision_risk", "collision risk"), ("travel_time_mean_s", "travel time (s)"),
              ("mean_interval_s", "control interval (s)"), ("energy_dl_j", "DL energy (J)"))
    fig, axes = plt.subplots(1, 4, figsize=(17, 5.0))
    colors = dict(zip(METHODS, ("C0", "C1", "C2", "C3"), strict=True))
    base = df[df.seed == df.seed.min()]
    for ax, (key, label) in zip(axes, panels, strict=True):
        for m, g in base.groupby("method"):
            g = g.sort_values("dl_power_dbm")
            ax.plot(g.dl_power_dbm, g[f"radio_{key}"], "-o", color=colors[m], ms=4,
                    label=f"{m}, trained under the radio")
            ax.plot(g.dl_power_dbm, g[f"perfect_{key}"], "--s", color=colors[m], ms=3,
                    alpha=0.7, label=f"{m}, {compared}")
        ax.set_xlabel("BS power (dBm)")
        ax.set_title(label)
        ax.grid(alpha=0.3)
        if key == "energy_dl_j":
            ax.set_yscale("log")
        if key == "collision_risk" and none_risk is not None:
            ax.axhline(none_risk, color="k", lw=1, ls=":", label="none (no messages)")
    handles, labels = axes[0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower center", ncol=5, fontsize=8, frameon=False)
    fig.suptitle(f"crossing benchmark over the emulated radio: {int(base.episodes.iloc[0])} "
                 "held-out starts per point (both families on the same starts)")
    fig.tight_layout(rect=(0, 0.13, 1, 1))
    fig.savefig(path, dpi=110)


_LEGEND = {"perfect": "trained under a perfect channel",
           "control": "control: the same fine-tuning under a perfect channel"}


def _ci(v) -> str:
    return f"[{v[0]:+.4f}, {v[1]:+.4f}]"


def tables(study: dict) -> str:
    """The README's tables (markdown) from study.json."""
    df = pd.DataFrame(study["rows"])
    other = study.get("compared", "perfect")
    out = [f"| method | DL (dBm) | starts | risk, radio-trained | risk, {other} | "
           f"Δ risk [95 %] | ratio | arrived radio / {other} | travel (s) radio / {other} | "
           f"interval (s) radio / {other} | stale DL radio / {other} |",
           "|---|---|---|---|---|---|---|---|---|---|---|"]
    for _, r in df.sort_values(["method", "dl_power_dbm", "seed"]).iterrows():
        lo, hi = r.d_collision_risk_ci95
        sig = "**" if hi < 0 or lo > 0 else ""
        out.append(
            f"| {r.method} | {r.dl_power_dbm:g} | {'seed ' + str(r.seed)} | "
            f"{r.radio_collision_risk:.4f} | {r.perfect_collision_risk:.4f} | "
            f"{sig}{r.d_collision_risk:+.4f} {_ci(r.d_collision_risk_ci95)}{sig} | "
            f"{r.risk_ratio:.2f} | {r.radio_arrived_fraction:.3f} / "
            f"{r.perfect_arrived_fraction:.3f} | {r.radio_travel_time_mean_s:.2f} / "
            f"{r.perfect_travel_time_mean_s:.2f} | {r.radio_mean_interval_s:.3f} / "
            f"{r.perfect_mean_interval_s:.3f} | {r.radio_stale_dl_fraction:.2f} / "
            f"{r.perfect_stale_dl_fraction:.2f} |")
    out += ["", "| method | starts | risk with zero messages | zero / perfect | "
                "Δ risk zero − perfect [95 %] |", "|---|---|---|---|---|"]
    for key, v in study["value_at_48_dbm"].items():
        m, seed = key.split("/")
        out.append(f"| {m} | {seed} | {v['zero_risk']:.4f} | "
                   f"{v['ratio_zero_over_perfect']:.2f} | {v['d_risk_zero_minus_perfect']:+.4f} "
                   f"{_ci(v['d_risk_ci95'])} |")
    return "\n".join(out)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=200)
    ap.add_argument("--methods", nargs="+", default=list(METHODS))
    ap.add_argument("--powers", nargs="+", type=float, default=list(POWERS))
    ap.add_argument("--radio-dir", default=str(RADIO))
    ap.add_argument("--perfect-dir", default=str(PERFECT),
                    help="the family compared against (default: the perfect-channel policies)")
    ap.add_argument("--out", default=str(HERE))
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--compared-label", default="perfect",
                    help="the compared family's name in the tables and the figure")
    ap.add_argument("--gate-only", action="store_true",
                    help="only each method's gate power (both streams of starts); print, write "
                         "nothing")
    ap.add_argument("--tables", action="store_true",
                    help="print the README's tables from OUT/study.json and stop")
    args = ap.parse_args()
    set_threads(args.threads)
    out = Path(args.out)
    if args.tables:
        print(tables(json.loads((out / "study.json").read_text())))
        return
    rows, value, t0 = [], {}, time.perf_counter()
    for m in args.methods:
        radio = str(Path(args.radio_dir) / f"{m}.pt")
        perfect = str(Path(args.perfect_dir) / f"{m}.pt")
        for p in (GATE_POWER[m],) if args.gate_only else args.powers:
            for seed in (0, 1) if p == GATE_POWER[m] else (0,):
                scn = scn_mod.load(SCENARIO, [f"radio.downlink.power_dbm={p}"])
                res = evaluate(scn, m, policy_path=radio, episodes=args.episodes, seed=seed,
                               channel="emulated", compare_policy=perfect)
                rows.append(_row(m, p, seed, res))
                r = rows[-1]
                print(f"{m:8} {p:4.0f} dBm seed {seed}: risk {r['radio_collision_risk']:.4f} "
                      f"vs {r['perfect_collision_risk']:.4f}, d {r['d_collision_risk']:+.4f} "
                      f"{[round(x, 4) for x in r['d_collision_risk_ci95']]} "
                      f"({time.perf_counter() - t0:.0f} s)", flush=True)
        for seed in () if args.gate_only else (0, 1):
            scn = scn_mod.load(SCENARIO, ["radio.downlink.power_dbm=48"])
            z = evaluate(scn, m, policy_path=radio, episodes=args.episodes, seed=seed,
                         channel="emulated", messages="zero", compare="perfect")
            value[f"{m}/seed{seed}"] = {
                "zero_risk": z["collision_risk"],
                "ratio_zero_over_perfect": z["paired"]["collision_risk_ratio"],
                "d_risk_zero_minus_perfect": z["paired"]["collision_risk"],
                "d_risk_ci95": z["paired"]["collision_risk_ci95"]}
            print(f"{m:8} zero messages at 48 dBm, seed {seed}: {value[f'{m}/seed{seed}']}",
                  flush=True)
    if args.gate_only:
        return
    scn = scn_mod.load(SCENARIO)
    none = evaluate(scn, "none", policy_path=str(PERFECT / "none.pt"), episodes=args.episodes,
                    channel="emulated")
    print(f"none: risk {none['collision_risk']:.4f} {none['collision_risk_ci95']}", flush=True)
    df = pd.DataFrame(rows)
    df.to_csv(out / "study.csv", index=False)
    (out / "study.json").write_text(json.dumps({"rows": rows, "value_at_48_dbm": value,
                                                "none": none, "episodes": args.episodes,
                                                "compared": args.compared_label},
                                               indent=1))
    _figure(df, out / "study.png", none["collision_risk"], _LEGEND.get(args.compared_label,
                                                                       args.compared_label))
    print(f"done in {time.perf_counter() - t0:.0f} s -> {out}")


if __name__ == "__main__":
    main()
