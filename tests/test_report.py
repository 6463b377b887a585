"""`cosim report` figures and tables from a real (small) sweep and real networks."""

from pathlib import Path

import pandas as pd
import pytest

from cosim import scenario as S
from cosim.policy import Policy
from cosim.report import clustered_rollout, seed_bands, write_report
from cosim.sweep import run_sweep
from cosim.table import table1

ROOT = Path(__file__).resolve().parents[1]


def test_seed_bands_by_hand():
    df = pd.DataFrame({"method": ["a"] * 4, "x": [1, 1, 1, 1], "seed": [0, 0, 1, 2],
                       "y": [1.0, 3.0, 4.0, 6.0]})
    # per-seed means 2, 4, 6 -> mean 4, sd 2, half-width t(2) * 2 / sqrt(3) = 4.303 * 1.1547
    b = seed_bands(df, "x", "y").iloc[0]
    assert b["mean"] == pytest.approx(4.0) and b["seeds"] == 3
    assert b["hi"] - b["mean"] == pytest.approx(4.303 * 2 / 3**0.5, rel=1e-4)


def test_report_writes_every_figure(tmp_path):
    pols = tmp_path / "pols"
    pols.mkdir()
    for method in ("isha1", "mha3"):
        Policy.fresh(method, 3, seed=1).save(pols / f"{method}.pt")
    data = S.parse_yaml((ROOT / "scenarios" / "smoke.yaml").read_text())
    data = S.apply_overrides(data, {"world.horizon_s": 4.0, "sweep.seed": [0, 1]})
    scn = S.from_dict(data)
    out = run_sweep(scn, tmp_path / "sw", jobs=2, options={
        "episodes": 1, "policy_dir": str(pols), "trace": False, "runtime": {}})
    assert not out.failed
    paper = S.load(ROOT / "scenarios" / "paper.yaml", ["world.horizon_s=20"])
    rollouts = {m: clustered_rollout(paper, Policy.fresh(m, 4, seed=0))
                for m in ("isha3", "mha3", "vanilla")}
    logs = {m: pd.DataFrame({"episode": range(30), "reward": range(30),
                             "collision_risk": [0.1] * 30}) for m in ("isha3", "mha3")}
    md = write_report(tmp_path / "sw", training_logs=logs, rollouts=rollouts, scenario=paper,
                      table1=table1())
    text = md.read_text()
    for name in ("fig6_vs_dl_power_dbm", "fig4_training", "fig5_trajectories", "fig3_attention",
                 "latency_cdf", "staleness"):
        png = tmp_path / "sw" / "report" / f"{name}.png"
        assert png.exists() and png.stat().st_size > 10_000, name
        assert f"report/{name}.png" in text
    assert "| isha3 | 166075 | 63504 | 8064 | 8064 |" in text
    html = (tmp_path / "sw" / "report.html").read_text()
    assert html.count("data:image/png;base64,") == 6
    snap = rollouts["isha3"]["snapshot"]
    assert snap["scores"].shape == (3, 4) and abs(snap["scores"].sum(axis=1) - 1).max() < 1e-5
    assert rollouts["vanilla"]["snapshot"] is None
