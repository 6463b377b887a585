"""Sweeps on the smoke scenario: expansion, parallel cells, interrupt + resume, Ray, report."""

from pathlib import Path

import pandas as pd
import pytest

from cosim.errors import UserError
from cosim.jobs.sweep import CELL_MARKER, plan, run_sweep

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
    finished = [p for p in (tmp_path / "cut" / "cells").iterdir() if (p / CELL_MARKER).exists()]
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
    (tmp_path / "pols" / "mha3.pt").write_bytes(b"not a policy")  # fails in its cells only
    out = run_sweep(smoke_scenario(), tmp_path / "sw", options=options(tmp_path / "pols"), jobs=2)
    assert len(out.ran) == 2 and len(out.failed) == 2
    assert all("mha3" in cid for cid in out.failed)
    assert len(list((tmp_path / "sw" / "failures").iterdir())) == 2
    assert len(pd.read_parquet(out.results_path)) == 2


@pytest.mark.processes
@pytest.mark.slow
def test_ray_backend_gives_the_same_table(tmp_path, smoke_policies, smoke_scenario):
    pytest.importorskip("ray")
    # two of the four cells: Ray's start and its workers' imports are most of this test's time
    only = ("method=isha1",)
    local = run_sweep(smoke_scenario(), tmp_path / "local", options=options(smoke_policies), jobs=2,
                      only=only)
    ray_out = run_sweep(smoke_scenario(), tmp_path / "ray", options=options(smoke_policies), jobs=2,
                        backend="ray", only=only)
    assert len(ray_out.ran) == 2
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


def test_policy_dir_is_checked_before_any_cell_runs(tmp_path, smoke_policies, smoke_scenario):
    """A missing --policy-dir, or one without a method's file, is refused up front (naming the
    flag, the folder and the methods), not once per cell after the others ran."""
    out = tmp_path / "sw"
    with pytest.raises(UserError) as info:
        run_sweep(smoke_scenario(), out, options=options(tmp_path / "nowhere"), jobs=1)
    assert str(info.value) == f"--policy-dir: no such folder (got {str(tmp_path / 'nowhere')!r})"
    (tmp_path / "pols").mkdir()
    (tmp_path / "pols" / "isha1.pt").write_bytes((smoke_policies / "isha1.pt").read_bytes())
    with pytest.raises(UserError) as info:
        run_sweep(smoke_scenario(), out, options=options(tmp_path / "pols"), jobs=1)
    assert str(info.value).startswith(f"--policy-dir: {tmp_path / 'pols'} has no policy file "
                                      "for method(s) mha3 (expected <method>.pt; it holds: isha1)")
    assert not out.exists()  # nothing ran, nothing written
    only = run_sweep(smoke_scenario(), out, options=options(tmp_path / "pols"), jobs=1,
                     only=["method=isha1"])  # the cells that need only isha1 run
    assert not only.failed and len(only.ran) == 2


def test_cli_policy_dir_refusal_is_one_line(tmp_path, smoke_policies):
    import contextlib
    import io

    from cosim import cli

    (tmp_path / "pols").mkdir()
    err = io.StringIO()
    with contextlib.redirect_stderr(err):
        code = cli.main(["run", str(ROOT / "scenarios" / "smoke.yaml"), "--out",
                         str(tmp_path / "sw"), "--policy-dir", str(tmp_path / "pols"),
                         "--quiet", "--no-trace"])
    assert code == 2
    line = err.getvalue().strip()
    assert "\n" not in line and line.startswith("cosim run: error: --policy-dir: ")
    assert "has no policy file for method(s) isha1, mha3" in line
    assert not (tmp_path / "sw").exists()


# ------------------------------------------------------------------ resume only what it was made of
def _finished_folder(out, scn, opts):
    """A sweep folder whose every cell is finished, as run_sweep leaves one (no episodes)."""
    import json

    from cosim.atomic import write_json_atomic
    from cosim.jobs.manifest import sweep_manifest

    cells = plan(scn)
    for c in cells:
        folder = out / "cells" / c.cell_id
        folder.mkdir(parents=True)
        (folder / CELL_MARKER).write_text("{}")
        (folder / "manifest.json").write_text(json.dumps(
            {"scenario": c.scenario.model_dump(mode="json", exclude={"sweep"})}))
    listed = [{"cell_id": c.cell_id, "overrides": c.overrides, "finished": True} for c in cells]
    write_json_atomic(out / "manifest.json", sweep_manifest(
        scn, listed, failed={}, options=opts, backend="local", jobs=1, command=None, wall_s=0.0))


def test_resume_refuses_another_configuration_naming_the_keys(tmp_path, smoke_scenario,
                                                              smoke_policies):
    out, opts = tmp_path / "sw", options(smoke_policies)
    _finished_folder(out, smoke_scenario(), opts)
    same = run_sweep(smoke_scenario(), out, options=opts, resume=True)
    assert len(same.skipped) == 4 and not same.ran and not same.failed
    with pytest.raises(UserError, match=r"world\.horizon_s \(4\.0 then, 5\.0 now\)"):
        run_sweep(smoke_scenario(**{"world.horizon_s": 5.0}), out, options=opts, resume=True)
    with pytest.raises(UserError, match=r"--episodes \(1 then, 3 now\)"):
        run_sweep(smoke_scenario(), out, options={**opts, "episodes": 3}, resume=True)
    with pytest.raises(UserError, match=r"sweep\.method \(\[.*\] then, \[\"isha1\"\] now\)"):
        run_sweep(smoke_scenario(**{"sweep.method": ["isha1"]}), out, options=opts, resume=True)
    # without the sweep's manifest (a sweep stopped before it was written), its cells tell
    (out / "manifest.json").unlink()
    with pytest.raises(UserError, match=r"--resume: .* radio\.uplink\.power_dbm \(30\.0 then"):
        run_sweep(smoke_scenario(**{"radio.uplink.power_dbm": 25.0}), out, options=opts,
                  resume=True)


# ------------------------------------------------------------------ dead workers, dead drivers
@pytest.mark.processes
@pytest.mark.slow
def test_a_killed_worker_fails_its_own_cell_only(tmp_path, smoke_policies, smoke_scenario,
                                                  monkeypatch):
    import multiprocessing
    import os
    import signal
    import tempfile

    scratch = tmp_path / "tmp"  # where the sweep's temporary folders go
    scratch.mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(scratch))
    victim = {}

    def kill_the_worker_mid_cell(ev, **kw):
        if ev == "episode" and not victim:  # its cell has a second episode to go
            victim["cell"] = kw["cell_id"]
            (worker,) = multiprocessing.active_children()  # jobs=1: the one worker
            os.kill(worker.pid, signal.SIGKILL)

    scn, opts = smoke_scenario(), options(smoke_policies, episodes=2)
    out = run_sweep(scn, tmp_path / "sw", options=opts, jobs=1, only=["method=isha1"],
                    progress=kill_the_worker_mid_cell)
    assert out.failed == {victim["cell"]: "its worker process died (killed by SIGKILL)"}
    assert len(out.ran) == 1 and victim["cell"] not in out.ran  # a new worker ran the next cell
    assert set(pd.read_parquet(out.results_path)["cell_id"]) == set(out.ran)
    assert (tmp_path / "sw" / "failures" / f"{victim['cell']}.txt").exists()
    assert not list(scratch.iterdir())  # what the killed worker left in its temporary folder too
    again = run_sweep(scn, tmp_path / "sw", options=opts, jobs=1, only=["method=isha1"],
                      resume=True)
    assert again.ran == [victim["cell"]] and again.skipped == out.ran and not again.failed
    assert not (tmp_path / "sw" / "failures" / f"{victim['cell']}.txt").exists()


def _children(pid: int) -> list[int]:
    found = []
    for proc in Path("/proc").iterdir():
        try:
            stat = (proc / "stat").read_text()
        except (OSError, ValueError):
            continue
        if proc.name.isdigit() and int(stat.rsplit(")", 1)[1].split()[1]) == pid:
            found.append(int(proc.name))
    return found


def _alive(pid: int) -> bool:
    try:
        return (Path("/proc") / str(pid) / "stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


def _threads(pid: int) -> int:
    try:
        status = (Path("/proc") / str(pid) / "status").read_text()
    except OSError:
        return 0
    return int(status.split("Threads:")[1].split()[0])


def _until(condition, timeout_s: float):
    import time

    deadline = time.monotonic() + timeout_s
    while not (value := condition()) and time.monotonic() < deadline:
        time.sleep(0.1)
    return value


@pytest.mark.processes
@pytest.mark.slow
@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="reads the process table in /proc")
@pytest.mark.parametrize("signum", ["SIGTERM", "SIGKILL"])
def test_workers_do_not_outlive_their_driver(tmp_path, smoke_policies, signum):
    import json
    import os
    import signal
    import subprocess
    import sys

    out, scratch = tmp_path / "sw", tmp_path / "tmp"
    scratch.mkdir()
    driver = subprocess.Popen(
        [sys.executable, "-m", "cosim.cli", "run", "scenarios/smoke.yaml", "--out", str(out),
         "--jobs", "1", "--episodes", "20", "--policy-dir", str(smoke_policies), "--only",
         "method=isha1", "--set", "world.horizon_s=4", "--no-trace", "--quiet"],
        cwd=ROOT, stderr=subprocess.PIPE, text=True, env={**os.environ, "TMPDIR": str(scratch)})
    children: list[int] = []
    try:
        # the resource tracker, then the worker: wait until the worker is flying its cell (the
        # runtime's threads are up)
        children = _until(lambda: len(_children(driver.pid)) >= 2 and _children(driver.pid), 60)
        assert _until(lambda: max(map(_threads, children)) > 10, 60)
        driver.send_signal(getattr(signal, signum))
        code = driver.wait(30)
        assert children and _until(lambda: not any(map(_alive, children)), 20), children
        assert _until(lambda: not list(scratch.iterdir()), 10), list(scratch.rglob("*"))
    finally:
        for pid in [driver.pid, *children]:
            if _alive(pid):
                os.kill(pid, signal.SIGKILL)
    if signum == "SIGTERM":  # like Ctrl-C: a clean stop, the folder kept for --resume
        err = driver.stderr.read()
        assert code == 143 and "Traceback" not in err and "stopped by SIGTERM" in err, err
        assert json.loads((out / "manifest.json").read_text())["interrupted"] is True
