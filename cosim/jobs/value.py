"""The report's value-of-communication section: each policy with its messages taken away.

DESIGN.md: a result about methods is only meaningful where zeroing the messages changes
control. Here every policy that fits the run's scenario flies the same held-out starts
(:func:`cosim.jobs.evaluate.rollout`, perfect channel) with perfect, zero, frozen and shuffled
messages, beside the `none` method (no helper, no radio); the differences are paired over those
starts. A run that swept `message.ablation` (co-simulated ablations over the emulated links)
gets its own table (:func:`cosim_ablation_table`).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from cosim.jobs.figures import _ablations, _methods, _ordered, bootstrap_mean
from cosim.jobs.report_tables import fmt_number, round_ci

VALUE_EPISODES = 100  # held-out starts per (method, ablation)


def _fits(scn, policy) -> str | None:
    """Why `policy` cannot fly `scn` (None when it can)."""
    params = scn.world
    return policy.mismatch(params.num_uavs, params.obs_dim)


def value_of_communication(scn, policies: dict, episodes: int = VALUE_EPISODES,
                           seed: int | None = None) -> dict:
    """Each policy on the same `episodes` held-out starts (:func:`cosim.jobs.evaluate.rollout`,
    perfect channel) with perfect, zero, frozen and shuffled messages (`none`: perfect only,
    it has no message), the summaries with 95 % intervals, the paired differences of every
    ablation to perfect, and of every method's perfect run to `none` (when given)."""
    from cosim.jobs.evaluate import ABLATIONS, paired_differences, rollout, summary_with_intervals

    out: dict = {"episodes": int(episodes), "methods": {}, "paired": {}, "vs_none": {}}
    perfect = {}
    for method in _ordered(policies):
        pol = policies[method]
        abls = ("perfect",) if pol.helper.message_dim == 0 else ABLATIONS
        runs = {a: rollout(scn, pol, episodes, seed, messages=a) for a in abls}
        out["methods"][method] = {a: summary_with_intervals(m) for a, m in runs.items()}
        out["paired"][method] = {a: paired_differences(runs[a], runs["perfect"])
                                 for a in abls if a != "perfect"}
        perfect[method] = runs["perfect"]
    if "none" in perfect:
        out["vs_none"] = {m: paired_differences(r, perfect["none"])
                          for m, r in perfect.items() if m != "none"}
    return out


# ---------------------------------------------------------------------------- value tables
def _ci(value: float, ci, scale: float = 1.0, delta: bool = False) -> str:
    """``value [lo, hi]`` (times ``scale``: 100 for a fraction in per cent) rounded to what the
    interval supports (:func:`cosim.jobs.report_tables.round_ci`); a difference (``delta``)
    whose interval excludes 0 in bold."""
    if value is None or not np.isfinite(value):
        return "—"
    lo, hi = ci
    text = round_ci(scale * value, scale * lo, scale * hi)
    return f"**{text}**" if delta and (lo > 0 or hi < 0) else text


def value_table(value: dict) -> pd.DataFrame:
    """Method × messages: collision risk, arrived fraction, travel time with 95 % intervals,
    and the paired difference to the same method's perfect messages."""
    rows = []
    for method in _ordered(value["methods"]):
        for abl, s in value["methods"][method].items():
            d = value["paired"].get(method, {}).get(abl)
            rows.append({
                "method": method, "messages": abl,
                "collision risk": _ci(s["collision_risk"], s["collision_risk_ci95"]),
                "arrived (%)": _ci(s["arrived_fraction"], s["arrived_fraction_ci95"], 100),
                "travel time (s)": _ci(s["travel_time_mean_s"], s["travel_time_mean_ci95"]),
                "Δ risk vs perfect": _ci(d["collision_risk"], d["collision_risk_ci95"],
                                         delta=True)
                if d else "—",
                "Δ arrived (pp) vs perfect": _ci(d["arrived_fraction"],
                                                 d["arrived_fraction_ci95"], 100, True)
                if d else "—",
                "Δ travel (s) vs perfect": _ci(d["travel_time_mean"], d["travel_time_mean_ci95"],
                                               delta=True)
                if d else "—",
            })
    return pd.DataFrame(rows)


def vs_none_table(value: dict) -> pd.DataFrame:
    rows = [{"method": m, "Δ risk vs none": _ci(d["collision_risk"], d["collision_risk_ci95"],
                                                delta=True),
             "risk ratio to none": fmt_number(d["collision_risk_ratio"], 2),
             "Δ arrived (pp) vs none": _ci(d["arrived_fraction"], d["arrived_fraction_ci95"],
                                           100, True),
             "Δ travel (s) vs none": _ci(d["travel_time_mean"], d["travel_time_mean_ci95"],
                                         delta=True)}
            for m, d in value["vs_none"].items()]
    return pd.DataFrame(rows)


def cosim_ablation_table(ep: pd.DataFrame, swept: list[str]) -> pd.DataFrame:
    """The co-simulated ablations (`message.ablation` swept): per method, ablation and swept
    value, means with 95 % bootstrap intervals over episodes, and the paired difference of
    the per-episode collision risk to perfect messages (same cell otherwise, same seeds)."""
    keys = ["method", *swept]
    pair = [*keys, "scenario_seed" if "scenario_seed" in ep else "seed", "episode"]
    perfect = ep[ep["ablation"] == "perfect"].set_index(pair)["collision_risk"]
    rows = []
    for (method, *xs), g in ep.groupby(keys, sort=False):
        for abl in _ablations(g["ablation"]):
            e = g[g["ablation"] == abl]
            row = {"method": method, **dict(zip(swept, xs, strict=True)), "messages": abl,
                   "episodes": len(e)}
            for col, name, scale in (("collision_risk", "collision risk", 1.0),
                                     ("arrived_fraction", "arrived (%)", 100.0),
                                     ("travel_time_mean_s", "travel time (s)", 1.0)):
                row[name] = _ci(*bootstrap_mean(e[col]), scale)
            diff = (e.set_index(pair)["collision_risk"] - perfect).dropna()
            row["Δ risk vs perfect (paired)"] = (_ci(*bootstrap_mean(diff), delta=True)
                                                 if abl != "perfect" and len(diff) else "—")
            rows.append(row)
    table = pd.DataFrame(rows)
    order = {m: i for i, m in enumerate(_methods(ep))}
    return table.sort_values(["method", *swept], key=lambda s: s.map(order) if s.name ==
                             "method" else s, kind="stable").reset_index(drop=True)


def report_policies(scenario, methods: list[str], files: dict[str, Path]):
    """The policies of `methods` that fly `scenario`: the run's own files (`files`), else the
    shipped ones; and a note for every method left out, saying why."""
    from cosim import policy as policy_mod

    shipped = policy_mod.shipped_methods(scenario.name)
    folder = policy_mod.shipped_scenario(scenario.name)
    policies, notes = {}, []
    for method in methods:
        if method in files:
            pol, where = policy_mod.Policy.load(files[method]), str(files[method])
        elif method in shipped:
            pol, where = policy_mod.load_shipped(method, scenario.name), f"policies/{folder}"
        else:
            notes.append(f"{method}: no shipped policy for scenario {scenario.name!r} "
                         f"(policies/{folder} has {', '.join(shipped) or 'none'}); left out.")
            continue
        why = _fits(scenario, pol)
        if why:
            notes.append(f"{method}: the policy in {where} does not fly scenario "
                         f"{scenario.name!r} ({why}); left out.")
            continue
        policies[method] = pol
    return policies, notes
