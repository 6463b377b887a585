"""The report's numbers and pages: rounding to the interval, method x swept-value grids, the
long table beside the report, the HTML's structure and (where a browser is installed) the
page in a real headless browser."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import torch

from cosim import scenario as S
from cosim.jobs.report import write_report
from cosim.jobs.report_browser import NoBrowser, check_page, find_browser
from cosim.jobs.report_html import html_problems, to_html
from cosim.jobs.report_tables import (
    METRICS,
    cell_summary,
    fmt_number,
    headline_md,
    md_table,
    pivot,
    round_ci,
)
from cosim.jobs.run import run_scenario
from cosim.policy import Policy

ROOT = Path(__file__).resolve().parents[1]
METRIC = {m.column: m for m in METRICS}


# ---------------------------------------------------------------------------- rounding
@pytest.mark.parametrize("est, lo, hi, text", [
    (0.001377, 0.0003612, 0.002773, "0.0014 [0.00036, 0.0028]"),  # the example
    (15.19, 15.0, 15.39, "15.19 [15.00, 15.39]"),  # width 0.39: hundredths, zeros kept
    (-2.518, -2.736, -2.33, "-2.52 [-2.74, -2.33]"),
    (0.07484, 0.0689, 0.0811, "0.075 [0.069, 0.081]"),
    (1785.0, 1650.0, 1950.0, "1790 [1650, 1950]"),  # width 300: tens
    (9485.0, 9000.0, 10021.0, "9500 [9000, 10000]"),
    (0.0002796, -0.00511, 0.004453, "0.0003 [-0.0051, 0.0045]"),  # estimate near 0: no finer
    (-0.00001, -0.004, 0.004, "0.0000 [-0.0040, 0.0040]"),  # than its bounds, no "-0.0000"
    (6.116e-05, 0.0, 0.00018, "0.00006 [0, 0.00018]"),  # fixed point, an exact 0 as "0"
    (99.58, 98.75, 100.0, "99.6 [98.8, 100.0]"),
    (100.0, 100.0, 100.0, "100"),  # every episode alike: the value alone
    (0.1, 0.09999999999999998, 0.10000000000000002, "0.100"),  # float noise is no interval
    (0.0, 0.0, 0.0, "0"),
])
def test_round_ci_at_the_intervals_second_significant_digit(est, lo, hi, text):
    assert round_ci(est, lo, hi) == text


def test_round_ci_and_fmt_number_missing_values():
    assert round_ci(math.nan, 0.0, 1.0) == "—"
    assert round_ci(0.5, math.nan, math.nan) == "0.500"
    assert fmt_number(6.116e-05) == "0.0000612" and fmt_number(0.0009158) == "0.000916"
    assert fmt_number(166075.0) == "166000" and fmt_number(math.nan) == "—"


# ---------------------------------------------------------------------------- grids
def _episodes() -> pd.DataFrame:
    """Three methods x three DL powers x 4 episodes with values known by hand: isha1's risk
    is 0.01 * power / 8 in every episode, none's collision events 1 per episode."""
    rows = []
    for method in ("none", "isha1", "vanilla"):  # not the report's order
        for power in (40.0, 24.0, 32.0):
            for e in range(4):
                rows.append({
                    "method": method, "dl_power_dbm": power, "seed": 100 + e, "episode": e,
                    "scenario_seed": 0, "ablation": "perfect",
                    "collision_risk": 0.01 * power / 8 if method == "isha1" else 0.02 * e,
                    "collision_events": 1 if method == "none" else e,
                    "arrived_fraction": 0.75 if e == 0 else 1.0,
                    "travel_time_mean_s": 10.0 + e, "travel_time_max_s": 12.0 + e,
                    "mean_interval_s": 0.1, "stale_ul_fraction": 0.0,
                    "stale_dl_fraction": 0.5 if method != "none" else 0.0,
                    "energy_ul_j": 0.0 if method == "none" else 100.0,
                    "energy_dl_j": 0.0 if method == "none" else power,
                    "energy_flight_j": 40_000.0, "energy_compute_j": 0.0})
    return pd.DataFrame(rows)


def test_pivot_rows_are_methods_and_columns_the_swept_values():
    ep = _episodes()
    long = cell_summary(ep, ["method", "dl_power_dbm"])
    assert len(long) == 9 and set(long["episodes"]) == {4}
    risk = pivot(long, METRIC["collision_risk"], ["method"], ["dl_power_dbm"])
    assert list(risk.columns) == ["method", "24 dBm", "32 dBm", "40 dBm"]
    assert list(risk["method"]) == ["isha1", "vanilla", "none"]  # paper order, none last
    isha1 = risk.iloc[0]
    assert (isha1["24 dBm"], isha1["32 dBm"], isha1["40 dBm"]) == ("0.0300", "0.0400", "0.0500")
    events = pivot(long, METRIC["collision_events"], ["method"], ["dl_power_dbm"])
    assert list(events.iloc[2])[1:] == ["4", "4", "4"]  # none: 1 per episode, counted
    assert list(events.iloc[0])[1:] == ["6", "6", "6"]  # 0 + 1 + 2 + 3
    stale = pivot(long, METRIC["stale_dl_pct"], ["method"], ["dl_power_dbm"])
    assert stale.iloc[0]["32 dBm"] == "50.0" and stale.iloc[2]["32 dBm"] == "0"  # per cent
    energy = pivot(long, METRIC["energy_radio_j"], ["method"], ["dl_power_dbm"])
    assert energy.iloc[1]["40 dBm"] == "140" and energy.iloc[2]["40 dBm"] == "0"
    mission = long.set_index(["method", "dl_power_dbm"]).loc[("isha1", 24.0)]
    assert mission["energy_mission_kj"] == pytest.approx(40.124)  # flight + radio, in kJ
    arrived = long.set_index(["method", "dl_power_dbm"]).loc[("none", 24.0)]
    assert arrived["arrived_pct"] == pytest.approx(93.75)
    assert 75.0 <= arrived["arrived_pct_lo"] < 93.75 < arrived["arrived_pct_hi"] <= 100.0


def test_headline_has_one_grid_per_metric_and_ablations_as_rows():
    ep = _episodes()
    zero = ep[ep["method"] == "isha1"].assign(ablation="zero")
    ep = pd.concat([ep, zero], ignore_index=True)
    md, long = headline_md(ep, ["dl_power_dbm"])
    text = "\n".join(md)
    for title in ("Collision risk", "Collision events (count)", "Arrived (% of UAVs)",
                  "Travel time (s)", "Stale DL (% of messages)", "Radio energy (J per mission)",
                  "Mission energy (kJ per mission)"):
        assert f"### {title}" in text
    assert "| method / ablation | 24 dBm | 32 dBm | 40 dBm |" in text
    assert "|---|---:|---:|---:|" in text  # numbers right-aligned
    rows = [ln.split(" | ")[0] for ln in text.splitlines() if ln.startswith("| isha1")
            or ln.startswith("| none")]
    assert rows[:3] == ["| isha1, perfect", "| isha1, zero", "| none, perfect"]
    assert len(long) == 12 and "collision_risk_lo" in long.columns  # the long table, full


def test_md_table_aligns_numbers_only():
    df = pd.DataFrame({"method": ["a"], "x": ["0.1 [0, 0.2]"], "note": ["—"], "y": ["**-1**"]})
    assert md_table(df).splitlines()[1] == "|---|---:|---:|---:|"


# ---------------------------------------------------------------------------- a real report
@pytest.fixture(scope="module")
def small_sweep(tmp_path_factory) -> Path:
    """A sweep folder of real runs (batched engine, smoke scenario, untrained policies):
    isha1 and none at two DL powers, 3 episodes each."""
    torch.set_num_threads(1)
    root = tmp_path_factory.mktemp("sweep")
    pols = tmp_path_factory.mktemp("pols")
    for method in ("isha1", "none"):
        Policy.fresh(method, 3, seed=1).save(pols / f"{method}.pt")
        for power in (10, 30):
            scn = S.load(ROOT / "scenarios" / "smoke.yaml",
                         ["world.horizon_s=4", f"method={method}",
                          f"radio.downlink.power_dbm={power}"])
            run_scenario(scn, root / "cells" / f"{method}_{power}", episodes=3,
                         policy_path=str(pols / f"{method}.pt"), trace=False, progress=False,
                         engine="batched")
    write_report(root)
    return root


def test_report_headline_grid_and_long_csv_from_real_runs(small_sweep):
    text = (small_sweep / "report.md").read_text()
    head = text[text.index("## Headline"):]
    assert "| method | 10 dBm | 30 dBm |" in head
    risk = head[head.index("### Collision risk"):head.index("### Collision events")]
    assert [ln.split(" | ")[0] for ln in risk.splitlines() if ln.startswith("| ")][1:] == \
        ["| isha1", "| none"]
    long = pd.read_csv(small_sweep / "report.csv")
    assert sorted(zip(long["method"], long["dl_power_dbm"], strict=True)) == [
        ("isha1", 10.0), ("isha1", 30.0), ("none", 10.0), ("none", 30.0)]
    ep = pd.concat([pd.read_csv(p) for p in sorted(small_sweep.glob("cells/*/episodes.csv"))])
    mean = ep[(ep["method"] == "isha1") & (ep["dl_power_dbm"] == 10)]["travel_time_mean_s"]
    row = long[(long["method"] == "isha1") & (long["dl_power_dbm"] == 10)].iloc[0]
    assert row["travel_time_mean_s"] == pytest.approx(mean.mean())  # full precision
    assert int(row["collision_events"]) == int(
        ep[(ep["method"] == "isha1") & (ep["dl_power_dbm"] == 10)]["collision_events"].sum())


def test_report_html_is_well_formed_and_fits_the_page(small_sweep):
    page = (small_sweep / "report.html").read_text()
    assert html_problems(page) == []
    assert page.count('<div class="tw"><table>') == page.count("<table>") >= 7
    assert '<td class="n">' in page and 'class="ci"' in page
    # a 12-column grid of long intervals is caught as too wide for the page
    wide = pd.DataFrame({"method": ["isha1"], **{f"{p} dBm": ["0.00123 [0.000456, 0.00789]"]
                                                 for p in range(0, 48, 4)}})
    problems = html_problems(to_html(md_table(wide), small_sweep))
    assert len(problems) == 1 and "px wide" in problems[0]
    ragged = "<table><tr><th>a</th><th>b</th></tr><tr><td>1</td></tr></table>"
    assert html_problems(ragged) == ["table 0: rows of [1, 2] cells"]


def _browser_or_skip() -> str:
    try:
        return find_browser()
    except NoBrowser as exc:
        pytest.skip(f"the real-browser check needs Chromium: {exc}")


def test_report_in_a_real_headless_browser(small_sweep, tmp_path):
    _browser_or_skip()
    res = check_page(small_sweep / "report.html", tmp_path / "shot.png", width=1280)
    assert res["viewport"] == 1280 and not res["page_overflows"], res
    assert res["overflowing"] == [] and len(res["tables"]) >= 7
    assert all(w > 0 for w in res["images"])  # every inlined figure decoded
    png = Path(res["screenshot"])
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 20_000
    # and the check does see an overflow: a 24-column grid of intervals scrolls in its box
    wide = pd.DataFrame({"method": ["isha1"], **{f"{p} dBm": ["0.00123 [0.000456, 0.00789]"]
                                                 for p in range(0, 96, 4)}})
    (tmp_path / "wide.html").write_text(to_html(md_table(wide), tmp_path))
    res = check_page(tmp_path / "wide.html", width=1280)
    assert [t["index"] for t in res["overflowing"]] == [0] and not res["page_overflows"]
    assert res["overflowing"][0]["width"] > res["overflowing"][0]["box"]


def test_bootstrap_interval_of_a_cell_is_over_its_episodes():
    ep = _episodes()
    ep = ep[(ep["method"] == "vanilla") & (ep["dl_power_dbm"] == 24.0)]
    row = cell_summary(ep, ["method", "dl_power_dbm"]).iloc[0]
    assert row["collision_risk"] == pytest.approx(np.mean([0.0, 0.02, 0.04, 0.06]))
    assert 0.0 <= row["collision_risk_lo"] < row["collision_risk"] < row["collision_risk_hi"]


def test_value_tables_round_to_their_intervals_and_bold_detectable_differences():
    from cosim.jobs.value import value_table, vs_none_table

    def summary(risk):
        return {"collision_risk": risk, "collision_risk_ci95": [risk - 0.0012, risk + 0.0013],
                "arrived_fraction": 0.9725, "arrived_fraction_ci95": [0.9631, 0.9819],
                "travel_time_mean_s": 15.19, "travel_time_mean_ci95": [15.0, 15.39]}

    d = {"collision_risk": 0.02986, "collision_risk_ci95": [0.02396, 0.03607],
         "arrived_fraction": 0.0025, "arrived_fraction_ci95": [-0.0075, 0.0125],
         "travel_time_mean": -2.518, "travel_time_mean_ci95": [-2.715, -2.33],
         "collision_risk_ratio": 1.5789}
    value = {"methods": {"isha1": {"perfect": summary(0.05157), "zero": summary(0.08142)}},
             "paired": {"isha1": {"zero": d}}, "vs_none": {"isha1": d}}
    zero = value_table(value).iloc[1]
    assert zero["collision risk"] == "0.0814 [0.0802, 0.0827]"
    assert zero["arrived (%)"] == "97.2 [96.3, 98.2]"  # a rate in per cent
    assert zero["Δ risk vs perfect"] == "**0.030 [0.024, 0.036]**"  # excludes 0: bold
    assert zero["Δ arrived (pp) vs perfect"] == "0.25 [-0.75, 1.2]"  # contains 0: plain
    none = vs_none_table(value).iloc[0]
    assert none["risk ratio to none"] == "1.6" and none["Δ travel (s) vs none"].startswith("**")


def test_a_second_swept_key_goes_to_the_rows_not_the_columns():
    ep = _episodes()
    ep = pd.concat([ep.assign(bandwidth_hz=10e6), ep.assign(bandwidth_hz=5e6)])
    md, long = headline_md(ep, ["dl_power_dbm", "bandwidth_hz"])
    text = "\n".join(md)
    assert "| method / bandwidth | 24 dBm | 32 dBm | 40 dBm |" in text
    risk = text[text.index("### Collision risk"):text.index("### Collision events")]
    labels = [ln.split(" | ")[0] for ln in risk.splitlines() if ln.startswith("| ")][1:]
    assert labels == ["| isha1, 5 MHz", "| isha1, 10 MHz", "| vanilla, 5 MHz",
                      "| vanilla, 10 MHz", "| none, 5 MHz", "| none, 10 MHz"]
    assert len(long) == 18
