"""The second bad-input audit: data loss, hangs and exit codes in what was added after the first.

Each test names the case it holds; every one failed on the code before its fix. Commands run
through the real CLI (in process, or as a subprocess where a signal, a race or a hang is the
point), on the smoke scenario with one short episode.
"""

from __future__ import annotations

import json
import os
import resource
import signal
import subprocess
import sys
import time

import pandas as pd
import pytest
from conftest import signal_a_long_run

from cosim import scenario as S
from cosim.cli import main
from cosim.errors import UserError

SMOKE = str(S.builtin_path("smoke"))
QUICK = ["--quiet", "--no-sweep", "--episodes", "1", "--transport", "direct", "--no-trace"]


@pytest.fixture
def policy_file(smoke_policies):
    return str(smoke_policies / "isha1.pt")


def _finished_run(folder, **manifest):
    """A folder as a finished `cosim run` leaves it (its files' bytes returned)."""
    folder.mkdir(parents=True)
    (folder / "manifest.json").write_text(json.dumps({"tool": "uav-cosim run", **manifest}))
    (folder / "episodes.csv").write_text("episode,method\n0,isha1\n")
    (folder / "complete.json").write_text('{"complete": true}')
    return _snapshot(folder)


def _snapshot(folder):
    return {str(p.relative_to(folder)): p.read_bytes()
            for p in sorted(folder.rglob("*")) if p.is_file()}


def _cli(*args, timeout=120, memory_gib=None, **kw):
    """`python -m cosim.cli ARGS` as a user would start it; a hang or a runaway allocation
    ends as a failed test (timeout, address-space limit), not a stuck suite."""
    def limit():
        if memory_gib is not None:
            cap = int(memory_gib * 1024 ** 3)
            resource.setrlimit(resource.RLIMIT_AS, (cap, cap))

    try:
        return subprocess.run([sys.executable, "-m", "cosim.cli", *args], capture_output=True,
                              text=True, timeout=timeout, preexec_fn=limit, **kw)
    except subprocess.TimeoutExpired:
        pytest.fail(f"cosim {' '.join(args)} did not end within {timeout} s")


def _one_line_error(err: str, *needles: str) -> None:
    line = err.strip()
    assert "Traceback" not in err and "\n" not in line, err
    for needle in needles:
        assert needle in line, (needle, line)


# ============================================================================ data loss
def test_force_never_deletes_a_file_that_is_not_a_uav_cosim_output(tmp_path, policy_file,
                                                                     capsys):
    """--force used to delete any folder with a cells/ subfolder (a thesis.tex beside it went
    with it), and any folder with a run's manifest, whatever else it held."""
    for name, make in (("sweepish", lambda d: (d / "cells").mkdir()),
                       ("run", lambda d: (d / "manifest.json").write_text(
                           json.dumps({"tool": "uav-cosim run"})))):
        out = tmp_path / name
        out.mkdir()
        make(out)
        (out / "thesis.tex").write_text("\\chapter{keep me}")
        before = _snapshot(out)
        rc = main(["run", SMOKE, "--out", str(out), "--policy", policy_file, "--force", *QUICK])
        assert rc == 2
        _one_line_error(capsys.readouterr().err, "--out", "thesis.tex")
        assert _snapshot(out) == before and (out / "cells").exists() == (name == "sweepish")


@pytest.mark.parametrize("stop", [OSError(28, "No space left on device"), KeyboardInterrupt()])
def test_a_forced_run_that_does_not_finish_leaves_the_earlier_one_whole(tmp_path, policy_file,
                                                                         stop):
    """--force emptied the folder first: a run that then failed (or was stopped) left neither
    the earlier run nor a finished new one. The earlier one is now replaced only once the new
    run has finished, and put back whole otherwise."""
    from cosim.jobs.run import run_scenario
    from cosim.runtime import RuntimeOptions

    out = tmp_path / "run"
    before = _finished_run(out)

    def fail(info):
        if info.episode == 1:
            raise stop

    with pytest.raises(type(stop)):
        run_scenario(S.load(SMOKE), out, episodes=3, policy_path=policy_file, progress=False,
                     trace=False, options=RuntimeOptions(transport="direct"), on_round=fail,
                     force=True)
    assert _snapshot(out) == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run"]  # nothing left beside it


def test_force_replaces_an_earlier_run_once_the_new_one_finished(tmp_path, policy_file):
    out = tmp_path / "run"
    _finished_run(out, note="old")
    assert main(["run", SMOKE, "--out", str(out), "--policy", policy_file, "--force",
                 *QUICK]) == 0
    assert json.loads((out / "manifest.json").read_text()).get("note") is None
    assert (out / "complete.json").exists() and len(pd.read_csv(out / "episodes.csv")) == 1
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run"]


def test_force_out_dot_never_replaces_the_folder_it_stands_in(tmp_path, policy_file,
                                                             monkeypatch, capsys):
    out = tmp_path / "run"
    before = _finished_run(out)
    for where, arg in ((out, "."), (out / "traces", "..")):
        where.mkdir(exist_ok=True)
        monkeypatch.chdir(where)
        assert main(["run", SMOKE, "--out", arg, "--policy", policy_file, "--force",
                     *QUICK]) == 2
        _one_line_error(capsys.readouterr().err, "--out", "current folder")
    (out / "traces").rmdir()
    assert _snapshot(out) == before


def test_train_never_writes_into_a_run_folder(tmp_path, capsys):
    """`cosim train --out <a finished run>` overwrote its episodes.csv and manifest.json and
    left complete.json (then `cosim report` failed with a KeyError)."""
    out = tmp_path / "run"
    before = _finished_run(out)
    rc = main(["train", SMOKE, "--out", str(out), "--episodes", "1", "--set",
               "training.n_envs=1", "--set", "world.horizon_s=1"])
    assert rc == 2
    _one_line_error(capsys.readouterr().err, "--out", "an earlier run")
    assert _snapshot(out) == before
    foreign = tmp_path / "mine"  # files of the training's names that no training wrote
    foreign.mkdir()
    (foreign / "episodes.csv").write_text("my,own\n1,2\n")
    assert main(["train", SMOKE, "--out", str(foreign), "--episodes", "1"]) == 2
    _one_line_error(capsys.readouterr().err, "--out", "episodes.csv")
    assert (foreign / "episodes.csv").read_text() == "my,own\n1,2\n"


def _finished_sweep(out, scn, opts, policies=None):
    """A sweep folder whose every cell is finished with one episode row, as run_sweep leaves
    one; each cell's manifest records the sha256 of the policy file it flew."""
    from cosim.atomic import write_json_atomic
    from cosim.jobs.manifest import file_sha256, sweep_manifest
    from cosim.jobs.sweep import CELL_MARKER, plan

    cells = plan(scn)
    for c in cells:
        folder = out / "cells" / c.cell_id
        folder.mkdir(parents=True)
        policy = {} if policies is None else {
            "path": str(policies / f"{c.scenario.method}.pt"),
            "sha256": file_sha256(policies / f"{c.scenario.method}.pt")}
        (folder / "manifest.json").write_text(json.dumps(
            {"tool": "uav-cosim run", "policy": policy,
             "scenario": c.scenario.model_dump(mode="json", exclude={"sweep"})}))
        pd.DataFrame([{"episode": 0, "method": c.scenario.method,
                       "dl_power_dbm": c.scenario.radio.downlink.power_dbm, "wall_s": 0.0}]
                     ).to_csv(folder / "episodes.csv", index=False)
        (folder / CELL_MARKER).write_text("{}")
    listed = [{"cell_id": c.cell_id, "overrides": c.overrides, "finished": True} for c in cells]
    write_json_atomic(out / "manifest.json", sweep_manifest(
        scn, listed, failed={}, options=opts, backend="local", jobs=1, command=None, wall_s=0.0))
    return cells


def _sweep_options(policy_dir):
    return {"episodes": 1, "policy_dir": str(policy_dir), "trace": False, "runtime": {}}


def test_resume_refuses_a_retrained_policy_file(tmp_path, smoke_scenario):
    """--resume compared the policy path only: a file retrained in place mixed cells of the
    old and the new policy. The sha256 each cell's manifest records is compared now."""
    from cosim.jobs.sweep import run_sweep
    from cosim.policy import Policy

    policies = tmp_path / "policies"
    policies.mkdir()
    for m in ("isha1", "mha3"):
        Policy.fresh(m, 3, seed=1).save(policies / f"{m}.pt")
    out, opts = tmp_path / "sw", _sweep_options(policies)
    _finished_sweep(out, smoke_scenario(), opts, policies)
    same = run_sweep(smoke_scenario(), out, options=opts, resume=True)
    assert len(same.skipped) == 4
    Policy.fresh("mha3", 3, seed=2).save(policies / "mha3.pt")  # retrained, same path
    with pytest.raises(UserError, match=r"--resume: .*--policy-dir .*mha3\.pt.*sha256"):
        run_sweep(smoke_scenario(), out, options=opts, resume=True)


def test_resume_with_a_narrower_only_keeps_every_finished_cell(tmp_path, smoke_scenario,
                                                              smoke_policies):
    """--resume --only KEY=VALUE rebuilt results.parquet (and the manifest's cell list) from
    the filtered cells alone: the other finished cells vanished from them."""
    from cosim.jobs.sweep import run_sweep

    out, opts = tmp_path / "sw", _sweep_options(smoke_policies)
    _finished_sweep(out, smoke_scenario(), opts)
    assert len(pd.read_parquet(run_sweep(smoke_scenario(), out, options=opts,
                                         resume=True).results_path)) == 4
    narrow = run_sweep(smoke_scenario(), out, options=opts, resume=True, only=["method=mha3"])
    assert len(pd.read_parquet(narrow.results_path)) == 4
    cells = json.loads((out / "manifest.json").read_text())["cells"]
    assert len(cells) == 4 and all(c["finished"] for c in cells)


def test_two_runs_into_one_new_folder_the_second_is_refused(tmp_path, policy_file,
                                                             monkeypatch):
    """Two `cosim run` into one new folder both exited 0 and one run was silently lost: the
    second, started while the first held the folder but had written nothing yet, saw it
    empty. The folder is claimed with an exclusive lock now."""
    import cosim.jobs.run as run_mod

    out = tmp_path / "new"
    second = {}

    class Racing(run_mod.RunProgress):  # the first run, between its claim and its first file
        def __enter__(self):
            if not second:
                proc = _cli("run", SMOKE, "--out", str(out), "--policy", policy_file, *QUICK)
                second.update(rc=proc.returncode, err=proc.stderr)
            return super().__enter__()

    monkeypatch.setattr(run_mod, "RunProgress", Racing)
    assert main(["run", SMOKE, "--out", str(out), "--policy", policy_file, *QUICK]) == 0
    assert second["rc"] == 2, second["err"]
    _one_line_error(second["err"], "--out", "another cosim command")
    assert (out / "complete.json").exists()
    assert sorted(p.name for p in out.iterdir() if p.name.startswith("."))== []  # no lock left


def test_claim_is_exclusive_while_held(tmp_path):
    from cosim.jobs.outdir import claimed_output_folder

    out = tmp_path / "new"
    with claimed_output_folder(out) as got:
        assert got == out
        with pytest.raises(UserError, match="another cosim command"):
            with claimed_output_folder(out):
                pass
    with claimed_output_folder(out):  # released: an empty folder again
        pass


# ============================================================================ hangs, memory
def test_evaluate_refuses_more_episodes_than_one_batch_holds():
    """`cosim evaluate --episodes 1000000000` allocated until the kernel killed it."""
    proc = _cli("evaluate", SMOKE, "--episodes", "1000000000", memory_gib=4, timeout=90)
    assert proc.returncode == 2, proc.stderr[-2000:]
    _one_line_error(proc.stderr, "--episodes", "1000000000", "at most")
    proc = _cli("evaluate", SMOKE, "--set", "evaluation.episodes=1000000000", memory_gib=4,
                timeout=90)
    assert proc.returncode == 2, proc.stderr[-2000:]
    _one_line_error(proc.stderr, "evaluation.episodes", "at most")


def test_run_batched_refuses_more_episodes_than_one_batch_holds(policy_file, tmp_path):
    proc = _cli("run", SMOKE, "--no-sweep", "--engine", "batched", "--episodes", "1000000000",
                "--out", str(tmp_path / "b"), "--policy", policy_file, "--quiet",
                memory_gib=4, timeout=90)
    assert proc.returncode == 2, proc.stderr[-2000:]
    _one_line_error(proc.stderr, "--episodes", "at most")
    assert not (tmp_path / "b").exists()


def test_report_refuses_value_episodes_beyond_one_batch(tmp_path):
    out = tmp_path / "run"
    _finished_run(out)
    proc = _cli("report", str(out), "--value-episodes", "1000000000", memory_gib=4, timeout=90)
    assert proc.returncode == 2, proc.stderr[-2000:]
    _one_line_error(proc.stderr, "--value-episodes", "at most")


def test_threads_beyond_the_cpus_are_refused(tmp_path, capsys):
    """--threads 100000 segfaulted and --threads 5000 ignored SIGTERM (thousands of torch
    threads); --episodes 0 would be refused next, so nothing runs either way."""
    import torch

    from cosim.jobs.train import set_threads

    before = torch.get_num_threads()
    try:
        with pytest.raises(UserError, match="--threads: must be at most"):
            set_threads(5000)
    finally:
        torch.set_num_threads(before)
    assert torch.get_num_threads() == before
    for argv in (["evaluate", SMOKE, "--threads", "100000", "--episodes", "0"],
                 ["train", SMOKE, "--out", str(tmp_path / "t"), "--threads", "5000",
                  "--episodes", "0"]):
        assert main(argv) == 2
        _one_line_error(capsys.readouterr().err, "--threads", "at most")
    assert not (tmp_path / "t").exists()


def test_a_sweep_of_many_cells_sorts_finished_from_todo_in_linear_time(tmp_path, monkeypatch,
                                                                        smoke_scenario):
    """run_sweep found the finished cells with a list membership test per cell: quadratic, a
    15 min stall at the promised 10^5 cells. Four times the cells must cost about four times
    the time, not sixteen (a ratio, so that a loaded machine slows both sizes alike), and
    30 000 cells well under a minute."""
    import cosim.jobs.sweep as sweep_mod

    scn = smoke_scenario()
    monkeypatch.setattr(sweep_mod, "_run_cells", lambda *a, **k: None)

    def sweep(n: int) -> float:
        many = [sweep_mod.Cell(i, {"seed": i}, scn) for i in range(n)]
        monkeypatch.setattr(sweep_mod, "plan", lambda *a, **k: many)
        monkeypatch.setattr(sweep_mod, "every_cell", lambda *a, **k: many, raising=False)
        t0 = time.perf_counter()
        outcome = sweep_mod.run_sweep(scn, tmp_path / f"sw{n}", options={
            "episodes": 1, "trace": False, "runtime": {}})
        assert len(outcome.cells) == n and outcome.skipped == []
        return time.perf_counter() - t0

    small, large = sweep(7_500), sweep(30_000)
    assert large < 8 * small + 1.0, (small, large)
    assert large < 60, large


@pytest.mark.parametrize("what", ["scenario", "policy", "compare-policy"])
def test_a_fifo_is_refused_instead_of_read_for_ever(tmp_path, what):
    fifo = tmp_path / "input.fifo"
    os.mkfifo(fifo)
    args = {"scenario": ["validate", str(fifo)],
            "policy": ["evaluate", SMOKE, "--policy", str(fifo), "--episodes", "1"],
            "compare-policy": ["evaluate", SMOKE, "--compare-policy", str(fifo),
                               "--episodes", "1"]}[what]
    proc = _cli(*args, timeout=60)
    assert proc.returncode == 2, proc.stderr[-2000:]
    _one_line_error(proc.stderr, str(fifo), "not a regular file")


def test_table_refuses_more_uavs_than_a_scenario_may_have(capsys):
    for n in ("100000", "4097"):
        assert main(["table", "--num-uavs", n]) == 2
        _one_line_error(capsys.readouterr().err, "--num-uavs", "at most 4096")


# ============================================================================ exits
def test_a_single_run_stopped_by_sigterm_exits_143(tmp_path, policy_file):
    out = tmp_path / "run"
    returncode, err = signal_a_long_run(SMOKE, out, policy_file, signal.SIGTERM, 0.3)
    assert returncode == 143, err
    assert "stopped by SIGTERM" in err and (out / "episodes.csv").exists()


def test_report_on_a_partial_sweep_names_the_missing_cells(tmp_path, smoke_scenario,
                                                           smoke_policies, capsys):
    out = tmp_path / "sw"
    cells = _finished_sweep(out, smoke_scenario(), _sweep_options(smoke_policies))
    real = tmp_path / "real"  # a real cell's files, so that the report has what it reads
    assert main(["run", SMOKE, "--out", str(real), "--policy", str(smoke_policies / "isha1.pt"),
                 *QUICK]) == 0
    import shutil

    for c in cells:
        shutil.rmtree(out / "cells" / c.cell_id)
    shutil.copytree(real, out / "cells" / cells[0].cell_id)
    failures = out / "failures"
    failures.mkdir()
    (failures / f"{cells[1].cell_id}.txt").write_text("boom")
    man = json.loads((out / "manifest.json").read_text())
    man["failed"] = {cells[1].cell_id: "RuntimeError: boom"}
    (out / "manifest.json").write_text(json.dumps(man))
    assert main(["report", str(out), "--no-rollouts"]) == 0
    err = capsys.readouterr().err
    assert "1 of 4 cells" in err and cells[1].cell_id in err and "--resume" in err
    md = (out / "report.md").read_text()
    assert "1 of 4 cells" in md and cells[3].cell_id in md


# ============================================================================ careless users
def test_jobs_below_one_or_far_beyond_the_cpus_are_refused(tmp_path, smoke_policies, capsys):
    """--jobs 0 and --jobs -3 ran one cell at a time without a word; --jobs 100000 would
    start a process per cell."""
    for jobs in ("0", "-3", "100000"):
        out = tmp_path / f"sw{jobs}"
        assert main(["run", SMOKE, "--out", str(out), "--jobs", jobs, "--policy-dir",
                     str(smoke_policies), "--episodes", "1", "--no-trace", "--quiet"]) == 2
        _one_line_error(capsys.readouterr().err, "--jobs", jobs)
        assert not out.exists()


def test_seeds_the_generators_cannot_take_are_refused(tmp_path, policy_file, capsys):
    """evaluate took --seed -5 silently and --seed 10^20 with a traceback (an int64 overflow
    in torch); train and a scenario's seed: the same traceback."""
    for argv, key in ((["evaluate", SMOKE, "--policy", policy_file, "--episodes", "1",
                        "--seed", "-5"], "--seed"),
                      (["evaluate", SMOKE, "--policy", policy_file, "--episodes", "1",
                        "--seed", str(10 ** 20)], "--seed"),
                      (["train", SMOKE, "--out", str(tmp_path / "t"), "--episodes", "1",
                        "--seed", str(10 ** 20)], "--seed"),
                      (["validate", SMOKE, "--set", f"seed={10 ** 20}"], "seed")):
        assert main(argv) == 2
        _one_line_error(capsys.readouterr().err, key)
    assert not (tmp_path / "t").exists()


def test_compare_policy_of_another_method_says_what_it_must_be(smoke_policies, capsys):
    assert main(["evaluate", SMOKE, "--policy", str(smoke_policies / "isha1.pt"),
                 "--compare-policy", str(smoke_policies / "mha3.pt"), "--episodes", "1"]) == 2
    _one_line_error(capsys.readouterr().err, "--compare-policy", "holds a 'mha3' policy",
                    "must be one of 'isha1'")


def test_envs_refuse_a_batch_beyond_memory_and_a_seed_beyond_the_generators():
    from cosim.envs.core import RadioEnvCore

    with pytest.raises(UserError, match="num_envs: at most"):
        RadioEnvCore(SMOKE, num_envs=10 ** 9)
    with pytest.raises(UserError, match="seed: must be >= 0 and below"):
        RadioEnvCore(SMOKE, seed=10 ** 20)
