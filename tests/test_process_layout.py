"""`cosim run --processes --agents-per-process K`: the layout, the memory it is expected to
take (printed before anything starts) and the refusal of a layout beyond the machine's
available memory. That packing keeps the physics is in test_run.py (transport test)."""

from __future__ import annotations

import pytest

from cosim import scenario as S
from cosim.cli import main
from cosim.net.processes import (
    DEFAULT_AGENTS_PER_PROCESS,
    MIB,
    Layout,
    available_memory_bytes,
)
from cosim.policy import Policy

SMOKE = str(S.builtin_path("smoke"))
GIB = 1024 ** 3


def test_the_layout_counts_every_process_and_its_memory():
    lay = Layout(agents=5, agents_per_process=2, helper=True, policy_bytes=10 * MIB)
    assert (lay.agent_processes, lay.processes) == (3, 5)  # 3 agent groups, helper, orchestrator
    assert lay.process_bytes == 250 * MIB + 20 * MIB
    assert lay.expected_bytes == 5 * 270 * MIB + 5 * MIB // 2
    assert "3 agent process(es) of up to 2 agent(s) + the helper" in lay.describe()
    assert Layout(3, 8, False, 0).processes == 2  # no helper (method none); K above N


def test_the_default_keeps_64_agents_under_4_gib():
    """The default is the smallest K that keeps N = 64 (per-agent isha1 weights: a 48 MB
    policy file, measured at N = 32 as 24.1 MB) under 4 GiB by the measured constants."""
    policy_bytes = 48 * 10 ** 6
    fits = [k for k in range(1, 65)
            if Layout(64, k, True, policy_bytes).expected_bytes <= 4 * GIB]
    assert min(fits) == DEFAULT_AGENTS_PER_PROCESS == 8
    assert Layout(64, 1, True, policy_bytes).expected_bytes > 20 * GIB  # the old layout


def test_available_memory_is_read_from_meminfo(tmp_path):
    info = tmp_path / "meminfo"
    info.write_text("MemTotal:       24684000 kB\nMemAvailable:   1000 kB\n")
    assert available_memory_bytes(str(info)) == 1000 * 1024
    info.write_text("MemTotal:       24684000 kB\n")
    assert available_memory_bytes(str(info)) is None
    assert available_memory_bytes(str(tmp_path / "missing")) is None


@pytest.mark.parametrize("extra, says", [
    (["--agents-per-process", "2"], "applies to --processes only (got '2')"),
    (["--processes", "--agents-per-process", "0"], "a whole number >= 1 (got '0')"),
    (["--processes", "--agents-per-process", "two"], "a whole number >= 1 (got 'two')"),
    (["--processes", "--agents-per-process", "2", "--transport", "direct"],
     "--processes: needs --transport zenoh"),
])
def test_bad_layout_options_exit_2_in_one_line(tmp_path, capsys, extra, says):
    rc = main(["run", SMOKE, "--no-sweep", "--quiet", "--out", str(tmp_path / "x"), *extra])
    err = capsys.readouterr().err
    assert rc == 2 and says in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "x").exists()


@pytest.mark.slow
def test_a_layout_beyond_the_available_memory_is_refused(tmp_path, capsys):
    """96 agents one to a process (97 processes with a 64 MB policy: about 36 GiB expected)
    is refused before anything starts, naming --agents-per-process; the layout was printed."""
    n = 96
    path = tmp_path / "none96.pt"
    Policy.fresh("none", n, seed=1).save(path)
    expected = Layout(n, 1, False, path.stat().st_size).expected_bytes
    available = available_memory_bytes()
    if available is None or available >= expected:
        pytest.skip(f"this machine has {available} bytes available, the layout needs {expected}")
    out = tmp_path / "run"
    rc = main(["run", SMOKE, "--no-sweep", "--quiet", "--out", str(out), "--no-trace",
               "--processes", "--agents-per-process", "1", "--policy", str(path),
               "--set", "method=none", "--set", f"world.num_uavs={n}"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and not out.exists()
    assert err[0].startswith("cosim run: --processes --agents-per-process 1: 96 agent "
                             "process(es) of up to 1 agent(s) + this orchestrator = 97 processes")
    assert "available" in err[0]
    assert err[1].startswith("cosim run: error: --agents-per-process: 97 processes are expected "
                             "to take") and err[1].endswith("or pass --force to start anyway "
                                                            "(got 1)")
    assert len(err) == 2
