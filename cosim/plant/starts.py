"""Start positions and destinations of an episode (``world.start``), batched over environments.

``uniform``: uniform over the region. ``clustered``: uniform over the disc of
``cluster_radius_m`` around ``cluster_center_m`` (the paper's trajectory figure, UAVs starting
close together). Both keep every pair at least ``min_separation_m`` apart, stay in the region
and start outside the arrival disc (rejection sampling), and fly to the common
``destination_m``.

``crossing``: the circle of ``crossing_radius_m`` around ``crossing_center_m`` is cut into N
equal slots with a random rotation; the UAVs take the slots in a random order (so its index
tells a UAV nothing about where the others are), each at a uniform angle inside the central
``crossing_angle_jitter`` fraction of its slot and at a radius jittered uniformly by
``+- crossing_radius_jitter_m``; each flies to the antipodal point of its start (``2 c - p0``),
so all routes pass near the centre, at times that differ by the jitter. With
``crossing_destination_jitter`` > 0 the destination is the point of the same radius whose angle
departs from the antipodal one uniformly by up to +- that fraction of 90 degrees: routes become
chords that cross off-centre, so no fixed route shape (a roundabout) keeps UAVs apart. Those
extra uniforms are drawn only when the jitter is on, so antipodal scenarios draw as before.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any

import torch

from cosim.errors import UserError
from cosim.plant.rng import GeneratorLike, standard_uniform

if TYPE_CHECKING:
    from cosim.scenario import StartConfig, WorldConfig

__all__ = ["START_MODES", "MAX_START_RETRIES", "sample_starts"]

START_MODES = ("uniform", "clustered", "crossing")
"""The modes, as ``world.start.mode`` names them."""

MAX_START_RETRIES = 1000
"""Rejection rounds before a start that cannot be placed is given up."""


def _lower_pairs(n: int, device: torch.device | str) -> torch.Tensor:
    """``[j, i]`` True for ``i < j``: each pair once, checked against the lower-indexed UAV."""
    return torch.ones(n, n, dtype=torch.bool, device=device).triu(1).T


def _pair_norms(pos: torch.Tensor) -> torch.Tensor:
    return torch.linalg.vector_norm(pos[:, :, None, :] - pos[:, None, :, :], dim=-1)


def _draw_crossing(
    sp: StartConfig, n: int, k: int, gen: GeneratorLike, fk: dict
) -> tuple[torch.Tensor, torch.Tensor]:
    """One draw of the crossing starts and destinations ``(k, n, 2)``: 4 uniforms per UAV
    (slot order, rotation, angle and radius jitter), a 5th for the destination jitter."""
    c = torch.tensor(sp.crossing_center_m, **fk)
    u = standard_uniform((k, n, 4), gen, **fk)
    slot = torch.argsort(u[..., 0], dim=-1).to(fk["dtype"])  # a random slot per UAV
    rot = u[:, :1, 1] * (2.0 * math.pi)  # one rotation per environment
    within = (u[..., 2] - 0.5) * sp.crossing_angle_jitter
    th = rot + (slot + within) * (2.0 * math.pi / n)
    r = sp.crossing_radius_m + (2.0 * u[..., 3] - 1.0) * sp.crossing_radius_jitter_m
    pos = c + torch.stack((r * torch.cos(th), r * torch.sin(th)), dim=-1)
    if sp.crossing_destination_jitter == 0.0:
        return pos, 2.0 * c - pos
    v = standard_uniform((k, n), gen, **fk)
    thd = th + math.pi + (2.0 * v - 1.0) * (sp.crossing_destination_jitter * math.pi / 2.0)
    return pos, c + torch.stack((r * torch.cos(thd), r * torch.sin(thd)), dim=-1)


def _sample_crossing(
    sp: StartConfig, n: int, k: int, gen: GeneratorLike, fk: dict
) -> tuple[torch.Tensor, torch.Tensor]:
    """Crossing starts and their destinations, ``(k, n, 2)`` each. A configuration with a pair
    of starts (or of destinations) closer than ``min_separation_m`` is redrawn whole."""
    lower = _lower_pairs(n, fk["device"])
    pos, dest = _draw_crossing(sp, n, k, gen, fk)
    for _ in range(MAX_START_RETRIES):
        close = (_pair_norms(pos) < sp.min_separation_m) | (
            _pair_norms(dest) < sp.min_separation_m)
        bad = (close & lower).any(-1).any(-1)
        if not bool(bad.any()):
            return pos, dest
        new_pos, new_dest = _draw_crossing(sp, n, k, gen, fk)
        pos = torch.where(bad[:, None, None], new_pos, pos)
        dest = torch.where(bad[:, None, None], new_dest, dest)
    raise UserError(
        "world.start.min_separation_m",
        f"could not place {n} UAVs on the crossing circle with starts and destinations this far "
        f"apart after {MAX_START_RETRIES} retries; enlarge crossing_radius_m or reduce "
        "num_uavs/min_separation_m/crossing_angle_jitter/crossing_destination_jitter",
        sp.min_separation_m,
    )


def _draw_scattered(
    cfg: WorldConfig, k: int, gen: GeneratorLike, area: torch.Tensor, fk: dict
) -> torch.Tensor:
    """One draw of uniform or clustered starts ``(k, N, 2)``: 2 uniforms per UAV."""
    sp = cfg.start
    u = standard_uniform((k, cfg.num_uavs, 2), gen, **fk)
    if sp.mode == "uniform":
        return u * area
    r = sp.cluster_radius_m * torch.sqrt(u[..., 0])
    th = (2.0 * math.pi) * u[..., 1]
    c = torch.tensor(sp.cluster_center_m, **fk)
    return c + torch.stack((r * torch.cos(th), r * torch.sin(th)), dim=-1)


def _sample_scattered(
    cfg: WorldConfig, k: int, gen: GeneratorLike, fk: dict
) -> tuple[torch.Tensor, torch.Tensor]:
    """Uniform or clustered starts and the common destination, ``(k, N, 2)`` each.

    Every iteration redraws (all of) the UAVs that violate a constraint against a
    lower-indexed UAV, so the configuration converges like random sequential adsorption.
    """
    sp, n = cfg.start, cfg.num_uavs
    area = torch.tensor(cfg.area_m, **fk)
    goal = torch.tensor(cfg.destination_m, **fk)
    lower = _lower_pairs(n, fk["device"])
    pos = _draw_scattered(cfg, k, gen, area, fk)
    for _ in range(MAX_START_RETRIES):
        out = ((pos < 0) | (pos > area)).any(-1)
        near_goal = torch.linalg.vector_norm(pos - goal, dim=-1) <= cfg.arrival_radius_m
        crowded = ((_pair_norms(pos) < sp.min_separation_m) & lower).any(-1)
        bad = out | near_goal | crowded
        if not bool(bad.any()):
            return pos, goal.expand(k, n, 2).clone()
        pos = torch.where(bad[..., None], _draw_scattered(cfg, k, gen, area, fk), pos)
    raise UserError(
        "world.start.min_separation_m",
        f"could not place {n} UAVs ({sp.mode} start) this far apart after "
        f"{MAX_START_RETRIES} retries; enlarge the region/cluster_radius_m or reduce "
        "num_uavs/min_separation_m",
        sp.min_separation_m,
    )


def _sample_batch(
    cfg: WorldConfig, k: int, gen: GeneratorLike, fk: dict
) -> tuple[torch.Tensor, torch.Tensor]:
    if cfg.start.mode == "crossing":
        return _sample_crossing(cfg.start, cfg.num_uavs, k, gen, fk)
    return _sample_scattered(cfg, k, gen, fk)


def sample_starts(
    cfg: WorldConfig,
    env_index: torch.Tensor,
    generator: GeneratorLike,
    *,
    dtype: torch.dtype = torch.float32,
    device: torch.device | str = "cpu",
) -> tuple[torch.Tensor, torch.Tensor]:
    """Start positions and destinations ``(k, N, 2)`` of the environments ``env_index``
    (``k`` of them). One generator draws them all at once; a sequence of generators (one per
    environment of the world) draws each environment from its own."""
    fk: dict[str, Any] = dict(dtype=dtype, device=device)
    if isinstance(generator, torch.Generator):
        return _sample_batch(cfg, int(env_index.numel()), generator, fk)
    drawn = [_sample_batch(cfg, 1, generator[int(i)], fk) for i in env_index]
    return torch.cat([p for p, _ in drawn]), torch.cat([g for _, g in drawn])
