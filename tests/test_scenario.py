"""Scenario schema, overrides and sweep expansion."""

from pathlib import Path

import pytest

from cosim import scenario as S
from cosim.dotted import apply_overrides
from cosim.scenario_docs import json_schema

ROOT = Path(__file__).resolve().parents[1]


def test_shipped_scenarios_validate():
    paper = S.load(ROOT / "scenarios" / "paper.yaml")
    assert paper.world.num_uavs == 4 and paper.radio.bandwidth_hz == 5e6
    assert paper.radio.noise_dbm_per_hz == -100 and paper.radio.carrier_ghz == 2.0
    assert tuple(paper.radio.bs_position_m) == (1000.0, 1000.0)
    assert S.cell_count(paper) == 4 * 7 * 3
    smoke = S.load(ROOT / "scenarios" / "smoke.yaml")
    assert S.cell_count(smoke) == 4


def test_builtin_paper_is_the_repository_file():
    assert S.builtin_path("paper").read_text() == (ROOT / "scenarios" / "paper.yaml").read_text()
    with pytest.raises(S.ScenarioError, match="no built-in"):
        S.builtin_path("nope")


@pytest.mark.parametrize(
    "yaml_text, needle",
    [
        ("world: {num_uavz: 3}", "world.num_uavz: unknown key"),
        ("radio: {uplink: {power_dbm: abc, max_delay_s: 0.5}}", "radio.uplink.power_dbm"),
        ("radio: {bandwidth_hz: .nan}", "radio.bandwidth_hz: Input should be a finite number"),
        ("radio: {bandwidth_hz: -5}", "radio.bandwidth_hz"),
        ("radio: {los_model: sometimes}", "radio.los_model"),
        ("control: {min_interval_s: 0}", "control.min_interval_s"),
        ("world: {area_m: [100, -1]}", "world.area_m"),
        ("method: transformer", "method: must be none, vanilla, mhaK or ishaK"),
        ("world: {num_uavs: 3}\nmethod: isha3", "ISHA needs K <= num_uavs - 1 = 2"),
        ("sweep: {radio.downlink.pwr: [1, 2]}", "sweep.radio.downlink.pwr: unknown key"),
        ("sweep: {radio.downlink.power_dbm: [30, 200]}", "sweep.radio.downlink.power_dbm[1]"),
        ("sweep: {seed: []}", "sweep.seed: needs at least one value"),
        ("radio: [\n  bandwidth_hz: 3\n", "invalid YAML at line 3"),
        ("- just\n- a list\n", "must be a mapping"),
    ],
)
def test_bad_input_names_the_key(yaml_text, needle):
    with pytest.raises(S.ScenarioError) as info:
        S.from_dict(S.parse_yaml(yaml_text, "x.yaml"), "x.yaml")
    assert needle in str(info.value)
    assert str(info.value).startswith("x.yaml")


def test_every_number_is_range_checked():
    schema = json_schema()

    def numeric_fields(node, path=""):
        for name, prop in node.get("properties", {}).items():
            if "$ref" in prop:
                ref = prop["$ref"].split("/")[-1]
                yield from numeric_fields(schema["$defs"][ref], f"{path}{name}.")
            elif prop.get("type") in ("number", "integer"):
                yield f"{path}{name}", prop

    unbounded = [
        key for key, prop in numeric_fields(schema)
        if not any(k in prop for k in ("minimum", "exclusiveMinimum"))
        and key not in ("seed",)
    ]
    assert unbounded == []


def test_overrides_and_expansion():
    base = S.parse_yaml((ROOT / "scenarios" / "smoke.yaml").read_text())
    data = apply_overrides(base, ["radio.downlink.power_dbm=33", "method=vanilla", "seed=7"])
    scn = S.from_dict(data)
    assert scn.radio.downlink.power_dbm == 33 and scn.method == "vanilla" and scn.seed == 7
    assert base["method"] == "isha1"  # the input is not modified
    cells = S.expand(scn)
    assert [c[0] for c in cells] == [
        {"radio.downlink.power_dbm": 10, "method": "isha1"},
        {"radio.downlink.power_dbm": 10, "method": "mha3"},
        {"radio.downlink.power_dbm": 30, "method": "isha1"},
        {"radio.downlink.power_dbm": 30, "method": "mha3"},
    ]
    assert cells[3][1].method == "mha3" and cells[3][1].radio.downlink.power_dbm == 30
    assert cells[3][1].sweep == {}
    with pytest.raises(S.ScenarioError, match="expected KEY=VALUE"):
        apply_overrides(base, ["method"])
    with pytest.raises(S.ScenarioError, match="not a section"):
        apply_overrides(base, ["method.x=1"])


def test_hash_ignores_sweep_and_tracks_values():
    a = S.from_dict({"sweep": {"seed": [1, 2]}})
    b = S.from_dict({})
    c = S.from_dict({"seed": 3})
    assert a.short_hash() == b.short_hash() != c.short_hash()
