"""Sweeps on the smoke scenario: expansion, parallel cells, interrupt + resume, Ray, report."""

from pathlib import Path

import pandas as pd
import pytest

from cosim.errors import UserError
from cosim.jobs.sweep import plan, run_sweep

ROOT = Path(__file__).resolve().parents[1]
# Columns that measure the wall clock, not the simulation: they differ run to run.
WALL_COLUMNS = ["wall_s"]


def options(policy_dir, **kw):
    return {"episodes": 1, "policy_dir": str(policy_dir), "trace": False, "runtime": {}, **kw}


def comparable(path):
    df = pd.read_parquet(path).drop(columns=WALL_COLUMNS)
    return df.sort_values("cell_id").reset_index(drop=True)


def test_plan_counts_filters_and_errors(smoke_scenario):
    scn = smoke_scenario()
    assert len(plan(scn)) == 4
    assert len(plan(scn, no_sweep=True)) == 1 and plan(scn, no_sweep=True)[0].overrides == {}
    kept = plan(scn, only=["method=mha3"])
    assert [c.overrides["method"] for c in kept] == ["mha3", "mha3"]
    assert len(plan(scn, only=["method=mha3", "radio.downlink.power_dbm=30"])) == 1
    assert len({c.cell_id for c in plan(scn)}) == 4
    with pytest.raises(UserError, match="--only seed: not a swept key"):
        plan(scn, only=["seed=1"])
    with pytest.raises(UserError, match="--only: matches no cell"):
        plan(scn, only=["method=vanilla"])


@pytest.mark.processes
@pytest.mark.slow
def test_two_jobs_make_the_combined_table(tmp_path, smoke_policies, smoke_scenario):
    events = []
    out = run_sweep(smoke_scenario(), tmp_path / "sw", options=options(smoke_policies), jobs=2,
                    progress=lambda ev, **kw: events.append(ev))
    assert not out.failed and len(out.ran) == 4
    table = pd.read_parquet(out.results_path)
    assert len(table) == 4
    assert set(table["method"]) == {"isha1", "mha3"}
    assert sorted(table["radio.downlink.power_dbm"]) == [10, 10, 30, 30]
    assert (table["dl_power_dbm"] == table["radio.downlink.power_dbm"]).all()
    assert events.count("cell") == 4 and events.count("episode") == 4
    assert (tmp_path / "sw" / "manifest.json").exists()
    # A second run into the same folder without --resume is refused, nothing is touched.
    with pytest.raises(ValueError, match="--resume"):
        run_sweep(smoke_scenario(), tmp_path / "sw", options=options(smoke_policies))


@pytest.mark.processes
@pytest.mark.slow
def test_interrupted_sweep_resumes_to_the_same_table(tmp_path, smoke_policies, smoke_scenario):
    full = run_sweep(smoke_scenario(), tmp_path / "full", options=options(smoke_policies), jobs=1)

    class Stop(KeyboardInterrupt):
        pass

    def stop_after_first_cell(ev, **kw):
        if ev == "cell":
            raise Stop

    with pytest.raises(Stop):
        run_sweep(smoke_scenario(), tmp_path / "cut", options=options(smoke_policies), jobs=1,
                  progress=stop_after_first_cell)
    finished = [p for p in (tmp_path / "cut" / "cells").iterdir() if (p / "cell.json").exists()]
    assert len(finished) == 1  # the finished cell survived the interrupt
    again = run_sweep(smoke_scenario(), tmp_path / "cut", options=options(smoke_policies), jobs=1,
                      resume=True)
    assert again.skipped == [finished[0].name] and len(again.ran) == 3
    pd.testing.assert_frame_equal(comparable(full.results_path), comparable(again.results_path))


@pytest.mark.processes
@pytest.mark.slow
def test_a_failing_cell_does_not_stop_the_others(tmp_path, smoke_policies, smoke_scenario):
    (tmp_path / "pols").mkdir()
    (tmp_path / "pols" / "isha1.pt").write_bytes((smoke_policies / "isha1.pt").read_bytes())
    out = run_sweep(smoke_scenario(), tmp_path / "sw", options=options(tmp_path / "pols"), jobs=2)
    assert len(out.ran) == 2 and len(out.failed) == 2  # no mha3 policy there
    assert all("mha3" in cid for cid in out.failed)
    assert len(list((tmp_path / "sw" / "failures").iterdir())) == 2
    assert len(pd.read_parquet(out.results_path)) == 2


@pytest.mark.processes
@pytest.mark.slow
def test_ray_backend_gives_the_same_table(tmp_path, smoke_policies, smoke_scenario):
    pytest.importorskip("ray")
    local = run_sweep(smoke_scenario(), tmp_path / "local", options=options(smoke_policies), jobs=2)
    ray_out = run_sweep(smoke_scenario(), tmp_path / "ray", options=options(smoke_policies), jobs=2,
                        backend="ray")
    assert not ray_out.failed
    pd.testing.assert_frame_equal(comparable(local.results_path), comparable(ray_out.results_path))


@pytest.mark.processes
@pytest.mark.slow
def test_cli_sweep_bad_keys_exit_2_and_full_run(tmp_path, smoke_policies):
    import subprocess
    import sys

    def cosim(*args):
        return subprocess.run([sys.executable, "-m", "cosim.cli", *args], capture_output=True,
                              text=True, cwd=ROOT)

    bad = cosim("run", "scenarios/smoke.yaml", "--out", str(tmp_path / "x"), "--only", "seed=1")
    assert bad.returncode == 2 and "--only seed: not a swept key" in bad.stderr
    bad = cosim("run", "scenarios/smoke.yaml", "--out", str(tmp_path / "x"),
                "--set", "sweep.radio.downlink.pwr=[1]")
    assert bad.returncode == 2 and "sweep.radio.downlink.pwr: unknown key" in bad.stderr
    assert "Traceback" not in bad.stderr and not (tmp_path / "x" / "cells").exists()
    ok = cosim("run", "scenarios/smoke.yaml", "--out", str(tmp_path / "sw"), "--episodes", "1",
               "--policy-dir", str(smoke_policies), "--set", "world.horizon_s=4", "--jobs", "2",
               "--quiet", "--no-trace", "--only", "method=isha1")
    assert ok.returncode == 0, ok.stderr
    assert "2 cell(s): 2 ran" in ok.stdout and (tmp_path / "sw" / "report.md").exists()
    again = cosim("run", "scenarios/smoke.yaml", "--out", str(tmp_path / "sw"), "--episodes", "1",
                  "--policy-dir", str(smoke_policies), "--set", "world.horizon_s=4", "--quiet",
                  "--no-trace", "--resume")
    assert again.returncode == 0, again.stderr
    assert "4 cell(s): 2 ran, 2 already finished" in again.stdout
