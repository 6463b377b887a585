"""The report's numbers as a reader wants them: rounded to what their interval supports, events
as counts, rates in per cent, and method x swept-value grids instead of one long dump.

- :func:`round_ci`: an estimate and its 95 % interval at the place of the interval width's
  second significant digit, every number keeping at least two significant digits:
  ``0.001377 [0.0003612, 0.002773]`` -> ``0.0014 [0.00036, 0.0028]``;
- :data:`METRICS`: what the headline shows, each with its unit and scale (arrived and stale
  fractions in per cent, energy per mission, collision events counted);
- :func:`episode_metrics` adds the derived per-episode columns (radio and mission energy, the
  per-cent rates) that the headline, the long table and the comparison share;
- :func:`cell_summary`: the long table (one row per method, ablation and swept value; mean and
  bootstrap interval of each metric at full precision) that goes to ``report.csv``;
- :func:`pivot`: one metric as a grid, rows the methods (``none`` among them when the run flew
  it), columns the swept values;
- :func:`headline_md`: the headline section of ``report.md`` built from those grids.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass

import numpy as np
import pandas as pd

from cosim.jobs.figures import _ablations, _methods, bootstrap_mean

__all__ = ["METRICS", "Metric", "round_ci", "fmt_number", "episode_metrics", "cell_summary",
           "pivot", "headline_md", "md_table", "value_label", "row_keys", "column_keys",
           "row_label", "row_heading"]

DASH = "\u2014"


# ---------------------------------------------------------------------------- rounding
def _lead(x: float) -> int:
    """The decimal exponent of the leading digit of ``x`` (x != 0): 0.0036 -> -3, 15.2 -> 1."""
    return math.floor(math.log10(abs(x)))


def _at(x: float, place: int) -> str:
    """``x`` rounded to a multiple of 10**place, printed with exactly the digits that keeps
    (an exact 0, e.g. a bound of no event at all, prints as "0")."""
    if x == 0:
        return "0"
    if place >= 0:
        return str(math.floor(x / 10**place + 0.5) * 10**place)
    text = f"{x:.{-place}f}"
    return text[1:] if text.startswith("-") and float(text) == 0 else text


def _place_of(x: float, place: int) -> int:
    """The rounding place for ``x``: ``place``, or finer where ``x`` would keep fewer than two
    significant digits there (0 keeps ``place``)."""
    return place if x == 0 else min(place, _lead(x) - 1)


def fmt_number(x: float, digits: int = 3) -> str:
    """A number without an interval: ``digits`` significant digits, fixed-point (0.000061, not
    6.1e-05), integers without a decimal point; "—" for NaN."""
    if x is None or not np.isfinite(x):
        return DASH
    if x == 0:
        return "0"
    return _at(float(x), _lead(float(x)) - digits + 1)


def round_ci(est: float, lo: float, hi: float) -> str:
    """``est [lo, hi]`` rounded at the place of the second significant digit of the interval's
    width (hi - lo), each bound keeping at least two significant digits and the estimate as
    many, but not finer than the finer bound. A zero-width interval (every episode alike)
    shows the estimate alone, at three significant digits; "—" for a missing estimate.

    >>> round_ci(0.001377, 0.0003612, 0.002773)
    '0.0014 [0.00036, 0.0028]'
    >>> round_ci(15.19, 15.0, 15.39)
    '15.19 [15.00, 15.39]'
    """
    if est is None or not np.isfinite(est):
        return DASH
    if lo is None or hi is None or not (np.isfinite(lo) and np.isfinite(hi)):
        return fmt_number(est)
    width = float(hi) - float(lo)
    if width <= 1e-9 * max(abs(float(est)), abs(float(lo)), abs(float(hi))):  # float noise
        return fmt_number(est)
    place = _lead(width) - 1
    est, lo, hi = float(est), float(lo), float(hi)
    p_lo, p_hi = _place_of(lo, place), _place_of(hi, place)
    # the estimate gets two significant digits too, but never finer than its finer bound
    # (an estimate near 0 inside a wide interval stays at the interval's place)
    p_est = max(_place_of(est, place), min(p_lo, p_hi))
    return f"{_at(est, p_est)} [{_at(lo, p_lo)}, {_at(hi, p_hi)}]"


# ---------------------------------------------------------------------------- metrics
@dataclass(frozen=True)
class Metric:
    column: str  # a column of :func:`episode_metrics`
    title: str
    unit: str  # the heading's unit: "s", "%", "J"; "" for a plain number
    note: str  # what the number is, said under the heading
    count: bool = False  # summed over the cell's episodes (an integer), not averaged
    headline: bool = True

    @property
    def heading(self) -> str:
        return f"{self.title} ({self.unit})" if self.unit else self.title


METRICS: tuple[Metric, ...] = (
    Metric("collision_risk", "Collision risk", "",
           "The paper's metric: the share of (flying UAV, plant sub-step) samples with another "
           "UAV closer than the collision radius."),
    Metric("collision_events", "Collision events", "count",
           "Onsets of a contact, counted over the cell's episodes.", count=True),
    Metric("arrived_pct", "Arrived", "% of UAVs", "UAVs that reached their destination."),
    Metric("travel_time_mean_s", "Travel time", "s",
           "Mean over the UAVs of the time to arrive (the horizon where a UAV never arrives)."),
    Metric("travel_time_max_s", "Mission time", "s", "The last UAV's travel time.",
           headline=False),
    Metric("mean_interval_s", "Control interval", "s",
           "The mean interval between control rounds (it emerges from the links' delays)."),
    Metric("stale_ul_pct", "Stale UL", "% of messages",
           "Uplink messages not delivered in their round.", headline=False),
    Metric("stale_dl_pct", "Stale DL", "% of messages",
           "Downlink messages not delivered in their round (aborted at the cap or lost)."),
    Metric("energy_radio_j", "Radio energy", "J per mission",
           "Transmit power x airtime: the UAVs' uplinks plus the base station's downlinks, "
           "summed over the episode."),
    Metric("energy_mission_kj", "Mission energy", "kJ per mission",
           "Flight (the scenario's flight model) + computing + radio, all UAVs and the BS."),
)


def episode_metrics(ep: pd.DataFrame) -> pd.DataFrame:
    """``ep`` with the derived per-episode columns of :data:`METRICS` (where their sources are
    there): rates in per cent, radio energy (UL + DL, J) and a mission's energy (kJ)."""
    ep = ep.copy()
    for frac, pct in (("arrived_fraction", "arrived_pct"), ("stale_ul_fraction", "stale_ul_pct"),
                      ("stale_dl_fraction", "stale_dl_pct")):
        if frac in ep.columns:
            ep[pct] = 100.0 * ep[frac]
    if {"energy_ul_j", "energy_dl_j"} <= set(ep.columns):
        ep["energy_radio_j"] = ep["energy_ul_j"] + ep["energy_dl_j"]
        if "energy_flight_j" in ep.columns:
            compute = ep["energy_compute_j"].fillna(0.0) if "energy_compute_j" in ep else 0.0
            ep["energy_mission_kj"] = (ep["energy_radio_j"] + ep["energy_flight_j"]
                                       + compute) / 1e3
    return ep


def present(ep: pd.DataFrame, headline: bool = True) -> list[Metric]:
    """The metrics of :data:`METRICS` that ``ep`` (after :func:`episode_metrics`) has."""
    return [m for m in METRICS if m.column in ep.columns and (m.headline or not headline)]


# ---------------------------------------------------------------------------- grids
def value_label(key: str, value) -> str:
    """A swept value as a column heading: 24 dBm, 5 MHz, N = 16."""
    if key == "dl_power_dbm" or key == "ul_power_dbm":
        return f"{value:g} dBm"
    if key == "bandwidth_hz":
        return f"{value / 1e6:g} MHz"
    if key == "num_uavs":
        return f"N = {value:g}"
    return f"{key} = {value}"


def row_keys(ep: pd.DataFrame, swept: list[str] = ()) -> list[str]:
    """A grid's row keys: the method, the message ablation when the run swept it, and every
    swept key after the first (the first is the columns: a grid stays as wide as one key)."""
    abl = ["ablation"] if "ablation" in ep and ep["ablation"].nunique() > 1 else []
    return ["method", *abl, *list(swept)[1:]]


def column_keys(ep: pd.DataFrame, swept: list[str]) -> list[str]:
    """A grid's column key: the first swept key, else the DL power (one column) where
    recorded."""
    return list(swept)[:1] or (["dl_power_dbm"] if "dl_power_dbm" in ep.columns else [])


def _ordered_groups(long: pd.DataFrame, keys: list[str]) -> pd.DataFrame:
    order = {m: i for i, m in enumerate(_methods(long))}
    abl = {a: i for i, a in enumerate(_ablations(long["ablation"]))} if "ablation" in long else {}
    return long.sort_values(
        keys, key=lambda s: s.map(order) if s.name == "method" else
        (s.map(abl) if s.name == "ablation" else s), kind="stable").reset_index(drop=True)


def cell_summary(ep: pd.DataFrame, keys: list[str], headline: bool = False) -> pd.DataFrame:
    """The long table: one row per group of ``keys`` with its episodes and, per metric of
    :data:`METRICS`, the mean and its 95 % bootstrap interval over episodes (``<col>``,
    ``<col>_lo``, ``<col>_hi``), counts summed (``<col>`` only); full precision."""
    ep = episode_metrics(ep)
    metrics = present(ep, headline)
    rows = []
    for vals, g in ep.groupby(keys, sort=False):
        vals = vals if isinstance(vals, tuple) else (vals,)
        row = {**dict(zip(keys, vals, strict=True)), "episodes": len(g)}
        for m in metrics:
            if m.count:
                row[m.column] = int(g[m.column].sum())
            else:
                mean, (lo, hi) = bootstrap_mean(g[m.column])
                row[m.column], row[f"{m.column}_lo"], row[f"{m.column}_hi"] = mean, lo, hi
        rows.append(row)
    return _ordered_groups(pd.DataFrame(rows), keys)


_KEY_NAMES = {"dl_power_dbm": "DL power", "ul_power_dbm": "UL power",
              "bandwidth_hz": "bandwidth", "num_uavs": "N"}


def row_heading(rows: list[str]) -> str:
    """The heading of a grid's row labels: "method", "method / ablation / bandwidth"."""
    return " / ".join(_KEY_NAMES.get(k, k) for k in rows)


def row_label(row, rows: list[str]) -> str:
    """"isha1", "isha1, zero", "isha1, 5 MHz": a grid's row, its swept values labelled."""
    return ", ".join(str(row[k]) if k in ("method", "ablation") else value_label(k, row[k])
                     for k in rows)


def pivot(long: pd.DataFrame, metric: Metric, rows: list[str], cols: list[str]) -> pd.DataFrame:
    """One metric of :func:`cell_summary`'s table as a grid of formatted cells: one row per
    method (and ablation), one column per value (combination) of ``cols``, in sorted order."""
    combos = (sorted({tuple(r) for r in long[cols].itertuples(index=False)}) if cols else [()])
    headings = [", ".join(value_label(k, v) for k, v in zip(cols, c, strict=True)) or "all"
                for c in combos]
    out = []
    for _, g in long.groupby(rows, sort=False):
        first = g.iloc[0]
        line = {row_heading(rows): row_label(first, rows)}
        cells = {tuple(r[cols]) if cols else (): r for _, r in g.iterrows()}
        for combo, head in zip(combos, headings, strict=True):
            r = cells.get(combo)
            if r is None:
                line[head] = DASH
            elif metric.count:
                line[head] = f"{int(r[metric.column])}"
            else:
                line[head] = round_ci(r[metric.column], r[f"{metric.column}_lo"],
                                      r[f"{metric.column}_hi"])
        out.append(line)
    return pd.DataFrame(out)


def _numeric(values) -> bool:
    """A column of numbers (or intervals, or "—"): right-aligned."""
    texts = [str(v) for v in values]
    return bool(texts) and all(re.match(r"^(\*\*)?[-+]?(\d|\.\d)", t) or t == DASH for t in texts)


def md_table(df: pd.DataFrame) -> str:
    """A markdown table; columns of numbers are right-aligned, floats print with three
    significant digits (:func:`fmt_number`)."""
    def fmt(v):
        return fmt_number(v) if isinstance(v, float) else str(v)

    cells = [[fmt(v) for v in row] for row in df.itertuples(index=False)]
    header = "| " + " | ".join(map(str, df.columns)) + " |"
    sep = "|" + "".join("---:|" if _numeric([r[i] for r in cells]) else "---|"
                        for i in range(len(df.columns)))
    lines = ["| " + " | ".join(row) + " |" for row in cells]
    return "\n".join([header, sep, *lines])


def _episodes_line(long: pd.DataFrame) -> str:
    counts = sorted(set(long["episodes"].astype(int)))
    if len(counts) == 1:
        return f"{counts[0]} episodes per cell"
    return f"{counts[0]}–{counts[-1]} episodes per cell"


def headline_md(ep: pd.DataFrame, swept: list[str], csv_name: str = "report.csv",
                notes: list[str] | None = None) -> tuple[list[str], pd.DataFrame]:
    """The headline section (markdown lines) and the long table it was built from.

    One grid per headline metric of :data:`METRICS`: rows the methods (with the message
    ablation when swept), columns the swept values."""
    rows, cols = row_keys(ep, swept), column_keys(ep, swept)
    long = cell_summary(ep, rows + cols)
    grids = cell_summary(ep, rows + cols, headline=True)
    md = ["## Headline", "",
          f"Each cell: the mean over its episodes ({_episodes_line(long)}) and its 95 % "
          "bootstrap interval over episodes, rounded at the interval width's second significant "
          "digit (every number keeping two); a cell without an interval: every episode gave "
          "that value. Collision events are counted over the cell's "
          f"episodes. The full-precision long table: `{csv_name}` beside this report (and the "
          "episodes themselves in `results.parquet` of a sweep, `episodes.csv` of each cell).",
          ""]
    md += [f"- {n}" for n in notes or []]
    if notes:
        md.append("")
    derived = episode_metrics(ep)
    for metric in present(derived, headline=True):
        md += [f"### {metric.heading}", "", metric.note, "",
               md_table(pivot(grids, metric, rows, cols)), ""]
    return md, long
