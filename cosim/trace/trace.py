"""Per-message latency traces as MCAP files (open them in Foxglove; see docs/foxglove.md).

One trace is one MCAP file holding JSON messages (schema encoding ``jsonschema``, message
encoding ``json``) on these channels:

============  ============================================================================
``/link``     one record per UL/DL transfer (:data:`LINK_FIELDS`, nothing else)
``/round``    one record per control round: ``round, t_s, ul_phase_s, dl_phase_s,
              interval_s`` plus optional extra numeric fields
``/uav/poses``  ``foxglove.SceneUpdate``: a sphere, a velocity arrow and a label per UAV, the
              destination(s) and the base station, in frame ``world``
``/uav/state``  plain JSON: ``t_s, positions [[x,y,z],..], velocities, arrived``
``/helper/attention``  ``round, t_s, method, scores [N][H][N]`` (attention heatmaps)
``/drops``    one record per dropped or malformed wire message: ``t_s, key, reason, bytes``
============  ============================================================================

**Time base.** ``log_time`` and ``publish_time`` are nanoseconds of *simulation* time, counted
from the start of the episode (t = 0 s is 1970-01-01T00:00:00Z in Foxglove's clock display).
Wall-clock quantities appear only as fields (``wall_transport_s``). For ``/link``,
``publish_time`` is the send time and ``log_time`` the end of the transfer (delivery, or
``t_send_s + min(airtime_s, max_delay_s)`` for an aborted one), so Foxglove plays a transfer
back when its outcome is known. Every other channel uses its ``t_s`` for both.

**Nulls.** JSON has no NaN/Infinity: a non-finite float is written as ``null`` (for example an
``age_s`` of +inf when a receiver has never had any information). ``t_deliver_s`` is ``null``
for an aborted transfer and ``wall_transport_s`` when no transit was measured.

**Schemas** are JSON Schema (draft 2020-12) objects restricted to what Foxglove's JSON-Schema
reader accepts: it rejects type unions (``["number", "null"]``) and arrays of arrays, and then
refuses the whole channel. So nullable numbers are declared ``"number"`` (their description
says when they are null), and the nested-array fields (``positions``, ``velocities``,
``scores``) are declared under ``patternProperties``, which validators honour and Foxglove
ignores.

**Interrupts.** The writer works on a hidden temporary file next to the target and renames
it into place on close. If the ``with`` block raises -- ``KeyboardInterrupt`` included -- the
trace is still finished and kept (a researcher wants what was recorded), and the
``uav-cosim`` metadata record says ``interrupted: "true"`` plus ``error``. Only a failure of
the writer itself (disk full, ...) removes the temporary file. A process killed outright
(SIGKILL) leaves an unfinished ``.<name>.tmp-*`` file, whose chunks ``mcap recover`` can
salvage.
"""

from __future__ import annotations

import contextlib
import json
import math
import operator
import os
import signal
import threading
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

from mcap import writer as _mcap_writer
from mcap.decoder import DecoderFactory
from mcap.reader import make_reader
from mcap.well_known import MessageEncoding, SchemaEncoding
from mcap.writer import CompressionType, Writer

from cosim.atomic import commit_temp, discard_temp, temp_path_for, to_jsonable

__all__ = [
    "DROP_FIELDS",
    "LINK_FIELDS",
    "METADATA_NAME",
    "ROUND_FIELDS",
    "TOPICS",
    "JsonDecoderFactory",
    "TraceWriter",
    "best_compression",
    "link_records_frame",
    "read_metadata",
    "read_trace",
]

METADATA_NAME = "uav-cosim"
TRACE_FORMAT = "uav-cosim-trace/1"
FRAME_ID = "world"

TOPIC_LINK = "/link"
TOPIC_ROUND = "/round"
TOPIC_POSES = "/uav/poses"
TOPIC_STATE = "/uav/state"
TOPIC_ATTENTION = "/helper/attention"
TOPIC_DROPS = "/drops"
TOPICS = (TOPIC_LINK, TOPIC_ROUND, TOPIC_POSES, TOPIC_STATE, TOPIC_ATTENTION, TOPIC_DROPS)

_SCHEMA_URI = "https://json-schema.org/draft/2020-12/schema"
_NULLABLE_NOTE = ("Nullable numbers are declared 'number' because Foxglove's JSON-Schema reader "
                  "rejects type unions; null means missing or not finite.")

# ------------------------------------------------------------------------------------------
# field conversion (validation + normalisation to plain JSON types)


def _to_float(v: Any, key: str) -> float | None:
    if v is None:
        return None
    if isinstance(v, (str, bytes)) or v is True or v is False:
        raise TypeError(f"field {key!r} must be a number, got {v!r}")
    try:
        x = float(v)
    except (TypeError, ValueError):
        raise TypeError(f"field {key!r} must be a number, got {v!r}") from None
    return x if math.isfinite(x) else None


def _to_int(v: Any, key: str) -> int:
    if v is True or v is False:
        raise TypeError(f"field {key!r} must be an integer, got {v!r}")
    try:
        return operator.index(v)
    except TypeError:
        if isinstance(v, float) and v.is_integer():
            return int(v)
        raise TypeError(f"field {key!r} must be an integer, got {v!r}") from None


def _to_bool(v: Any, key: str) -> bool:
    if v is True or v is False:
        return v
    if type(v).__module__ == "numpy" and getattr(v, "dtype", None) is not None \
            and v.dtype.kind == "b":
        return bool(v)
    if isinstance(v, int) and v in (0, 1):
        return bool(v)
    raise TypeError(f"field {key!r} must be a bool, got {v!r}")


def _to_direction(v: Any, key: str) -> str:
    if v == "ul" or v == "dl":
        return str(v)
    raise ValueError(f"field {key!r} must be 'ul' or 'dl', got {v!r}")


def _to_str(v: Any, key: str) -> str:
    if isinstance(v, str):
        return v
    if isinstance(v, (bytes, bytearray)):
        return bytes(v).decode("utf-8", errors="replace")
    raise TypeError(f"field {key!r} must be a string, got {v!r}")


def _scalar_extra(v: Any, key: str) -> Any:
    """Extra fields on /round and /drops: numbers (non-finite -> null), bools, strings, null."""
    if v is None or isinstance(v, (bool, str)):
        return v
    if isinstance(v, int):
        return int(v)
    if type(v).__module__ == "numpy" and getattr(v, "dtype", None) is not None:
        if v.dtype.kind == "b":
            return bool(v)
        if v.dtype.kind in "iu":
            return int(v)
    return _to_float(v, key)


_NUM = {"type": "number"}
_INT = {"type": "integer"}
_BOOL = {"type": "boolean"}
_STR = {"type": "string"}


def _d(base: dict, text: str) -> dict:
    return {**base, "description": text}


#: /link record fields, in order: name -> (converter, JSON-Schema property)
_LINK_SPEC: dict[str, tuple[Any, dict]] = {
    "round": (_to_int, _d(_INT, "control round index k")),
    "direction": (_to_direction, {"type": "string", "enum": ["ul", "dl"],
                                  "description": "ul: UAV -> helper, dl: helper -> UAV"}),
    "uav": (_to_int, _d(_INT, "UAV index n")),
    "t_send_s": (_to_float, _d(_NUM, "simulation time the transfer started [s]")),
    "t_deliver_s": (_to_float, _d(_NUM, "simulation time of delivery [s]; null when aborted")),
    "airtime_s": (_to_float, _d(_NUM, "time on air [s] (up to the cap when aborted)")),
    "payload_bits": (_to_int, _d(_INT, "payload bits (what the paper counts)")),
    "header_bits": (_to_int, _d(_INT, "wire header bits")),
    "timed_bits": (_to_int, _d(_INT, "bits the emulator timed")),
    "rate_bps": (_to_float, _d(_NUM, "Shannon rate used [bit/s]")),
    "pathloss_db": (_to_float, _d(_NUM, "path loss [dB]")),
    "snr_db": (_to_float, _d(_NUM, "SNR [dB]")),
    "los": (_to_bool, _d(_BOOL, "line of sight for this transfer")),
    "tx_power_dbm": (_to_float, _d(_NUM, "transmit power [dBm]")),
    "max_delay_s": (_to_float, _d(_NUM, "delay cap T_max for this direction [s]")),
    "delivered": (_to_bool, _d(_BOOL, "false when aborted at the cap")),
    "age_s": (_to_float, _d(_NUM, "age of the information the receiver uses after this "
                                  "transfer [s]; null if it never had any")),
    "wall_transport_s": (_to_float, _d(_NUM, "measured zenoh transit, wall clock [s]; null "
                                             "if none")),
    "switch_s": (_to_float, _d(_NUM, "dl: seconds after the round start t_k at which the UAV's "
                                     "new action takes effect (t_deliver_s - t_k, or the DL "
                                     "phase end - t_k when aborted); null on ul")),
}
LINK_FIELDS: tuple[str, ...] = tuple(_LINK_SPEC)
_LINK_CONVERTERS = tuple((k, conv) for k, (conv, _) in _LINK_SPEC.items())
_LINK_KEYSET = frozenset(LINK_FIELDS)

_ROUND_SPEC: dict[str, tuple[Any, dict]] = {
    "round": (_to_int, _d(_INT, "control round index k")),
    "t_s": (_to_float, _d(_NUM, "simulation time at the start of the round [s]")),
    "ul_phase_s": (_to_float, _d(_NUM, "uplink phase duration [s]")),
    "dl_phase_s": (_to_float, _d(_NUM, "downlink phase duration [s]")),
    "interval_s": (_to_float, _d(_NUM, "control interval max(T_min, UL + DL) [s]")),
}
ROUND_FIELDS: tuple[str, ...] = tuple(_ROUND_SPEC)

_DROP_SPEC: dict[str, tuple[Any, dict]] = {
    "t_s": (_to_float, _d(_NUM, "simulation time the message was dropped [s]")),
    "key": (_to_str, _d(_STR, "zenoh key expression it arrived on")),
    "reason": (_to_str, _d(_STR, "why it was dropped")),
    "bytes": (_to_int, _d(_INT, "size of the dropped message [bytes]")),
}
DROP_FIELDS: tuple[str, ...] = tuple(_DROP_SPEC)


def _object_schema(title: str, description: str, spec: Mapping[str, tuple[Any, dict]], *,
                   additional: Any = False, extra_props: Mapping[str, dict] | None = None,
                   pattern_props: Mapping[str, dict] | None = None,
                   extra_required: Iterable[str] = ()) -> dict:
    props = {k: prop for k, (_, prop) in spec.items()}
    props.update(extra_props or {})
    schema: dict[str, Any] = {
        "$schema": _SCHEMA_URI,
        "$comment": _NULLABLE_NOTE,
        "title": title,
        "description": description,
        "type": "object",
        "properties": props,
        "required": [*spec, *extra_required],
        "additionalProperties": additional,
    }
    if pattern_props:
        schema["patternProperties"] = dict(pattern_props)
    return schema


def _nested_number_array(depth: int, description: str) -> dict:
    node: dict[str, Any] = {"type": "number"}
    for _ in range(depth):
        node = {"type": "array", "items": node}
    node["description"] = description
    return node


def _exact(*names: str) -> str:
    return "^(" + "|".join(names) + ")$"


LINK_SCHEMA = _object_schema("uav_cosim.Link", "One UL or DL transfer.", _LINK_SPEC)
ROUND_SCHEMA = _object_schema(
    "uav_cosim.Round", "One control round; extra numeric fields may follow.", _ROUND_SPEC,
    additional={"type": "number"})
DROP_SCHEMA = _object_schema(
    "uav_cosim.Drop", "A dropped or malformed wire message.", _DROP_SPEC,
    additional={"type": ["number", "string", "boolean", "null"]})
STATE_SCHEMA = _object_schema(
    "uav_cosim.UavState", "UAV kinematic state at t_s.",
    {"t_s": (None, _d(_NUM, "simulation time [s]"))},
    extra_props={"arrived": {"type": "array", "items": _BOOL,
                             "description": "per UAV: has reached its destination"}},
    pattern_props={
        _exact("positions"): _nested_number_array(2, "[[x, y, z], ...] per UAV [m]"),
        _exact("velocities"): _nested_number_array(2, "[[vx, vy(, vz)], ...] per UAV [m/s]"),
    },
    extra_required=("positions", "velocities", "arrived"))
ATTENTION_SCHEMA = _object_schema(
    "uav_cosim.Attention", "Helper attention scores for one round.",
    {"round": (None, _d(_INT, "control round index k")),
     "t_s": (None, _d(_NUM, "simulation time [s]")),
     "method": (None, _d(_STR, "message function, e.g. MHA_3 or ISHA_3"))},
    extra_props={"n_agents": _d(_INT, "N"), "n_heads": _d(_INT, "H (heads or iterations)")},
    pattern_props={_exact("scores"): _nested_number_array(
        3, "scores[n][h][j]: weight agent n puts on agent j in head/iteration h; null "
           "where not finite")},
    extra_required=("scores",))


def _xyz_schema() -> dict:
    return {"type": "object", "properties": {"x": _NUM, "y": _NUM, "z": _NUM}}


def _scene_update_schema() -> dict:
    time = {"type": "object", "properties": {"sec": _INT, "nsec": _INT}}
    vec3 = _xyz_schema()
    quat = {"type": "object", "properties": {"x": _NUM, "y": _NUM, "z": _NUM, "w": _NUM}}
    pose = {"type": "object", "properties": {"position": vec3, "orientation": quat}}
    color = {"type": "object", "properties": {"r": _NUM, "g": _NUM, "b": _NUM, "a": _NUM}}

    def arr(item: dict) -> dict:
        return {"type": "array", "items": item}

    def obj(**props: dict) -> dict:
        return {"type": "object", "properties": props}

    arrow = obj(pose=pose, shaft_length=_NUM, shaft_diameter=_NUM, head_length=_NUM,
                head_diameter=_NUM, color=color)
    cube = obj(pose=pose, size=vec3, color=color)
    sphere = obj(pose=pose, size=vec3, color=color)
    cylinder = obj(pose=pose, size=vec3, bottom_scale=_NUM, top_scale=_NUM, color=color)
    line = obj(type=_d(_INT, "0 LINE_STRIP, 1 LINE_LOOP, 2 LINE_LIST"), pose=pose,
               thickness=_NUM, scale_invariant=_BOOL, points=arr(vec3), color=color,
               colors=arr(color), indices=arr(_INT))
    triangles = obj(pose=pose, points=arr(vec3), color=color, colors=arr(color),
                    indices=arr(_INT))
    text = obj(pose=pose, billboard=_BOOL, font_size=_NUM, scale_invariant=_BOOL, color=color,
               text=_STR)
    model = obj(pose=pose, scale=vec3, color=color, override_color=_BOOL, url=_STR,
                media_type=_STR, data=_d(_STR, "base64") | {"contentEncoding": "base64"})
    entity = obj(timestamp=time, frame_id=_STR, id=_STR, lifetime=time, frame_locked=_BOOL,
                 metadata=arr(obj(key=_STR, value=_STR)), arrows=arr(arrow), cubes=arr(cube),
                 spheres=arr(sphere), cylinders=arr(cylinder), lines=arr(line),
                 triangles=arr(triangles), texts=arr(text), models=arr(model))
    deletion = obj(timestamp=time, type=_d(_INT, "0 MATCHING_ID, 1 ALL"), id=_STR)
    return {
        "$schema": _SCHEMA_URI,
        "title": "foxglove.SceneUpdate",
        "description": "An update to the entities displayed in a 3D scene (subset written by "
                       "uav-cosim; enums as integers).",
        "type": "object",
        "properties": {"deletions": arr(deletion), "entities": arr(entity)},
    }


SCENE_UPDATE_SCHEMA = _scene_update_schema()

#: topic -> (schema name, schema)
CHANNEL_SCHEMAS: dict[str, tuple[str, dict]] = {
    TOPIC_LINK: ("uav_cosim.Link", LINK_SCHEMA),
    TOPIC_ROUND: ("uav_cosim.Round", ROUND_SCHEMA),
    TOPIC_POSES: ("foxglove.SceneUpdate", SCENE_UPDATE_SCHEMA),
    TOPIC_STATE: ("uav_cosim.UavState", STATE_SCHEMA),
    TOPIC_ATTENTION: ("uav_cosim.Attention", ATTENTION_SCHEMA),
    TOPIC_DROPS: ("uav_cosim.Drop", DROP_SCHEMA),
}

# ------------------------------------------------------------------------------------------
# helpers

_encode = json.JSONEncoder(separators=(",", ":"), allow_nan=False, ensure_ascii=False).encode


def _ns(t_s: Any, what: str = "t_s") -> int:
    t = float(t_s)
    if not math.isfinite(t) or t < 0.0:
        raise ValueError(f"{what} must be a finite, non-negative simulation time, got {t_s!r}")
    return int(round(t * 1e9))


def _stamp(ns: int) -> dict:
    return {"sec": ns // 1_000_000_000, "nsec": ns % 1_000_000_000}


def best_compression() -> CompressionType:
    """zstd if the installed mcap can write it, else lz4, else none (no extra packages)."""
    if getattr(_mcap_writer, "zstandard", None) is not None:
        return CompressionType.ZSTD
    if getattr(_mcap_writer, "lz4", None) is not None:
        return CompressionType.LZ4
    return CompressionType.NONE


_COMPRESSION_NAMES = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4,
                      "none": CompressionType.NONE}


def _metadata_str(v: Any) -> str:
    if isinstance(v, str):
        return v
    return json.dumps(to_jsonable(v), separators=(",", ":"), default=str)


@contextlib.contextmanager
def _sigint_deferred():
    """Hold off Ctrl-C while the trace is being finished (main thread only); re-raise after."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    hits: list[int] = []
    try:
        previous = signal.signal(signal.SIGINT, lambda signum, frame: hits.append(signum))
    except (ValueError, OSError):  # not allowed here (embedded interpreter, ...)
        yield
        return
    try:
        yield
    finally:
        signal.signal(signal.SIGINT,
                      previous if previous is not None else signal.default_int_handler)
        if hits:
            raise KeyboardInterrupt


def _as_rows(a: Any, width: tuple[int, ...], what: str):
    import numpy as np

    arr = np.asarray(a, dtype=float)
    if arr.ndim != 2 or arr.shape[1] not in width:
        raise ValueError(f"{what} must have shape (N, {' or '.join(map(str, width))}), "
                         f"got {arr.shape}")
    return arr


def _point(a: Any, what: str):
    import numpy as np

    arr = np.asarray(a, dtype=float).reshape(-1)
    if arr.shape[0] == 2:
        arr = np.append(arr, 0.0)
    if arr.shape[0] != 3:
        raise ValueError(f"{what} must have 2 or 3 coordinates, got {arr.shape[0]}")
    return arr


def _finite_list(arr) -> list:
    """ndarray -> nested list with non-finite entries as None."""
    import numpy as np

    arr = np.asarray(arr, dtype=float)
    if np.isfinite(arr).all():
        return arr.tolist()
    obj = arr.astype(object)
    obj[~np.isfinite(arr)] = None
    return obj.tolist()


def _vec(x: float, y: float, z: float) -> dict:
    return {"x": x, "y": y, "z": z}


_IDENTITY_Q = {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}


def _quat_x_to(v) -> dict:
    """Quaternion rotating +x onto the unit vector v (arrows point along +x)."""
    vx, vy, vz = (float(c) for c in v)
    w = 1.0 + vx
    if w < 1e-9:  # v is -x: half turn about z
        return {"x": 0.0, "y": 0.0, "z": 1.0, "w": 0.0}
    qx, qy, qz = 0.0, -vz, vy
    n = math.sqrt(w * w + qy * qy + qz * qz)
    return {"x": qx / n, "y": qy / n, "z": qz / n, "w": w / n}


def _color(r: float, g: float, b: float, a: float = 1.0) -> dict:
    return {"r": r, "g": g, "b": b, "a": a}


_C_FLYING = _color(0.20, 0.55, 1.00)
_C_ARRIVED = _color(0.15, 0.80, 0.30)
_C_ARROW = _color(1.00, 0.85, 0.20)
_C_DEST = _color(0.95, 0.25, 0.25, 0.35)
_C_BS = _color(0.75, 0.75, 0.75)
_C_TEXT = _color(1.0, 1.0, 1.0)


def _entity(ns: int, ent_id: str, *, metadata: dict | None = None, **prims: list) -> dict:
    ent = {"timestamp": _stamp(ns), "frame_id": FRAME_ID, "id": ent_id,
           "lifetime": {"sec": 0, "nsec": 0}, "frame_locked": False,
           "metadata": [{"key": k, "value": v} for k, v in (metadata or {}).items()]}
    for kind in ("arrows", "cubes", "spheres", "cylinders", "lines", "triangles", "texts",
                 "models"):
        ent[kind] = prims.get(kind, [])
    return ent


# ------------------------------------------------------------------------------------------
# writer


def _required(record: Mapping[str, Any], converters) -> dict[str, Any]:
    """The required fields of a record, converted; a missing one raises KeyError(<name>)."""
    msg = {}
    for key, conv in converters:
        try:
            v = record[key]
        except KeyError:
            raise KeyError(key) from None
        msg[key] = conv(v, key)
    return msg


class TraceWriter:
    """Write a uav-cosim trace to ``path`` (an ``.mcap`` file), atomically.

    Use it as a context manager; the file appears at ``path`` when the block ends, also when
    the block raises (then with ``interrupted: "true"`` in the metadata)::

        with TraceWriter("runs/x/trace.mcap", metadata={"method": "ISHA_3"}) as tw:
            tw.round({...}); tw.link({...}); tw.poses(t, pos, vel, arrived, bs, dest)

    ``metadata`` values are stored as strings (non-strings as compact JSON) in the MCAP
    metadata record ``"uav-cosim"``, which is written when the trace is closed together with
    ``interrupted``, ``error`` (if any), ``time_base``, ``trace_format`` and
    ``message_counts``; :meth:`set_metadata` adds keys until then.

    ``compression``: ``"auto"`` (zstd, else lz4, else none -- what the installed mcap can
    write), ``"zstd"``, ``"lz4"`` or ``"none"``. ``marker_size_m`` is the UAV sphere diameter
    in the 3D view, ``arrow_seconds`` scales velocity arrows (length = speed x seconds),
    ``arrival_radius_m`` (optional) sizes the destination sphere.

    Methods are thread-safe (one lock); times must be finite and non-negative.
    """

    _RESERVED = frozenset({"interrupted", "error", "time_base", "trace_format",
                           "message_counts"})

    def __init__(self, path: str | os.PathLike[str], *, metadata: Mapping[str, Any] | None = None,
                 compression: str = "auto", chunk_size: int = 1024 * 1024,
                 marker_size_m: float = 20.0, arrow_seconds: float = 5.0,
                 arrival_radius_m: float | None = None) -> None:
        self.path = Path(path)
        self._metadata: dict[str, str] = {}
        self.set_metadata(**dict(metadata or {}))
        if compression == "auto":
            self.compression = best_compression()
        else:
            try:
                self.compression = _COMPRESSION_NAMES[compression]
            except KeyError:
                raise ValueError(f"compression must be auto, zstd, lz4 or none, "
                                 f"got {compression!r}") from None
        self.marker_size_m = float(marker_size_m)
        self.arrow_seconds = float(arrow_seconds)
        self.arrival_radius_m = None if arrival_radius_m is None else float(arrival_radius_m)
        self._lock = threading.Lock()
        self._closed = False
        self._counts: dict[str, int] = {t: 0 for t in TOPICS}
        self._tmp = temp_path_for(self.path)
        self._fh = open(self._tmp, "wb")
        try:
            # mcap 1.6: pass an open binary file; a str path is opened by the Writer, but a
            # pathlib.Path would be mistaken for a stream. finish() does not close our handle.
            self._writer = Writer(self._fh, chunk_size=chunk_size, compression=self.compression)
            self._writer.start(profile="", library=f"uav-cosim ({_mcap_writer.LIBRARY_IDENTIFIER})")
            self._channels: dict[str, int] = {}
            for topic, (name, schema) in CHANNEL_SCHEMAS.items():
                sid = self._writer.register_schema(
                    name=name, encoding=SchemaEncoding.JSONSchema,
                    data=json.dumps(schema, separators=(",", ":")).encode())
                self._channels[topic] = self._writer.register_channel(
                    topic=topic, message_encoding=MessageEncoding.JSON, schema_id=sid)
        except BaseException:
            self._fh.close()
            discard_temp(self._tmp)
            raise

    # -- context manager ------------------------------------------------------------------
    def __enter__(self) -> TraceWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> bool:
        if exc_type is None:
            self.close()
        else:
            error = exc_type.__name__ if not str(exc) else f"{exc_type.__name__}: {exc}"
            self.close(interrupted=True, error=error)
        return False

    @property
    def closed(self) -> bool:
        return self._closed

    @property
    def message_counts(self) -> dict[str, int]:
        return dict(self._counts)

    def set_metadata(self, **items: Any) -> None:
        """Add or replace keys of the ``uav-cosim`` metadata record (written on close)."""
        bad = self._RESERVED.intersection(items)
        if bad:
            raise ValueError(f"metadata keys reserved by the trace writer: {sorted(bad)}")
        for k, v in items.items():
            self._metadata[str(k)] = _metadata_str(v)

    # -- low level ------------------------------------------------------------------------
    def _write(self, topic: str, msg: dict, log_ns: int, publish_ns: int | None = None) -> None:
        data = _encode(msg).encode()
        with self._lock:
            if self._closed:
                raise RuntimeError(f"trace {self.path} is closed")
            seq = self._counts[topic]
            self._writer.add_message(channel_id=self._channels[topic], log_time=log_ns,
                                     data=data,
                                     publish_time=log_ns if publish_ns is None else publish_ns,
                                     sequence=seq)
            self._counts[topic] = seq + 1

    def flush(self) -> None:
        """Write the open chunk to disk (keeps more of the trace if the process is killed
        outright; costs compression ratio if done often)."""
        with self._lock:
            if not self._closed:
                self._writer.flush()

    # -- channels -------------------------------------------------------------------------
    def link(self, record: Mapping[str, Any]) -> None:
        """One /link transfer record with exactly :data:`LINK_FIELDS`.

        A missing field raises ``KeyError(<name>)``; an unknown one ``ValueError``; a wrongly
        typed one ``TypeError``; ``delivered`` must agree with ``t_deliver_s`` being set."""
        msg = _required(record, _LINK_CONVERTERS)
        if len(record) != len(_LINK_KEYSET):
            extra = sorted(str(k) for k in record if k not in _LINK_KEYSET)
            raise ValueError(f"/link record has unknown fields {extra}; allowed: {LINK_FIELDS}")
        t_send, t_del = msg["t_send_s"], msg["t_deliver_s"]
        if t_send is None:
            raise ValueError("/link field 't_send_s' must be finite")
        if msg["delivered"]:
            if t_del is None:
                raise ValueError("/link record is delivered but t_deliver_s is null")
            end = t_del
        else:
            if t_del is not None:
                raise ValueError("/link record is not delivered but has a t_deliver_s")
            spent = [x for x in (msg["airtime_s"], msg["max_delay_s"]) if x is not None]
            end = t_send + (min(spent) if spent else 0.0)
        self._write(TOPIC_LINK, msg, _ns(end, "link end time"), _ns(t_send, "t_send_s"))

    def round(self, record: Mapping[str, Any]) -> None:
        """One /round record: :data:`ROUND_FIELDS` plus optional extra numeric fields."""
        msg = _required(record, ((k, c) for k, (c, _) in _ROUND_SPEC.items()))
        for key, v in record.items():
            if key not in msg:
                if not isinstance(key, str):
                    raise TypeError(f"/round field names must be strings, got {key!r}")
                if v is not None and (isinstance(v, (str, bytes, bool))
                                      or getattr(v, "dtype", None) is not None
                                      and v.dtype.kind == "b"):
                    raise TypeError(f"extra /round field {key!r} must be numeric, got {v!r}")
                msg[key] = _scalar_extra(v, key)
        self._write(TOPIC_ROUND, msg, _ns(record["t_s"]))

    def drop(self, record: Mapping[str, Any]) -> None:
        """One /drops record: ``t_s, key, reason, bytes`` (+ optional scalar extras)."""
        msg = _required(record, ((k, c) for k, (c, _) in _DROP_SPEC.items()))
        for key, v in record.items():
            if key not in msg:
                msg[str(key)] = _scalar_extra(v, str(key))
        self._write(TOPIC_DROPS, msg, _ns(record["t_s"]))

    def attention(self, round: int, t_s: float, method: str, scores: Any) -> None:
        """Attention scores ``[N][H][N]`` of one round on /helper/attention."""
        import numpy as np

        arr = np.asarray(scores, dtype=float)
        if arr.ndim != 3:
            raise ValueError(f"scores must be 3-D [N][H][N], got shape {arr.shape}")
        msg = {"round": _to_int(round, "round"), "t_s": float(t_s),
               "method": _to_str(method, "method"), "n_agents": int(arr.shape[0]),
               "n_heads": int(arr.shape[1]), "scores": _finite_list(arr)}
        self._write(TOPIC_ATTENTION, msg, _ns(t_s))

    def poses(self, t_s: float, positions: Any, velocities: Any, arrived: Any,
              bs_position_m: Any, destination_m: Any) -> None:
        """UAV positions (N, 3) [m], velocities (N, 2 or 3) [m/s], arrived (N,), the base
        station (2 or 3 coordinates) and the destination (one point or one per UAV).

        Writes a ``foxglove.SceneUpdate`` on /uav/poses and plain JSON on /uav/state."""
        import numpy as np

        ns = _ns(t_s)
        pos = _as_rows(positions, (3,), "positions")
        vel = _as_rows(velocities, (2, 3), "velocities")
        n = pos.shape[0]
        if vel.shape[0] != n:
            raise ValueError(f"velocities has {vel.shape[0]} rows, positions {n}")
        arr = np.asarray(arrived).reshape(-1)
        if arr.shape[0] != n:
            raise ValueError(f"arrived has {arr.shape[0]} entries, positions {n}")
        arr_b = [bool(a) for a in arr]
        bs = _point(bs_position_m, "bs_position_m")
        dest = np.asarray(destination_m, dtype=float)
        dests = [_point(dest, "destination_m")] if dest.ndim <= 1 else \
            [_point(d, "destination_m") for d in dest]

        self._write(TOPIC_STATE, {"t_s": float(t_s), "positions": _finite_list(pos),
                                  "velocities": _finite_list(vel), "arrived": arr_b}, ns)

        size = self.marker_size_m
        v3 = np.zeros((n, 3))
        v3[:, : vel.shape[1]] = vel
        entities = []
        for i in range(n):
            p = pos[i]
            if not np.isfinite(p).all():
                continue
            pose = {"position": _vec(*map(float, p)), "orientation": _IDENTITY_Q}
            sphere = {"pose": pose, "size": _vec(size, size, size),
                      "color": _C_ARRIVED if arr_b[i] else _C_FLYING}
            arrows = []
            v = v3[i]
            speed = float(np.linalg.norm(v)) if np.isfinite(v).all() else 0.0
            if speed > 1e-9:
                length = speed * self.arrow_seconds
                arrows.append({"pose": {"position": pose["position"],
                                        "orientation": _quat_x_to(v / speed)},
                               "shaft_length": 0.75 * length, "shaft_diameter": 0.15 * size,
                               "head_length": 0.25 * length, "head_diameter": 0.35 * size,
                               "color": _C_ARROW})
            label = {"pose": {"position": _vec(float(p[0]), float(p[1]), float(p[2]) + size),
                              "orientation": _IDENTITY_Q},
                     "billboard": True, "font_size": 14.0, "scale_invariant": True,
                     "color": _C_TEXT, "text": f"UAV {i}"}
            entities.append(_entity(ns, f"uav/{i}", spheres=[sphere], arrows=arrows,
                                    texts=[label],
                                    metadata={"arrived": "true" if arr_b[i] else "false",
                                              "speed_mps": f"{speed:.3f}"}))
        d_size = 2.0 * self.arrival_radius_m if self.arrival_radius_m else 1.5 * size
        for j, d in enumerate(dests):
            ent_id = "destination" if len(dests) == 1 else f"destination/{j}"
            entities.append(_entity(ns, ent_id, spheres=[{
                "pose": {"position": _vec(*map(float, d)), "orientation": _IDENTITY_Q},
                "size": _vec(d_size, d_size, d_size), "color": _C_DEST}]))
        height = float(bs[2]) if bs[2] > 0 else 10.0
        entities.append(_entity(ns, "base_station", cylinders=[{
            "pose": {"position": _vec(float(bs[0]), float(bs[1]), height / 2.0),
                     "orientation": _IDENTITY_Q},
            "size": _vec(0.5 * size, 0.5 * size, height), "bottom_scale": 1.0,
            "top_scale": 0.4, "color": _C_BS}], texts=[{
                "pose": {"position": _vec(float(bs[0]), float(bs[1]), height + size),
                         "orientation": _IDENTITY_Q},
                "billboard": True, "font_size": 14.0, "scale_invariant": True,
                "color": _C_TEXT, "text": "BS"}]))
        self._write(TOPIC_POSES, {"deletions": [], "entities": entities}, ns)

    # -- closing --------------------------------------------------------------------------
    def close(self, *, interrupted: bool = False, error: str | None = None) -> Path | None:
        """Finish the MCAP file and move it onto ``path``; idempotent.

        Returns the final path, or None when it was already closed. If finishing itself fails
        the temporary file is removed and the error propagates."""
        with self._lock:
            if self._closed:
                return None
            self._closed = True
        with _sigint_deferred():
            try:
                md = dict(self._metadata)
                md["interrupted"] = "true" if interrupted else "false"
                if error is not None:
                    md["error"] = error
                md["time_base"] = "simulation time, ns since episode start"
                md["trace_format"] = TRACE_FORMAT
                md["message_counts"] = json.dumps(self._counts, separators=(",", ":"))
                self._writer.add_metadata(METADATA_NAME, md)
                self._writer.finish()
                self._fh.close()
                commit_temp(self._tmp, self.path)  # fsync file and directory, then rename
            except BaseException:
                with contextlib.suppress(Exception):
                    self._fh.close()
                discard_temp(self._tmp)
                raise
        return self.path

    # compatibility with the mcap vocabulary
    finish = close


# ------------------------------------------------------------------------------------------
# reading


class JsonDecoderFactory(DecoderFactory):
    """mcap 1.6 ships no JSON decoder: this one decodes every ``json`` channel."""

    def decoder_for(self, message_encoding, schema):
        if message_encoding == MessageEncoding.JSON:
            return json.loads
        return None


def read_trace(path: str | os.PathLike[str],
               topics: Iterable[str] | str | None = None) -> dict[str, list[tuple[int, dict]]]:
    """Decode a trace: topic -> [(log_time_ns, message dict), ...] in log-time order.

    Every requested topic (all channels of the file when ``topics`` is None) is a key, also
    when it has no messages."""
    if isinstance(topics, str):
        topics = [topics]
    wanted = None if topics is None else list(topics)
    with open(path, "rb") as fh:
        reader = make_reader(fh, decoder_factories=[JsonDecoderFactory()])
        out: dict[str, list[tuple[int, dict]]] = {}
        if wanted is None:
            summary = reader.get_summary()
            if summary is not None:
                for ch in summary.channels.values():
                    out.setdefault(ch.topic, [])
        else:
            for t in wanted:
                out[t] = []
        for _schema, channel, message, decoded in reader.iter_decoded_messages(topics=wanted):
            out.setdefault(channel.topic, []).append((message.log_time, decoded))
    return out


def read_metadata(path: str | os.PathLike[str]) -> dict[str, dict[str, str]]:
    """MCAP metadata records by name (a later record of the same name updates the earlier)."""
    out: dict[str, dict[str, str]] = {}
    with open(path, "rb") as fh:
        for rec in make_reader(fh).iter_metadata():
            out.setdefault(rec.name, {}).update(rec.metadata)
    return out


_FLOAT_LINK = [k for k, (c, _) in _LINK_SPEC.items() if c is _to_float]
_INT_LINK = [k for k, (c, _) in _LINK_SPEC.items() if c is _to_int]
_BOOL_LINK = [k for k, (c, _) in _LINK_SPEC.items() if c is _to_bool]


def link_records_frame(path: str | os.PathLike[str]):
    """/link records as a pandas DataFrame: columns :data:`LINK_FIELDS` then ``log_time_ns``;
    nulls are NaN in the float columns."""
    import pandas as pd

    rows = [{**rec, "log_time_ns": ns} for ns, rec in read_trace(path, [TOPIC_LINK])[TOPIC_LINK]]
    df = pd.DataFrame.from_records(rows, columns=[*LINK_FIELDS, "log_time_ns"])
    for k in _FLOAT_LINK:
        df[k] = pd.to_numeric(df[k], errors="coerce").astype("float64")
    for k in [*_INT_LINK, "log_time_ns"]:
        df[k] = df[k].astype("int64")
    for k in _BOOL_LINK:
        df[k] = df[k].astype(bool)
    df["direction"] = df["direction"].astype(object)
    return df
