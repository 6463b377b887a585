"""MCAP traces: real files, read back with the mcap reader."""

from __future__ import annotations

import json
import math
import os
import signal

import numpy as np
import pytest
from mcap.reader import make_reader

from cosim.trace.reader import link_records_frame, read_metadata, read_trace
from cosim.trace.schemas import LINK_FIELDS, METADATA_NAME, TOPICS
from cosim.trace.writer import TraceWriter


def link_record(**over):
    rec = {
        "round": 3, "direction": "ul", "uav": 1, "t_send_s": 1.5, "t_start_s": 1.5,
        "t_deliver_s": 1.88, "airtime_s": 0.38, "payload_bits": 2016, "header_bits": 256,
        "timed_bits": 2272, "packets": 1, "retransmissions": 0, "rate_bps": 5305.2,
        "bandwidth_hz": 5e6, "pathloss_db": 104.1, "snr_db": 3.25, "los": True,
        "tx_power_dbm": 40.0, "max_delay_s": 1.0, "delivered": True, "age_s": 0.38,
        "wall_transport_s": 0.00012, "switch_s": None,
    }
    rec.update(over)
    return rec


ROUND = {"round": 3, "t_s": 1.5, "ul_phase_s": 0.38, "dl_phase_s": 0.12, "interval_s": 0.5}


def write_everything(tw: TraceWriter) -> None:
    tw.round({**ROUND, "energy_j": 0.25, "n_stale": 1})
    tw.link(link_record())
    tw.link(link_record(direction="dl", uav=2, delivered=False, t_deliver_s=None,
                        airtime_s=2.7, age_s=float("inf"), wall_transport_s=None,
                        switch_s=2.7))
    pos = np.array([[0.0, 0.0, 100.0], [10.0, 5.0, 100.0], [20.0, -5.0, 110.0]])
    vel = np.array([[1.0, 0.0], [0.0, 2.0], [0.0, 0.0]])
    tw.poses(2.0, pos, vel, np.array([False, True, False]), [0.0, 0.0, 10.0],
             [1000.0, 1000.0, 100.0])
    scores = np.full((3, 2, 3), 1.0 / 3.0)
    scores[0, 0, 0] = np.nan
    tw.attention(3, 2.0, "MHA_2", scores)
    tw.drop({"t_s": 1.7, "key": "uav/0/ul", "reason": "bad version", "bytes": 17})


def test_round_trip_every_channel(tmp_path):
    path = tmp_path / "trace.mcap"
    with TraceWriter(path, metadata={"method": "MHA_2", "scenario_hash": "abc123", "n": 3}) as tw:
        write_everything(tw)
    out = read_trace(path)
    assert set(out) == set(TOPICS)
    assert {t: len(v) for t, v in out.items()} == {
        "/link": 2, "/round": 1, "/uav/poses": 1, "/uav/state": 1, "/helper/attention": 1,
        "/drops": 1}

    (t_ul, ul), (t_dl, dl) = out["/link"]
    assert list(ul) == list(LINK_FIELDS)
    assert ul == link_record()
    # log_time: delivery for a delivered transfer, send + the cap for an aborted one
    assert t_ul == 1_880_000_000
    assert t_dl == 2_500_000_000
    assert dl["t_deliver_s"] is None and dl["delivered"] is False
    assert dl["age_s"] is None  # +inf has no JSON form
    assert dl["switch_s"] == 2.7 and ul["switch_s"] is None  # the action switch: dl only

    t_r, rnd = out["/round"][0]
    assert t_r == 1_500_000_000
    assert rnd == {**ROUND, "energy_j": 0.25, "n_stale": 1}

    _, state = out["/uav/state"][0]
    assert state["positions"][2] == [20.0, -5.0, 110.0]
    assert state["velocities"][1] == [0.0, 2.0]
    assert state["arrived"] == [False, True, False]
    assert state["t_s"] == 2.0

    t_p, scene = out["/uav/poses"][0]
    assert t_p == 2_000_000_000
    ents = {e["id"]: e for e in scene["entities"]}
    assert {"uav/0", "uav/1", "uav/2", "destination", "base_station"} <= set(ents)
    assert all(e["frame_id"] == "world" for e in ents.values())
    assert ents["uav/1"]["spheres"][0]["pose"]["position"] == {"x": 10.0, "y": 5.0, "z": 100.0}
    assert ents["uav/0"]["timestamp"] == {"sec": 2, "nsec": 0}
    assert len(ents["uav/0"]["arrows"]) == 1 and ents["uav/2"]["arrows"] == []
    q = ents["uav/1"]["arrows"][0]["pose"]["orientation"]  # +x rotated onto +y: 90 deg yaw
    assert q["w"] == pytest.approx(math.sqrt(0.5)) and q["z"] == pytest.approx(math.sqrt(0.5))
    assert ents["destination"]["spheres"][0]["pose"]["position"]["x"] == 1000.0
    assert ents["base_station"]["cylinders"][0]["size"]["z"] == 10.0

    _, att = out["/helper/attention"][0]
    assert (att["round"], att["method"], att["n_agents"], att["n_heads"]) == (3, "MHA_2", 3, 2)
    assert att["scores"][0][0][0] is None
    assert att["scores"][1][1][2] == pytest.approx(1.0 / 3.0)

    t_d, drop = out["/drops"][0]
    assert t_d == 1_700_000_000
    assert drop == {"t_s": 1.7, "key": "uav/0/ul", "reason": "bad version", "bytes": 17}

    md = read_metadata(path)[METADATA_NAME]
    assert md["method"] == "MHA_2" and md["scenario_hash"] == "abc123" and md["n"] == "3"
    assert md["interrupted"] == "false"
    assert json.loads(md["message_counts"])["/link"] == 2


def test_poses_draw_one_destination_per_uav(tmp_path):
    # the crossing start mode gives every UAV its own destination: one marker each
    pos = np.array([[0.0, 0.0, 50.0], [10.0, 5.0, 50.0]])
    dest = np.array([[100.0, 100.0], [0.0, 100.0]])
    with TraceWriter(tmp_path / "d.mcap") as tw:
        tw.poses(0.0, pos, np.zeros((2, 2)), np.array([False, False]), [0.0, 0.0, 10.0], dest)
    _, scene = read_trace(tmp_path / "d.mcap", ["/uav/poses"])["/uav/poses"][0]
    ents = {e["id"]: e for e in scene["entities"]}
    assert "destination" not in ents
    assert ents["destination/1"]["spheres"][0]["pose"]["position"]["x"] == 0.0
    assert ents["destination/0"]["spheres"][0]["pose"]["position"]["x"] == 100.0


def test_poses_follow_moved_markers_and_leave_out_unknown_positions(tmp_path):
    # the scene's static markers are encoded once and re-encoded only when they move
    pos = np.array([[0.0, 0.0, 50.0], [np.nan, 5.0, 50.0]])
    with TraceWriter(tmp_path / "m.mcap") as tw:
        for t, dest, bs in ((0.0, [100.0, 0.0], [0.0, 0.0, 10.0]),
                            (1.0, [100.0, 0.0], [0.0, 0.0, 10.0]),
                            (2.0, [7.0, 8.0], [1.0, 2.0, 30.0])):
            tw.poses(t, pos, np.zeros((2, 2)), np.array([False, False]), bs, dest)
    scenes = read_trace(tmp_path / "m.mcap", ["/uav/poses"])["/uav/poses"]
    for (t_ns, scene), (x, y, z) in zip(scenes, ((100.0, 0.0, 10.0), (100.0, 0.0, 10.0),
                                                  (7.0, 8.0, 30.0)), strict=True):
        ents = {e["id"]: e for e in scene["entities"]}
        assert set(ents) == {"uav/0", "destination", "base_station"}  # uav/1: NaN position
        assert all(e["timestamp"]["sec"] == t_ns // 10**9 for e in ents.values())
        d = ents["destination"]["spheres"][0]["pose"]["position"]
        assert (d["x"], d["y"]) == (x, y)
        assert ents["base_station"]["cylinders"][0]["size"]["z"] == z


def test_read_trace_topic_filter_and_frame(tmp_path):
    path = tmp_path / "t.mcap"
    with TraceWriter(path) as tw:
        for k in range(5):
            tw.link(link_record(round=k, t_send_s=k * 0.5, t_deliver_s=k * 0.5 + 0.1))
    out = read_trace(path, ["/link", "/drops"])
    assert set(out) == {"/link", "/drops"} and out["/drops"] == []
    assert [r["round"] for _, r in out["/link"]] == [0, 1, 2, 3, 4]
    df = link_records_frame(path)
    assert list(df.columns) == [*LINK_FIELDS, "log_time_ns"]
    assert len(df) == 5
    assert df["payload_bits"].dtype == np.int64 and df["los"].dtype == bool
    assert df["t_deliver_s"].iloc[2] == pytest.approx(1.1)
    assert df["log_time_ns"].iloc[2] == 1_100_000_000


def test_empty_frame_has_columns(tmp_path):
    path = tmp_path / "empty.mcap"
    with TraceWriter(path):
        pass
    df = link_records_frame(path)
    assert len(df) == 0 and list(df.columns) == [*LINK_FIELDS, "log_time_ns"]


def test_schemas_and_encodings_registered(tmp_path):
    path = tmp_path / "s.mcap"
    with TraceWriter(path) as tw:
        write_everything(tw)
    with open(path, "rb") as fh:
        summary = make_reader(fh).get_summary()
    assert summary is not None
    by_topic = {ch.topic: ch for ch in summary.channels.values()}
    assert set(by_topic) == set(TOPICS)
    for ch in by_topic.values():
        assert ch.message_encoding == "json"
        schema = summary.schemas[ch.schema_id]
        assert schema.encoding == "jsonschema"
        body = json.loads(schema.data)
        assert body["type"] == "object" and "properties" in body
    assert summary.schemas[by_topic["/uav/poses"].schema_id].name == "foxglove.SceneUpdate"
    link_schema = json.loads(summary.schemas[by_topic["/link"].schema_id].data)
    assert list(link_schema["properties"]) == list(LINK_FIELDS)
    assert link_schema["required"] == list(LINK_FIELDS)
    assert link_schema["properties"]["los"]["type"] == "boolean"
    assert link_schema["properties"]["round"]["type"] == "integer"
    assert link_schema["properties"]["direction"]["enum"] == ["ul", "dl"]
    assert summary.statistics.message_count == 7
    assert summary.chunk_indexes and summary.chunk_indexes[0].compression in ("zstd", "lz4", "")


def _foxglove_readable(schema: dict, where: str = "") -> None:
    """Rules of Foxglove's JSON-Schema reader: objects list properties; a field's type is one
    supported string (no unions, no null); array items are not arrays."""
    assert schema["type"] == "object", where
    assert isinstance(schema["properties"], dict), where
    for name, field in schema["properties"].items():
        t = field.get("type")
        assert t in ("boolean", "string", "number", "integer", "object", "array"), (where, name)
        if t == "object":
            _foxglove_readable(field, f"{where}.{name}")
        elif t == "array":
            it = field["items"]["type"]
            assert it in ("boolean", "string", "number", "integer", "object"), (where, name)
            if it == "object":
                _foxglove_readable(field["items"], f"{where}.{name}[]")


def test_schemas_are_foxglove_readable(tmp_path):
    path = tmp_path / "f.mcap"
    with TraceWriter(path):
        pass
    with open(path, "rb") as fh:
        summary = make_reader(fh).get_summary()
    for schema in summary.schemas.values():
        _foxglove_readable(json.loads(schema.data), schema.name)


def test_missing_link_key_raises_keyerror_naming_it(tmp_path):
    with TraceWriter(tmp_path / "k.mcap") as tw:
        for key in ("t_deliver_s", "age_s", "wall_transport_s", "round"):
            rec = link_record()
            del rec[key]
            with pytest.raises(KeyError, match=key):
                tw.link(rec)
        bad_round = dict(ROUND)
        del bad_round["interval_s"]
        with pytest.raises(KeyError, match="interval_s"):
            tw.round(bad_round)
        with pytest.raises(KeyError, match="reason"):
            tw.drop({"t_s": 0.0, "key": "k", "bytes": 1})
        with pytest.raises(ValueError, match="bogus"):
            tw.link(link_record(bogus=1))
        with pytest.raises(ValueError):
            tw.link(link_record(direction="up"))
        with pytest.raises(ValueError):
            tw.link(link_record(delivered=True, t_deliver_s=None))
        with pytest.raises(TypeError):
            tw.link(link_record(payload_bits="2016"))
        with pytest.raises(TypeError):
            tw.round({**ROUND, "note": "text"})
    assert read_trace(tmp_path / "k.mcap", ["/link"])["/link"] == []


def test_numpy_values_are_accepted(tmp_path):
    path = tmp_path / "np.mcap"
    with TraceWriter(path) as tw:
        tw.link(link_record(round=np.int64(4), uav=np.int32(0), los=np.bool_(False),
                            payload_bits=np.int64(2016), rate_bps=np.float32(10.5),
                            t_send_s=np.float64(2.0), t_deliver_s=np.float64(2.5)))
    (_, rec), = read_trace(path, ["/link"])["/link"]
    assert rec["round"] == 4 and rec["los"] is False and rec["rate_bps"] == 10.5


def test_keyboard_interrupt_keeps_finished_trace(tmp_path):
    path = tmp_path / "int.mcap"
    with pytest.raises(KeyboardInterrupt):
        with TraceWriter(path, metadata={"method": "ISHA_3"}) as tw:
            for k in range(50):
                tw.link(link_record(round=k))
            raise KeyboardInterrupt
    assert path.exists()
    assert [p.name for p in tmp_path.iterdir()] == ["int.mcap"]  # no temp file left
    out = read_trace(path)
    assert len(out["/link"]) == 50
    md = read_metadata(path)[METADATA_NAME]
    assert md["interrupted"] == "true"
    assert md["error"] == "KeyboardInterrupt"
    assert md["method"] == "ISHA_3"


@pytest.mark.skipif(os.name != "posix", reason="needs POSIX signals")
def test_real_sigint_keeps_finished_trace(tmp_path):
    path = tmp_path / "sigint.mcap"
    with pytest.raises(KeyboardInterrupt):
        with TraceWriter(path) as tw:
            tw.round(ROUND)
            os.kill(os.getpid(), signal.SIGINT)
            for k in range(10_000):  # the interrupt lands here, between two records
                tw.link(link_record(round=k))
    out = read_trace(path)
    assert len(out["/round"]) == 1 and len(out["/link"]) < 10_000
    assert read_metadata(path)[METADATA_NAME]["interrupted"] == "true"
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler


def test_exception_keeps_finished_trace(tmp_path):
    path = tmp_path / "err.mcap"
    with pytest.raises(RuntimeError, match="boom"):
        with TraceWriter(path) as tw:
            tw.round(ROUND)
            raise RuntimeError("boom")
    assert len(read_trace(path)["/round"]) == 1
    md = read_metadata(path)[METADATA_NAME]
    assert md["interrupted"] == "true" and md["error"] == "RuntimeError: boom"


def test_nothing_at_final_path_until_closed(tmp_path):
    path = tmp_path / "late.mcap"
    tw = TraceWriter(path)
    tw.link(link_record())
    assert not path.exists()
    assert len(list(tmp_path.glob(".late.mcap.tmp-*"))) == 1
    assert tw.close() == path
    assert tw.close() is None  # idempotent
    assert list(tmp_path.iterdir()) == [path]
    with pytest.raises(RuntimeError):
        tw.link(link_record())


def test_rejects_reserved_metadata_and_bad_times(tmp_path):
    with pytest.raises(ValueError):
        TraceWriter(tmp_path / "r.mcap", metadata={"interrupted": "no"})
    assert list(tmp_path.iterdir()) == []
    with TraceWriter(tmp_path / "r.mcap") as tw:
        with pytest.raises(ValueError):
            tw.round({**ROUND, "t_s": -1.0})
        with pytest.raises(ValueError):
            tw.attention(0, 0.0, "MHA_3", np.zeros((3, 3)))


def test_uncompressed_and_many_chunks(tmp_path):
    path = tmp_path / "chunks.mcap"
    with TraceWriter(path, compression="none", chunk_size=2048) as tw:
        for k in range(300):
            tw.link(link_record(round=k, t_send_s=k * 0.1, t_deliver_s=k * 0.1 + 0.05))
    with open(path, "rb") as fh:
        summary = make_reader(fh).get_summary()
    assert len(summary.chunk_indexes) > 1
    assert all(ci.compression == "" for ci in summary.chunk_indexes)
    assert [r["round"] for _, r in read_trace(path, "/link")["/link"]] == list(range(300))


def test_foxglove_layout_is_consistent():
    from pathlib import Path

    layout = json.loads((Path(__file__).parents[1] / "docs" / "foxglove-layout.json").read_text())
    configs = layout["configById"]

    def leaves(node):
        if isinstance(node, str):
            yield node
        else:
            yield from leaves(node["first"])
            yield from leaves(node["second"])

    placed = set(leaves(layout["layout"]))
    for cfg in configs.values():
        placed.update(tab["layout"] for tab in cfg.get("tabs", []))
    assert placed == set(configs)
    text = json.dumps(configs)
    for topic in ("/uav/poses", "/link", "/round"):
        assert topic in text
    for cfg in configs.values():
        for p in cfg.get("paths", []):
            assert p["value"].split("{")[0].split(".")[0] in TOPICS
        if "topicPath" in cfg:
            assert cfg["topicPath"] in TOPICS
    assert set(configs["3D!uavs"]["topics"]) <= set(TOPICS)
