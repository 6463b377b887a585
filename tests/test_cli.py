"""The `cosim` console script as a user runs it: exit codes and messages, no tracebacks."""

import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def cosim(*args, cwd=ROOT):
    return subprocess.run(
        [sys.executable, "-m", "cosim.cli", *args], capture_output=True, text=True, cwd=cwd
    )


def test_help_lists_the_commands():
    out = cosim("--help")
    assert out.returncode == 0
    for command in ("validate", "schema", "table"):
        assert command in out.stdout


def test_validate_paper(tmp_path):
    out = cosim("validate", "scenarios/paper.yaml")
    assert out.returncode == 0, out.stderr
    assert "84 cell(s)" in out.stdout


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


def test_schema_is_json_and_refuses_unknown_keys():
    out = cosim("schema")
    assert out.returncode == 0
    schema = json.loads(out.stdout)
    assert schema["additionalProperties"] is False
    assert "radio" in schema["properties"] and "sweep" in schema["properties"]


def test_readme_documents_every_scenario_key():
    from cosim.scenario import reference_markdown

    readme = (ROOT / "README.md").read_text()
    assert reference_markdown() in readme
