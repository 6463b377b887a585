"""The trace writer: :class:`TraceWriter` writes one uav-cosim trace (an MCAP file) atomically.

See :mod:`cosim.trace` for the channels, the time base, nulls, what an interrupt leaves and the
writer thread that compresses and writes the chunks.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import signal
import threading
import weakref
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import msgspec
from mcap import writer as _mcap_writer
from mcap.well_known import MessageEncoding, SchemaEncoding
from mcap.writer import CompressionType, Writer

from cosim.atomic import commit_temp, discard_temp, temp_path_for, to_jsonable
from cosim.trace import chunks
from cosim.trace.scene import ScenePainter, SceneStyle, as_rows, point, points
from cosim.trace.schemas import (
    CHANNEL_SCHEMAS,
    DROP_CONVERTERS,
    METADATA_NAME,
    ROUND_CONVERTERS,
    TOPIC_ATTENTION,
    TOPIC_DROPS,
    TOPIC_LINK,
    TOPIC_POSES,
    TOPIC_ROUND,
    TOPIC_STATE,
    TOPICS,
    TRACE_FORMAT,
    finite_list,
    link_message,
    required,
    scalar_extra,
    to_int,
    to_str,
)

__all__ = ["TraceWriter", "best_compression", "channel_definitions", "tapped"]

def _numpy_scalar(obj: Any) -> Any:
    """msgspec encodes only the builtin types: a numpy scalar becomes its Python value."""
    item = getattr(obj, "item", None)
    if item is None:
        raise TypeError(f"cannot write a {type(obj).__name__} to a trace: {obj!r}")
    return item()


# msgspec writes compact JSON as json.dumps does, five times faster (floats in a shortest
# round-trip form, though not always spelled as repr spells them: 1e-05 is 0.00001); the
# converters of every channel have already replaced non-finite numbers by null.
_encode = msgspec.json.Encoder(enc_hook=_numpy_scalar).encode


def _ns(t_s: Any, what: str = "t_s") -> int:
    t = float(t_s)
    if not math.isfinite(t) or t < 0.0:
        raise ValueError(f"{what} must be a finite, non-negative simulation time, got {t_s!r}")
    return int(round(t * 1e9))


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


def channel_definitions() -> list[tuple[str, str, str, bytes, str]]:
    """``(topic, schema name, schema encoding, schema bytes, message encoding)`` of every trace
    channel, in :data:`TOPICS` order: what every trace file declares, and the live view too."""
    return [(topic, name, SchemaEncoding.JSONSchema,
             json.dumps(schema, separators=(",", ":")).encode(), MessageEncoding.JSON)
            for topic, (name, schema) in CHANNEL_SCHEMAS.items()]


# Taps (the live view, cosim.trace.live): every message any TraceWriter of this process writes
# while a tap is installed is also handed to it as (topic, JSON bytes, log time in ns).
_TAPS: list = []


@contextlib.contextmanager
def tapped(tap):
    """Install ``tap(topic, data, log_ns)`` for the duration of the block."""
    _TAPS.append(tap)
    try:
        yield tap
    finally:
        _TAPS.remove(tap)


# ------------------------------------------------------------------------------------------
# writer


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

    ``background`` (default True): a writer thread compresses and writes the full chunks, so
    the calls only check, encode and append their message (see :mod:`cosim.trace`); the file
    has the same bytes either way. At most a few chunks wait for it (the caller then waits),
    :meth:`close` writes them all before finishing the file, and a failure of the thread
    (disk full, ...) is raised by the next call or by :meth:`close`, which then removes the
    temporary file. :attr:`background` says whether the thread runs (not with an mcap whose
    Writer the fast path does not know: then every call writes, as with ``False``).

    Methods are thread-safe (one lock); times must be finite and non-negative.
    """

    _RESERVED = frozenset({"interrupted", "error", "time_base", "trace_format",
                           "message_counts"})

    def __init__(self, path: str | os.PathLike[str], *, metadata: Mapping[str, Any] | None = None,
                 compression: str = "auto", chunk_size: int = 1024 * 1024,
                 marker_size_m: float = 20.0, arrow_seconds: float = 5.0,
                 arrival_radius_m: float | None = None, background: bool = True) -> None:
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
        self._painter = ScenePainter(SceneStyle(
            self.marker_size_m, self.arrow_seconds, self.arrival_radius_m), _encode)
        self._lock = threading.Lock()
        self._closed = False
        self._failure_raised = False
        self._counts: dict[str, int] = {t: 0 for t in TOPICS}
        self._chunks: chunks.ChunkThread | None = None
        self._full = False  # the open chunk is full: hand it over once the message is counted
        self._tmp = temp_path_for(self.path)
        self._fh = open(self._tmp, "wb")
        try:
            # mcap 1.6: pass an open binary file; a str path is opened by the Writer, but a
            # pathlib.Path would be mistaken for a stream. finish() does not close our handle.
            self._writer = Writer(self._fh, chunk_size=chunk_size, compression=self.compression)
            self._writer.start(profile="", library=f"uav-cosim ({_mcap_writer.LIBRARY_IDENTIFIER})")
            self._channels: dict[str, int] = {}
            for topic, name, schema_encoding, schema, message_encoding in \
                    channel_definitions():
                sid = self._writer.register_schema(name=name, encoding=schema_encoding,
                                                   data=schema)
                self._channels[topic] = self._writer.register_channel(
                    topic=topic, message_encoding=message_encoding, schema_id=sid)
            inner = chunks.Internals(self._writer)
            if inner.ok and chunks.fast_path_ok(self.compression):
                self._inner = inner
                if background:
                    self._chunks = chunks.ChunkThread(inner, f"trace-writer {self.path.name}")
                    self._unclosed = weakref.finalize(self, chunks.ChunkThread.abandon,
                                                      self._chunks)
                    self._append = chunks.direct_appender(inner, self._chunk_is_full)
                else:
                    self._append = chunks.direct_appender(inner, inner.finalize)
            else:
                self._append = chunks.public_appender(self._writer)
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
    def background(self) -> bool:
        """Whether a writer thread compresses and writes the chunks."""
        return self._chunks is not None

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
    def _check_open(self) -> None:
        if self._closed:
            raise RuntimeError(f"trace {self.path} is closed")
        if self._chunks is not None and self._chunks.error is not None:
            self._raise_failure()

    def _raise_failure(self):
        """Raise the writer thread's failure: the exception itself the first time, then a
        RuntimeError saying so."""
        exc = self._chunks.error
        if not self._failure_raised:
            self._failure_raised = True
            raise exc
        raise RuntimeError(f"trace {self.path}: its writer thread failed ({exc!r})") from exc

    def _write(self, topic: str, msg: Any, log_ns: int, publish_ns: int | None = None) -> None:
        data = msg.encode() if isinstance(msg, str) else _encode(msg)
        with self._lock:
            self._check_open()
            seq = self._counts[topic]
            self._append(self._channels[topic], log_ns,
                         log_ns if publish_ns is None else publish_ns, seq, data)
            self._counts[topic] = seq + 1
            for tap in _TAPS:  # under the lock: a tap sees the file's order
                tap(topic, data, log_ns)
            if self._full:
                self._hand_over()

    def _chunk_is_full(self) -> None:
        self._full = True

    def _hand_over(self) -> None:
        """Hand the open chunk to the writer thread (under the lock), waiting for room in its
        queue. Ctrl-C is held off meanwhile, so that the chunk is either still open or queued
        (an interrupt before it leaves the chunk open: ``close`` finishes it)."""
        with _sigint_deferred():
            job = chunks.take_chunk(self._inner)
            if job is not None:
                self._chunks.queue.put(job)
            self._full = False

    def flush(self) -> None:
        """Write the open chunk to disk (keeps more of the trace if the process is killed
        outright; costs compression ratio if done often); with the writer thread, wait until
        it has written it."""
        with self._lock:
            if self._closed:
                return
            self._check_open()
            if self._chunks is None:
                self._writer.flush()
                return
            self._hand_over()
            done = threading.Event()
            self._chunks.queue.put(done)
        done.wait()
        if self._chunks.error is not None:
            with self._lock:
                self._raise_failure()

    # -- channels -------------------------------------------------------------------------
    def link(self, record: Mapping[str, Any]) -> None:
        """One /link transfer record with exactly :data:`LINK_FIELDS`.

        A missing field raises ``KeyError(<name>)``; an unknown one ``ValueError``; a wrongly
        typed one ``TypeError``; ``delivered`` must agree with ``t_deliver_s`` being set."""
        msg, end, t_send = link_message(record)
        self._write(TOPIC_LINK, msg, _ns(end, "link end time"), _ns(t_send, "t_send_s"))

    def round(self, record: Mapping[str, Any]) -> None:
        """One /round record: :data:`ROUND_FIELDS` plus optional extra numeric fields."""
        msg = required(record, ROUND_CONVERTERS)
        for key, v in record.items():
            if key not in msg:
                if not isinstance(key, str):
                    raise TypeError(f"/round field names must be strings, got {key!r}")
                if v is not None and (isinstance(v, (str, bytes, bool))
                                      or getattr(v, "dtype", None) is not None
                                      and v.dtype.kind == "b"):
                    raise TypeError(f"extra /round field {key!r} must be numeric, got {v!r}")
                msg[key] = scalar_extra(v, key)
        self._write(TOPIC_ROUND, msg, _ns(record["t_s"]))

    def drop(self, record: Mapping[str, Any]) -> None:
        """One /drops record: ``t_s, key, reason, bytes`` (+ optional scalar extras)."""
        msg = required(record, DROP_CONVERTERS)
        for key, v in record.items():
            if key not in msg:
                msg[str(key)] = scalar_extra(v, str(key))
        self._write(TOPIC_DROPS, msg, _ns(record["t_s"]))

    def attention(self, round: int, t_s: float, method: str, scores: Any) -> None:
        """Attention scores ``[N][H][N]`` of one round on /helper/attention, rounded to 6
        decimals: the helper computes them in float32, and their 17-digit doubles made this
        channel about two thirds of a trace at N = 64 (N * H * N numbers a round, 237 kB of JSON)
        and its slowest part."""
        import numpy as np

        arr = np.asarray(scores, dtype=float)
        if arr.ndim != 3:
            raise ValueError(f"scores must be 3-D [N][H][N], got shape {arr.shape}")
        arr = arr.round(6)
        msg = {"round": to_int(round, "round"), "t_s": float(t_s),
               "method": to_str(method, "method"), "n_agents": int(arr.shape[0]),
               "n_heads": int(arr.shape[1]), "scores": finite_list(arr)}
        self._write(TOPIC_ATTENTION, msg, _ns(t_s))

    def poses(self, t_s: float, positions: Any, velocities: Any, arrived: Any,
              bs_position_m: Any, destination_m: Any) -> None:
        """UAV positions (N, 3) [m], velocities (N, 2 or 3) [m/s], arrived (N,), the base
        station (2 or 3 coordinates) and the destination (one point or one per UAV).

        Writes a ``foxglove.SceneUpdate`` on /uav/poses and plain JSON on /uav/state."""
        import numpy as np

        ns = _ns(t_s)
        pos = as_rows(positions, (3,), "positions")
        vel = as_rows(velocities, (2, 3), "velocities")
        n = pos.shape[0]
        if vel.shape[0] != n:
            raise ValueError(f"velocities has {vel.shape[0]} rows, positions {n}")
        arr = np.asarray(arrived).reshape(-1)
        if arr.shape[0] != n:
            raise ValueError(f"arrived has {arr.shape[0]} entries, positions {n}")
        arr_b = [bool(a) for a in arr]
        bs = point(bs_position_m, "bs_position_m")
        dests = points(destination_m, "destination_m")

        self._write(TOPIC_STATE, {"t_s": float(t_s), "positions": finite_list(pos),
                                  "velocities": finite_list(vel), "arrived": arr_b}, ns)

        self._write(TOPIC_POSES, self._painter.paint(ns, pos, vel, arr_b, bs, dests), ns)

    # -- closing --------------------------------------------------------------------------
    def close(self, *, interrupted: bool = False, error: str | None = None) -> Path | None:
        """Finish the MCAP file and move it onto ``path``; idempotent.

        Every chunk queued for the writer thread is written first. Returns the final path, or
        None when it was already closed (or when its writer thread failed and a call has
        raised that already: the temporary file is removed). If finishing itself fails, or the
        writer thread did, the temporary file is removed and the error propagates."""
        with self._lock:
            if self._closed:
                return None
            self._closed = True
        with _sigint_deferred():
            try:
                if self._chunks is not None:
                    self._unclosed.detach()
                    self._chunks.stop()  # every chunk handed over is written
                    if self._chunks.error is not None:
                        if self._failure_raised:  # the run has been told: nothing to keep
                            self._abort()
                            return None
                        self._failure_raised = True
                        raise self._chunks.error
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
                self._abort()
                raise
        return self.path

    def _abort(self) -> None:
        with contextlib.suppress(Exception):
            self._fh.close()
        discard_temp(self._tmp)

    # compatibility with the mcap vocabulary
    finish = close
