"""The report's energy figure: what a mission spends, radio beside flight and computing.

Per method (and message ablation, when swept) and base-station power: the mean over the
run's episodes of a mission's energy (one episode, summed over its UAVs) stacked as flight
(``energy.flight_model``), computing (``control.compute`` x ``energy.compute_*_w``), the
UAVs' uplinks and the base station's downlinks; beside it the radio's share of the total in
per cent. The paper's communication energy (Fig. 6's panel) stays UL + DL alone.
"""

from __future__ import annotations

from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np
import pandas as pd

from cosim.jobs.figures import _save, _series

__all__ = ["ENERGY_PARTS", "fig_energy", "energy_means"]

ENERGY_PARTS = (  # column, label, colour; bottom to top of a bar
    ("energy_flight_j", "flight", "tab:green"),
    ("energy_compute_j", "computing", "tab:purple"),
    ("energy_ul_j", "radio UL (UAVs)", "tab:blue"),
    ("energy_dl_j", "radio DL (BS)", "tab:orange"),
)


def energy_means(ep: pd.DataFrame) -> pd.DataFrame:
    """Per series (method, or method|ablation) and DL power: the episodes, the mean of each
    part of :data:`ENERGY_PARTS` per mission (J) and the radio's share of their sum (%)."""
    ep, _ = _series(ep)
    cols = [c for c, _, _ in ENERGY_PARTS]
    g = ep.groupby(["series", "dl_power_dbm"])
    means = g[cols].mean()
    means.insert(0, "episodes", g.size())
    total = means[cols].sum(axis=1)
    means["radio_share_pct"] = 100.0 * (means["energy_ul_j"] + means["energy_dl_j"]) / total
    return means.reset_index()


def fig_energy(ep: pd.DataFrame, path: Path) -> Path | None:
    """The figure (module docstring); None for episodes written before flight and computing
    energy were counted (no ``energy_flight_j`` column)."""
    if "energy_flight_j" not in ep.columns or "dl_power_dbm" not in ep.columns:
        return None
    ep = ep.copy()
    ep["energy_compute_j"] = ep["energy_compute_j"].fillna(0.0)
    _, series = _series(ep)
    means = energy_means(ep)
    powers = sorted(means["dl_power_dbm"].unique())
    width = min(0.8 / max(len(series), 1), 0.3)
    fig, (ax, ax_share) = plt.subplots(
        1, 2, figsize=(min(20.0, max(10.0, 0.3 * len(powers) * len(series) + 6)), 4.6),
        gridspec_kw={"width_ratios": [3, 2]}, layout="constrained")
    ticks, labels = [], []
    for i, (key, label, style) in enumerate(series):
        rows = means[means["series"] == key].set_index("dl_power_dbm")
        xs = np.array([j + (i - (len(series) - 1) / 2) * width for j in range(len(powers))])
        bottom = np.zeros(len(powers))
        for col, part, colour in ENERGY_PARTS:
            h = rows[col].reindex(powers).to_numpy(dtype=float) / 1e3
            ax.bar(xs, np.nan_to_num(h), width * 0.9, bottom=bottom, color=colour,
                   label=part if i == 0 else None, edgecolor="k", linewidth=0.3)
            bottom += np.nan_to_num(h)
        ticks += list(xs)
        labels += [label] * len(powers)
        share = rows["radio_share_pct"].reindex(powers).to_numpy(dtype=float)
        if len(powers) > 1:
            ax_share.plot(powers, share, label=label, **style)
        else:  # one power: a bar per method
            ax_share.bar([i], share, 0.6, color=style.get("color"), label=label)
    ax.set_xticks(ticks, labels, rotation=90 if len(ticks) > 8 else 0, fontsize=7)
    if len(powers) > 1:
        sec = ax.secondary_xaxis("top")
        sec.set_xticks(range(len(powers)), [f"{p:g} dBm" for p in powers], fontsize=7)
        ax_share.set_xlabel("base-station (DL) transmit power (dBm)")
    else:
        ax_share.set_xticks(range(len(series)), [lbl for _, lbl, _ in series], fontsize=7)
    ax.set_xlim(-0.6, len(powers) - 0.4)
    ax.set_ylabel("energy per mission (kJ, all UAVs; DL: the BS)")
    ax.set_title("mean over episodes" + ("" if len(powers) > 1 else
                                         f" at DL power {powers[0]:g} dBm"), fontsize=9)
    ax.grid(alpha=0.3, axis="y")
    ax_share.set_ylabel("radio (UL + DL) share of the mission's energy (%)")
    ax_share.set_ylim(bottom=0.0)
    ax_share.grid(alpha=0.3, axis="y")
    if len(powers) > 1:
        ax_share.legend(fontsize=7)
    fig.legend(*ax.get_legend_handles_labels(), loc="outside lower center", ncol=4, fontsize=8)
    return _save(fig, path)
