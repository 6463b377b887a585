"""The 3D view of a trace: ``foxglove.SceneUpdate`` messages for ``/uav/poses``.

A sphere, a velocity arrow and a label per UAV, the destination(s) and the base station, in
frame ``world`` (:data:`~cosim.trace.schemas.FRAME_ID`). Enums are written as integers.
"""

from __future__ import annotations

import math
from typing import Any

from cosim.trace.schemas import FRAME_ID

__all__ = ["SceneStyle", "as_rows", "point", "scene_update"]


def stamp(ns: int) -> dict:
    return {"sec": ns // 1_000_000_000, "nsec": ns % 1_000_000_000}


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
    ent = {"timestamp": stamp(ns), "frame_id": FRAME_ID, "id": ent_id,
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


def _uav_entity(ns: int, i: int, p, v, arrived: bool, style: SceneStyle) -> dict:
    import numpy as np

    size = style.marker_size_m
    pose = {"position": _vec(*map(float, p)), "orientation": _IDENTITY_Q}
    sphere = {"pose": pose, "size": _vec(size, size, size),
              "color": _C_ARRIVED if arrived else _C_FLYING}
    arrows = []
    speed = float(np.linalg.norm(v)) if np.isfinite(v).all() else 0.0
    if speed > 1e-9:
        length = speed * style.arrow_seconds
        arrows.append({"pose": {"position": pose["position"],
                                "orientation": _quat_x_to(v / speed)},
                       "shaft_length": 0.75 * length, "shaft_diameter": 0.15 * size,
                       "head_length": 0.25 * length, "head_diameter": 0.35 * size,
                       "color": _C_ARROW})
    label = _label(_vec(float(p[0]), float(p[1]), float(p[2]) + size), f"UAV {i}")
    return _entity(ns, f"uav/{i}", spheres=[sphere], arrows=arrows, texts=[label],
                   metadata={"arrived": "true" if arrived else "false",
                             "speed_mps": f"{speed:.3f}"})


def _destination_entities(ns: int, dests: list, style: SceneStyle) -> list[dict]:
    size = style.marker_size_m
    d_size = 2.0 * style.arrival_radius_m if style.arrival_radius_m else 1.5 * size
    out = []
    for j, d in enumerate(dests):
        ent_id = "destination" if len(dests) == 1 else f"destination/{j}"
        out.append(_entity(ns, ent_id, spheres=[{
            "pose": {"position": _vec(*map(float, d)), "orientation": _IDENTITY_Q},
            "size": _vec(d_size, d_size, d_size), "color": _C_DEST}]))
    return out


def _base_station_entity(ns: int, bs, style: SceneStyle) -> dict:
    size = style.marker_size_m
    height = float(bs[2]) if bs[2] > 0 else 10.0
    return _entity(ns, "base_station", cylinders=[{
        "pose": {"position": _vec(float(bs[0]), float(bs[1]), height / 2.0),
                 "orientation": _IDENTITY_Q},
        "size": _vec(0.5 * size, 0.5 * size, height), "bottom_scale": 1.0,
        "top_scale": 0.4, "color": _C_BS}],
        texts=[_label(_vec(float(bs[0]), float(bs[1]), height + size), "BS")])


def scene_update(ns: int, pos, vel, arrived: list[bool], bs, dests: list,
                 style: SceneStyle) -> dict:
    """The SceneUpdate of one instant: positions ``pos`` (N, 3) and velocities ``vel``
    (N, 2 or 3), already checked; a UAV with a non-finite position is left out."""
    import numpy as np

    n = pos.shape[0]
    v3 = np.zeros((n, 3))
    v3[:, : vel.shape[1]] = vel
    entities = [_uav_entity(ns, i, pos[i], v3[i], arrived[i], style)
                for i in range(n) if np.isfinite(pos[i]).all()]
    entities += _destination_entities(ns, dests, style)
    entities.append(_base_station_entity(ns, bs, style))
    return {"deletions": [], "entities": entities}
