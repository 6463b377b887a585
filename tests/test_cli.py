"""The `cosim` console script as a user runs it: exit codes and messages, no tracebacks."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def cosim(*args, cwd=ROOT):
    return subprocess.run(
        [sys.executable, "-m", "cosim.cli", *args], capture_output=True, text=True, cwd=cwd
    )


@pytest.mark.processes
def test_help_lists_the_commands():
    out = cosim("--help")
    assert out.returncode == 0
    for command in ("validate", "schema", "table"):
        assert command in out.stdout


@pytest.mark.processes
def test_validate_paper(tmp_path):
    out = cosim("validate", "scenarios/paper.yaml")
    assert out.returncode == 0, out.stderr
    assert "84 cell(s)" in out.stdout


@pytest.mark.processes
@pytest.mark.slow
def test_validate_errors_exit_2_without_traceback(tmp_path):
    cases = {
        "typo.yaml": ("world:\n  num_uavz: 3\n", "world.num_uavz"),
        "value.yaml": ("radio:\n  downlink: {power_dbm: 300, max_delay_s: 1}\n", "300"),
        "broken.yaml": ("radio: {bandwidth_hz: 5\n", "line 2"),
    }
    for name, (text, needle) in cases.items():
        path = tmp_path / name
        path.write_text(text)
        out = cosim("validate", str(path))
        assert out.returncode == 2, (name, out.stdout, out.stderr)
        assert needle in out.stderr and "Traceback" not in out.stderr
    out = cosim("validate", str(tmp_path / "missing.yaml"))
    assert out.returncode == 2 and "cannot read" in out.stderr
    out = cosim("validate", "scenarios/smoke.yaml", "--set", "radio.bandwidth_hz=-1")
    assert out.returncode == 2 and "radio.bandwidth_hz" in out.stderr


@pytest.mark.processes
def test_schema_is_json_and_refuses_unknown_keys():
    out = cosim("schema")
    assert out.returncode == 0
    schema = json.loads(out.stdout)
    assert schema["additionalProperties"] is False
    assert "radio" in schema["properties"] and "sweep" in schema["properties"]


def test_readme_documents_every_scenario_key():
    from cosim.scenario_docs import reference_markdown

    readme = (ROOT / "README.md").read_text()
    assert reference_markdown() in readme


# ------------------------------------------------------------------ user errors versus bugs
@pytest.mark.processes
def test_bad_set_value_exits_2_naming_the_key_without_traceback():
    out = cosim("validate", "scenarios/smoke.yaml", "--set", "world.num_uavs=many")
    assert out.returncode == 2, out.stderr
    assert out.stderr.startswith("cosim validate: error: ")
    assert "world.num_uavs" in out.stderr and "'many'" in out.stderr
    assert "Traceback" not in out.stderr


@pytest.mark.processes
@pytest.mark.slow
def test_an_internal_value_error_is_a_bug_with_its_traceback(monkeypatch, capsys):
    import pytest

    from cosim import cli
    from cosim.jobs import table

    def broken(*args, **kwargs):
        raise ValueError("internal inconsistency")

    monkeypatch.setattr(table, "table1", broken)
    with pytest.raises(ValueError, match="internal inconsistency"):  # not turned into exit 2
        cli.main(["table", "--json"])
    capsys.readouterr()
    # as a user meets it: exit status 1 and the traceback
    script = ("import sys; from cosim.jobs import table\n"
              "def broken(*a, **k): raise ValueError('internal inconsistency')\n"
              "table.table1 = broken\n"
              "from cosim.cli import main; sys.exit(main(['table']))\n")
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                         cwd=ROOT)
    assert out.returncode == 1
    assert "Traceback" in out.stderr and "internal inconsistency" in out.stderr


def test_user_error_carries_key_and_value():
    from cosim.errors import UserError
    from cosim.scenario import ScenarioError, load

    err = UserError("--episodes", "must be >= 1", 0)
    assert (err.key, err.value, str(err)) == ("--episodes", 0, "--episodes: must be >= 1 (got 0)")
    try:
        load(ROOT / "scenarios" / "smoke.yaml", ["radio.bandwidth_hz=-1"])
    except ScenarioError as exc:
        assert isinstance(exc, UserError)
        assert (exc.key, exc.value) == ("radio.bandwidth_hz", -1)
    else:
        raise AssertionError("a negative bandwidth was accepted")


# ------------------------------------------------------------------ cosim run: conflicting options
CONFLICTS = [
    (("--policy", "a.pt", "--policy-dir", "pols"), ("--policy", "--policy-dir")),
    (("--processes", "--transport", "direct"), ("--processes", "--transport")),
    (("--listen", "tcp/127.0.0.1:7447", "--transport", "direct"), ("--listen", "--transport")),
    (("--listen-insecure", "tcp/127.0.0.1:7447", "--transport", "direct"),
     ("--listen-insecure", "--transport")),
    (("--listen", "tcp/127.0.0.1:7447", "--listen-insecure", "tcp/127.0.0.1:7448"),
     ("--listen", "--listen-insecure")),
    (("--address", "ray://x:10001"), ("--address", "--backend")),
    (("--force", "--resume"), ("--force", "--resume")),
    (("--address", "ray://x:10001", "--backend", "local"), ("--address", "--backend")),
    (("--no-sweep", "--resume"), ("--resume", "--no-sweep")),
    (("--no-sweep", "--only", "seed=1"), ("--only", "--no-sweep")),
    (("--no-sweep", "--jobs", "2"), ("--jobs", "--no-sweep")),
    (("--no-sweep", "--policy-dir", "pols"), ("--policy-dir", "--no-sweep")),
    (("--no-sweep", "--backend", "ray"), ("--backend", "--no-sweep")),
    (("--no-sweep", "--no-report"), ("--no-report", "--no-sweep")),
]


def test_run_refuses_conflicting_options_before_any_work(tmp_path, capsys):
    from cosim.cli import main

    out = tmp_path / "x"
    for extra, names in CONFLICTS:
        # a scenario that does not exist: the conflict is found before it is read
        code = main(["run", str(tmp_path / "missing.yaml"), "--out", str(out), *extra])
        err = capsys.readouterr().err
        assert code == 2, (extra, err)
        assert err.startswith("cosim run: error: ") and all(n in err for n in names), (extra, err)
    assert not out.exists()


@pytest.mark.processes
def test_run_help_groups_its_options():
    out = cosim("run", "--help")
    assert out.returncode == 0
    for group in ("single run:", "sweep:", "transport:", "outputs:"):
        assert group in out.stdout


# ------------------------------------------------------------------ bad scenario input: one line
BAD_SCENARIOS = {  # file -> (text, what its one line says)
    "laughs.yaml": ("a: &a [x, x, x]\nb: [*a, *a, *a]\n", "anchors and aliases"),
    "deep.yaml": ("name: " + "[" * 500 + "]" * 500 + "\n", "nested deeper than 64 levels"),
    "empty.yaml": ("# to do\n", "the scenario is empty"),
    "bool.yaml": ("radio: {downlink: {power_dbm: true, max_delay_s: 0.5}}\n",
                  "radio.downlink.power_dbm: expected a number, not a boolean"),
    "substep.yaml": ("world: {substep_s: 1.0e-12}\n", "world.substep_s"),
    "sweep.yaml": ("sweep: {seed: [" + ", ".join(map(str, range(400))) + "], method: ["
                   + ", ".join(["isha1"] * 400) + "]}\n", "400 x 400 = 160000 cells"),
    "long.yaml": ("world: {num_uavs: '" + "9" * 100_000 + "'}\n", "world.num_uavs"),
}


def test_bad_scenario_input_exits_2_with_one_short_line(tmp_path, capsys):
    from cosim.cli import main

    for name, (text, needle) in BAD_SCENARIOS.items():
        path = tmp_path / name
        path.write_text(text)
        code = main(["validate", str(path)])
        err = capsys.readouterr().err
        assert code == 2 and needle in err, (name, err[:500])
        assert err.count("\n") == 1 and len(err) < 400, (name, err[:500])
    code = main(["validate", "scenarios/smoke.yaml", "--set", "radio.downlink.power_dbm=true"])
    err = capsys.readouterr().err
    assert code == 2 and "radio.downlink.power_dbm: expected a number" in err


@pytest.mark.processes
def test_deep_yaml_is_a_user_error_not_a_recursion_traceback(tmp_path):
    path = tmp_path / "deep.yaml"
    path.write_text(BAD_SCENARIOS["deep.yaml"][0])
    out = cosim("validate", str(path))
    assert out.returncode == 2 and "Traceback" not in out.stderr
    assert out.stderr.startswith("cosim validate: error: ") and "64 levels" in out.stderr


def test_set_of_a_swept_key_is_refused_before_any_work(tmp_path, capsys):
    from cosim.cli import main

    out = tmp_path / "x"
    for argv in (["validate", "scenarios/smoke.yaml"],
                 ["run", "scenarios/smoke.yaml", "--out", str(out), "--quiet",
                  "--policy", str(tmp_path / "none.pt")]):
        code = main([*argv, "--set", "radio.downlink.power_dbm=33"])
        err = capsys.readouterr().err
        assert code == 2, err
        assert "--set radio.downlink.power_dbm: sweep.radio.downlink.power_dbm" in err
        assert "--only radio.downlink.power_dbm=33" in err and "--no-sweep" in err
    assert not out.exists()
    for command in ("run", "validate"):  # the rule is in --help
        with pytest.raises(SystemExit):
            main([command, "--help"])
        assert "--only KEY=VALUE or --no-sweep" in " ".join(capsys.readouterr().out.split())
