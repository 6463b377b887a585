"""Reading traces back: every channel decoded (:func:`read_trace`), the metadata records
(:func:`read_metadata`) and the /link records as a typed table (:func:`link_records_frame`)."""

from __future__ import annotations

import json
import os
from collections.abc import Iterable

from mcap.decoder import DecoderFactory
from mcap.reader import make_reader
from mcap.well_known import MessageEncoding

from cosim.trace.schemas import (
    LINK_BOOL_FIELDS,
    LINK_FIELDS,
    LINK_FLOAT_FIELDS,
    LINK_INT_FIELDS,
    TOPIC_LINK,
)

__all__ = ["JsonDecoderFactory", "link_records_frame", "read_metadata", "read_trace"]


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


def link_records_frame(path: str | os.PathLike[str]):
    """/link records as a pandas DataFrame: columns :data:`LINK_FIELDS` then ``log_time_ns``;
    nulls are NaN in the float columns."""
    import pandas as pd

    rows = [{**rec, "log_time_ns": ns} for ns, rec in read_trace(path, [TOPIC_LINK])[TOPIC_LINK]]
    df = pd.DataFrame.from_records(rows, columns=[*LINK_FIELDS, "log_time_ns"])
    for k in LINK_FLOAT_FIELDS:
        df[k] = pd.to_numeric(df[k], errors="coerce").astype("float64")
    for k in [*LINK_INT_FIELDS, "log_time_ns"]:
        df[k] = df[k].astype("int64")
    for k in LINK_BOOL_FIELDS:
        df[k] = df[k].astype(bool)
    df["direction"] = df["direction"].astype(object)
    return df
