"""The 3D view of a trace: ``foxglove.SceneUpdate`` messages for ``/uav/poses``.

A sphere, a velocity arrow and a label per UAV, the destination(s) and the base station, in
frame ``world`` (:data:`~cosim.trace.schemas.FRAME_ID`). Enums are written as integers.
"""

from __future__ import annotations

import math
import re
from typing import Any

from cosim.trace.schemas import FRAME_ID

__all__ = ["JsonTemplate", "ScenePainter", "SceneStyle", "as_rows", "float_texts", "point",
           "points"]


def as_rows(a: Any, width: tuple[int, ...], what: str):
    import numpy as np

    arr = np.asarray(a, dtype=float)
    if arr.ndim != 2 or arr.shape[1] not in width:
        raise ValueError(f"{what} must have shape (N, {' or '.join(map(str, width))}), "
                         f"got {arr.shape}")
    return arr


def point(a: Any, what: str):
    import numpy as np

    arr = np.asarray(a, dtype=float).reshape(-1)
    if arr.shape[0] == 2:
        arr = np.append(arr, 0.0)
    if arr.shape[0] != 3:
        raise ValueError(f"{what} must have 2 or 3 coordinates, got {arr.shape[0]}")
    return arr


def points(a: Any, what: str) -> list:
    """One point (:func:`point`) or a list of them (rows): the 3-vectors of the scene. An
    ``(M, 2)`` or ``(M, 3)`` array (one destination per UAV) is converted all rows at once."""
    import numpy as np

    arr = np.asarray(a, dtype=float)
    if arr.ndim <= 1:
        return [point(arr, what)]
    if arr.ndim == 2 and arr.shape[1] in (2, 3):
        if arr.shape[1] == 2:
            arr = np.concatenate((arr, np.zeros((arr.shape[0], 1))), axis=1)
        return list(arr)
    return [point(row, what) for row in arr]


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


def _entity(ts: dict, ent_id, *, metadata: dict | None = None, **prims: list) -> dict:
    ent = {"timestamp": ts, "frame_id": FRAME_ID, "id": ent_id,
           "lifetime": {"sec": 0, "nsec": 0}, "frame_locked": False,
           "metadata": [{"key": k, "value": v} for k, v in (metadata or {}).items()]}
    for kind in ("arrows", "cubes", "spheres", "cylinders", "lines", "triangles", "texts",
                 "models"):
        ent[kind] = prims.get(kind, [])
    return ent


def _label(position: dict, text: str) -> dict:
    return {"pose": {"position": position, "orientation": _IDENTITY_Q},
            "billboard": True, "font_size": 14.0, "scale_invariant": True,
            "color": _C_TEXT, "text": text}


class SceneStyle:
    """Marker sizes: the UAV sphere diameter, the velocity arrow's seconds (length = speed x
    seconds) and the arrival radius that sizes the destination sphere (optional)."""

    def __init__(self, marker_size_m: float, arrow_seconds: float,
                 arrival_radius_m: float | None) -> None:
        self.marker_size_m = float(marker_size_m)
        self.arrow_seconds = float(arrow_seconds)
        self.arrival_radius_m = None if arrival_radius_m is None else float(arrival_radius_m)


def _uav_entity(ts: dict, ent_id, pos: dict, speed_text, color, arrow: dict | None,
                label_pos: dict, text, size: float, arrived_text) -> dict:
    sphere = {"pose": {"position": pos, "orientation": _IDENTITY_Q},
              "size": _vec(size, size, size), "color": color}
    return _entity(ts, ent_id, spheres=[sphere], arrows=[] if arrow is None else [arrow],
                   texts=[_label(label_pos, text)],
                   metadata={"arrived": arrived_text, "speed_mps": speed_text})


def _arrow(pos: dict, orientation: dict, shaft_length, head_length, size: float) -> dict:
    return {"pose": {"position": pos, "orientation": orientation},
            "shaft_length": shaft_length, "shaft_diameter": 0.15 * size,
            "head_length": head_length, "head_diameter": 0.35 * size, "color": _C_ARROW}


def _destination_entity(ts: dict, ent_id: str, d, d_size: float) -> dict:
    return _entity(ts, ent_id, spheres=[{
        "pose": {"position": _vec(*map(float, d)), "orientation": _IDENTITY_Q},
        "size": _vec(d_size, d_size, d_size), "color": _C_DEST}])


def _base_station_entity(ts: dict, bs, size: float) -> dict:
    height = float(bs[2]) if bs[2] > 0 else 10.0
    return _entity(ts, "base_station", cylinders=[{
        "pose": {"position": _vec(float(bs[0]), float(bs[1]), height / 2.0),
                 "orientation": _IDENTITY_Q},
        "size": _vec(0.5 * size, 0.5 * size, height), "bottom_scale": 1.0,
        "top_scale": 0.4, "color": _C_BS}],
        texts=[_label(_vec(float(bs[0]), float(bs[1]), height + size), "BS")])


# -- JSON templates ------------------------------------------------------------------------
# A SceneUpdate is rebuilt every round; building its dicts and encoding them cost more than the
# rest of a traced round. The same builders above, given holes instead of numbers, are encoded
# once; a round only formats its numbers into the holes (``repr`` of a float: the shortest text
# that reads back as the same double), so the message parses to the dicts' values.

_HOLE = re.compile(r'"\\u0000(\w+)\\u0000"')


def _reprs(values: list[float]) -> list[str]:
    return list(map(repr, values))


def _msgspec_reprs(values: list[float]) -> list[str]:
    """``repr`` of each float, by msgspec where it writes what ``repr`` writes: both write the
    shortest text that reads back as the same double, and spell it alike for 0 and for
    magnitudes in [1e-4, 1e16) (outside, msgspec writes 0.00001 for 1e-05 and 1e16 for 1e+16,
    and null for a non-finite one); the others are written by ``repr``. Eight times faster than
    ``repr`` one by one (the floats of a scene at N = 64 cost 0.4 ms that way)."""
    import numpy as np

    texts = _msgspec_encode(values).decode()[1:-1].split(",") if values else []
    a = np.abs(np.asarray(values, dtype=float))
    with np.errstate(invalid="ignore"):
        other = np.flatnonzero(~((a == 0.0) | ((a >= 1e-4) & (a < 1e16))))
    for k in other.tolist():
        texts[k] = repr(values[k])
    return texts


def _pick_float_texts():
    """:func:`_msgspec_reprs` if the installed msgspec spells these floats as ``repr`` does,
    else ``repr`` one by one."""
    global _msgspec_encode
    try:
        import msgspec

        _msgspec_encode = msgspec.json.Encoder().encode
        probe = [0.0, -0.0, 1.0, -2.5, 0.1, 1e-4, -1.2345678901234567e-4, 9.999999999999998e15,
                 123456789012345.67, 0.30000000000000004, 5e-324, 1e-05, 1e16, 1.5e300,
                 float("inf"), float("nan")]
        if _msgspec_reprs(probe) == _reprs(probe):
            return _msgspec_reprs
    except Exception:  # noqa: BLE001 - any surprise: the plain way
        pass
    return _reprs


_msgspec_encode = None
#: ``repr`` of each float of a list (the text a scene template writes for a number)
float_texts = _pick_float_texts()


def _hole(name: str) -> str:
    return f"\x00{name}\x00"


def _text(encoded: bytes | str) -> str:
    return encoded.decode() if isinstance(encoded, bytes) else encoded


class JsonTemplate:
    """JSON text with named holes: ``obj`` encoded with ``_hole(name)`` strings where values
    go; :meth:`fill` puts a JSON fragment in each (``{name: text}``)."""

    def __init__(self, obj: Any, encode) -> None:
        parts = _HOLE.split(_text(encode(obj)))
        self.literals, self.names = parts[0::2], parts[1::2]

    def fill(self, values: dict[str, str]) -> str:
        out = [self.literals[0]]
        for name, lit in zip(self.names, self.literals[1:], strict=True):
            out += (values[name], lit)
        return "".join(out)

    def positional(self) -> tuple[str, tuple[str, ...]]:
        """The template as a ``%``-format string with one ``%s`` per hole (the literal text
        escaped) and the hole names in order: ``fmt % tuple(values[n] for n in names)`` writes
        what :meth:`fill` writes, in one C call where :meth:`fill` is a loop."""
        fmt = "%s".join(lit.replace("%", "%%") for lit in self.literals)
        return fmt, tuple(self.names)


def _holes(*names: str) -> dict:
    return {n: _hole(n) for n in names}


_TS = {"sec": _hole("sec"), "nsec": _hole("nsec")}
_XYZ = ("x", "y", "z")


class _Format:
    """A :class:`JsonTemplate` ready to fill from a tuple of hole texts in ``slots`` order
    (a hole may occur more than once: ``itemgetter`` repeats it)."""

    def __init__(self, template: JsonTemplate, slots: tuple[str, ...]) -> None:
        import operator

        self.fmt, names = template.positional()
        order = [slots.index(name) for name in names]
        self.pick = operator.itemgetter(*order) if len(order) != 1 else \
            (lambda values, i=order[0]: (values[i],))

    def __call__(self, values) -> str:
        return self.fmt % self.pick(values)


_UAV_SLOTS = ("sec", "nsec", "id", "text", "color", "arrived", "speed", "px", "py", "pz", "lz",
              "qx", "qy", "qz", "qw", "shaft", "head")
_N_FLOATS = 10  # px .. head: written as repr, the shortest text that reads back the same
_ONE_BY_ONE_MAX = 12  # up to this many UAVs a scene is computed UAV by UAV, above with numpy


class ScenePainter:
    """Writes the SceneUpdate JSON of one instant from numbers (:meth:`paint`).

    Built once per trace writer: ``style`` fixes the marker sizes; the base station and
    destinations, which rarely change, are encoded once per value (:meth:`paint` re-encodes
    them only when they differ from the last call's). One thread paints at a time."""

    def __init__(self, style: SceneStyle, encode) -> None:
        self.style, self._encode = style, encode
        size = style.marker_size_m
        pos = {k: _hole("p" + k) for k in _XYZ}
        label = {"x": _hole("px"), "y": _hole("py"), "z": _hole("lz")}
        h = _holes("id", "speed", "color", "text", "arrived", "qx", "qy", "qz", "qw",
                   "shaft", "head")
        quat = {"x": h["qx"], "y": h["qy"], "z": h["qz"], "w": h["qw"]}
        arrow = _arrow(pos, quat, h["shaft"], h["head"], size)
        self._uav = {with_arrow: _Format(JsonTemplate(_uav_entity(
            _TS, h["id"], pos, h["speed"], h["color"], arrow if with_arrow else None, label,
            h["text"], size, h["arrived"]), encode), _UAV_SLOTS) for with_arrow in (False, True)}
        self._colors = {True: _text(encode(_C_ARRIVED)), False: _text(encode(_C_FLYING))}
        self._statics_key: tuple | None = None
        self._statics: _Format | None = None

    def _static_format(self, bs, dests: list) -> _Format:
        key = (tuple(bs.tolist()), tuple(tuple(d.tolist()) for d in dests))
        if key != self._statics_key:
            style = self.style
            size = style.marker_size_m
            d_size = 2.0 * style.arrival_radius_m if style.arrival_radius_m else 1.5 * size
            ids = ["destination"] if len(dests) == 1 else \
                [f"destination/{j}" for j in range(len(dests))]
            ents = [_destination_entity(_TS, i, d, d_size) for i, d in zip(ids, dests, strict=True)]
            ents.append(_base_station_entity(_TS, bs, size))
            self._statics_key = key
            self._statics = _Format(JsonTemplate(ents, self._encode), ("sec", "nsec"))
        return self._statics

    def paint(self, ns: int, pos, vel, arrived: list[bool], bs, dests: list) -> str:
        """The SceneUpdate of one instant: positions ``pos`` (N, 3) and velocities ``vel``
        (N, 2 or 3), already checked; a UAV with a non-finite position is left out."""
        import numpy as np

        n = pos.shape[0]
        v3 = np.zeros((n, 3))
        v3[:, : vel.shape[1]] = vel
        stamp = (str(ns // 1_000_000_000), str(ns % 1_000_000_000))
        finite_p = np.isfinite(pos).all(axis=1)
        finite_v = np.isfinite(v3).all(axis=1)
        speed = np.where(finite_v, np.linalg.norm(np.where(finite_v[:, None], v3, 0.0),
                                                  axis=1), 0.0)
        rows = self._rows_one_by_one if n <= _ONE_BY_ONE_MAX else self._rows_at_once
        parts = rows(stamp, pos, v3, speed, finite_p, arrived)
        parts.append(self._static_format(bs, dests)(stamp)[1:-1])  # without [ ]
        return '{"deletions":[],"entities":[' + ",".join(parts) + "]}"

    def _head(self, stamp, i: int, arrived: bool, speed: float) -> tuple:
        return (*stamp, f'"uav/{i}"', f'"UAV {i}"', self._colors[arrived],
                '"true"' if arrived else '"false"', f'"{speed:.3f}"')

    def _rows_one_by_one(self, stamp, pos, v3, speed, finite_p, arrived) -> list[str]:
        """The UAV entities, each computed on its own (few UAVs: cheaper than numpy's calls)."""
        size, secs = self.style.marker_size_m, self.style.arrow_seconds
        flat, arrow = self._uav[False], self._uav[True]
        parts = []
        for i, (p, v, sp, ok) in enumerate(zip(pos.tolist(), v3.tolist(), speed.tolist(),
                                                finite_p.tolist(), strict=True)):
            if not ok:
                continue
            px, py, pz = p
            row = (*self._head(stamp, i, bool(arrived[i]), sp), repr(px), repr(py), repr(pz),
                   repr(pz + size))
            if sp > 1e-9:
                q = _quat_x_to([c / sp for c in v])
                length = sp * secs
                parts.append(arrow((*row, repr(q["x"]), repr(q["y"]), repr(q["z"]),
                                    repr(q["w"]), repr(0.75 * length), repr(0.25 * length))))
            else:
                parts.append(flat(row))
        return parts

    def _rows_at_once(self, stamp, pos, v3, speed, finite_p, arrived) -> list[str]:
        """The UAV entities with their numbers computed for every UAV at once, by the same IEEE
        operations (so the same doubles) as :func:`_quat_x_to` does for one, and written by
        :func:`float_texts`."""
        import numpy as np

        n = pos.shape[0]
        size, secs = self.style.marker_size_m, self.style.arrow_seconds
        moving = speed > 1e-9
        nums = np.zeros((n, _N_FLOATS))
        nums[:, :3] = pos
        nums[:, 3] = pos[:, 2] + size
        with np.errstate(divide="ignore", invalid="ignore"):  # rows not moving are not read
            u = v3 / speed[:, None]
            w = 1.0 + u[:, 0]
            qy, qz = -u[:, 2], u[:, 1]
            norm = np.sqrt(w * w + qy * qy + qz * qz)
            nums[:, 4] = 0.0 / norm
            nums[:, 5] = qy / norm
            nums[:, 6] = qz / norm
            nums[:, 7] = w / norm
        nums[moving & (w < 1e-9), 4:8] = (0.0, 0.0, 1.0, 0.0)  # u is -x: half turn about z
        length = speed * secs
        nums[:, 8] = 0.75 * length
        nums[:, 9] = 0.25 * length
        texts = float_texts(nums.ravel().tolist())
        flat, arrow = self._uav[False], self._uav[True]
        parts = []
        for i, (ok, mv, sp) in enumerate(zip(finite_p.tolist(), moving.tolist(), speed.tolist(),
                                             strict=True)):
            if not ok:
                continue
            j = i * _N_FLOATS
            row = (*self._head(stamp, i, bool(arrived[i]), sp), *texts[j:j + _N_FLOATS])
            parts.append((arrow if mv else flat)(row))
        return parts
