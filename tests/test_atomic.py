"""Atomic writers: complete file or the old one, never debris."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest

from cosim.atomic import (
    atomic_path,
    stale_temp_files,
    temp_path_for,
    write_bytes_atomic,
    write_csv_atomic,
    write_json_atomic,
    write_parquet_atomic,
    write_text_atomic,
)


def only(tmp_path):
    return sorted(p.name for p in tmp_path.iterdir())


def test_temp_name_is_hidden_and_in_same_dir(tmp_path):
    tmp = temp_path_for(tmp_path / "out.csv")
    assert tmp.parent == tmp_path
    assert tmp.name.startswith(".out.csv.tmp-")
    assert temp_path_for(tmp_path / "out.csv") != tmp


def test_atomic_path_replaces_on_success(tmp_path):
    target = tmp_path / "a.txt"
    target.write_text("old")
    with atomic_path(target) as tmp:
        tmp.write_text("new")
        assert target.read_text() == "old"  # not visible until the block ends
    assert target.read_text() == "new"
    assert only(tmp_path) == ["a.txt"]


@pytest.mark.parametrize("exc", [RuntimeError("midway"), KeyboardInterrupt()])
def test_atomic_path_keeps_old_file_on_error(tmp_path, exc):
    target = tmp_path / "a.txt"
    target.write_text("old")
    with pytest.raises(type(exc)):
        with atomic_path(target) as tmp:
            with open(tmp, "w") as fh:
                fh.write("half of the new")
            raise exc
    assert target.read_text() == "old"
    assert only(tmp_path) == ["a.txt"]
    assert stale_temp_files(target) == []


def test_text_bytes_json_round_trip(tmp_path):
    t = write_text_atomic(tmp_path / "t.txt", "a\nb\r\nc")
    assert t.read_bytes() == b"a\nb\r\nc"
    b = write_bytes_atomic(tmp_path / "b.bin", b"\x00\x01")
    assert b.read_bytes() == b"\x00\x01"
    j = write_json_atomic(tmp_path / "j.json",
                          {"b": np.float64(1.5), "a": np.arange(3), "nan": float("nan"),
                           "n": np.int64(7), "ok": np.bool_(True)}, sort_keys=True)
    text = j.read_text()
    assert text.endswith("\n") and text.index('"a"') < text.index('"b"')
    assert json.loads(text) == {"a": [0, 1, 2], "b": 1.5, "nan": None, "n": 7, "ok": True}
    assert "\n  " in text  # indent 2
    assert only(tmp_path) == ["b.bin", "j.json", "t.txt"]


def test_json_failure_midway_keeps_old(tmp_path):
    target = tmp_path / "r.json"
    write_json_atomic(target, {"v": 1})

    class Unserializable:
        pass

    # json.dump streams: the first keys reach the temp file before the TypeError
    with pytest.raises(TypeError):
        write_json_atomic(target, {"a": list(range(1000)), "z": Unserializable()})
    assert json.loads(target.read_text()) == {"v": 1}
    assert only(tmp_path) == ["r.json"]


def test_json_strict_nan(tmp_path):
    with pytest.raises(ValueError):
        write_json_atomic(tmp_path / "n.json", {"x": float("inf")}, nan_as_null=False)
    assert only(tmp_path) == []


def test_csv_from_frame_and_rows(tmp_path):
    rows = [{"uav": 0, "energy_j": 0.5}, {"uav": 1, "energy_j": 0.25}]
    p = write_csv_atomic(rows, tmp_path / "rows.csv")
    assert pd.read_csv(p).to_dict("records") == rows
    df = pd.DataFrame(rows)
    p2 = write_csv_atomic(df, tmp_path / "df.csv")
    pd.testing.assert_frame_equal(pd.read_csv(p2), df)
    with pytest.raises(TypeError):
        write_csv_atomic("not rows", tmp_path / "x.csv")
    assert only(tmp_path) == ["df.csv", "rows.csv"]


def test_csv_failure_midway_keeps_old(tmp_path):
    target = tmp_path / "m.csv"
    write_csv_atomic([{"x": 1}], target)
    before = target.read_bytes()

    class Bad:
        def __str__(self):
            raise RuntimeError("cannot format")

    rows = [{"x": i} for i in range(100)] + [{"x": Bad()}]
    with pytest.raises(RuntimeError, match="cannot format"):
        write_csv_atomic(rows, target, chunksize=10)
    assert target.read_bytes() == before
    assert only(tmp_path) == ["m.csv"]


def test_parquet_round_trip_and_failure(tmp_path):
    df = pd.DataFrame({"uav": [0, 1], "age_s": [0.1, np.nan], "dir": ["ul", "dl"]})
    p = write_parquet_atomic(df, tmp_path / "f.parquet")
    pd.testing.assert_frame_equal(pd.read_parquet(p), df)
    bad = pd.DataFrame({"mixed": [1, "a", object()]})
    with pytest.raises((ValueError, TypeError)):
        write_parquet_atomic(bad, p)
    pd.testing.assert_frame_equal(pd.read_parquet(p), df)
    assert only(tmp_path) == ["f.parquet"]


def test_missing_directory_raises_and_leaves_nothing(tmp_path):
    with pytest.raises(FileNotFoundError):
        write_text_atomic(tmp_path / "nope" / "x.txt", "x")
    assert only(tmp_path) == []
