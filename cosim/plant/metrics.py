"""Episode metrics of the plant (DESIGN.md, "Metrics"): accumulators, per-episode values, summary.

The world samples the metrics at the end of every integration sub-step (so a 1 s control round
is sampled ten times with 0.1 s sub-steps, and a contact inside a round is seen):

* collision risk: over (UAV, sub-step) samples of UAVs active at the end of the sub-step, the
  fraction whose nearest *active* other UAV is closer than ``collision_radius_m`` (strictly);
* collision events: onsets per pair of active UAVs, i.e. the pair's distance was
  ``>= collision_radius_m`` at the previous sample (or at reset) and is ``<`` now; a pair that
  separates and closes in again counts again;
* travel time: per UAV, the (interpolated) first arrival time; UAVs that never arrive are
  counted at the horizon and flagged (``never_arrived``).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import torch

__all__ = ["EpisodeMetrics", "episode_metrics", "summarize"]


class EpisodeMetrics:
    """Per-environment accumulators of the metrics: control rounds, risk samples (one per UAV
    per sub-step) and collision onsets."""

    def __init__(self, n_envs: int, n_uavs: int, device: torch.device | str = "cpu") -> None:
        # risk_* count (UAV, sub-step) samples, rounds count control rounds
        z = dict(dtype=torch.int64, device=device)
        self.rounds = torch.zeros(n_envs, **z)
        self.risk_samples = torch.zeros(n_envs, n_uavs, **z)
        self.risk_hits = torch.zeros(n_envs, n_uavs, **z)
        self.collision_events = torch.zeros(n_envs, **z)
        self.collision_events_per_uav = torch.zeros(n_envs, n_uavs, **z)

    def reset(self, env_mask: torch.Tensor | None = None) -> None:
        for t in (
            self.rounds,
            self.risk_samples,
            self.risk_hits,
            self.collision_events,
            self.collision_events_per_uav,
        ):
            if env_mask is None:
                t.zero_()
            else:
                t[env_mask] = 0

    def count_round(self, live: torch.Tensor) -> None:
        """One control round of the environments where ``live`` (E,)."""
        self.rounds += live.to(torch.int64)

    def sample(self, active: torch.Tensor, at_risk: torch.Tensor) -> None:
        """One sub-step sample: ``active``/``at_risk`` (E, N)."""
        self.risk_samples += active.to(torch.int64)
        self.risk_hits += at_risk.to(torch.int64)

    def add_events(self, per_env: torch.Tensor, per_uav: torch.Tensor) -> None:
        """Collision onsets of one round: ``per_env`` (E,), ``per_uav`` (E, N)."""
        self.collision_events += per_env
        self.collision_events_per_uav += per_uav


def episode_metrics(
    m: EpisodeMetrics,
    *,
    time_s: torch.Tensor,
    done: torch.Tensor,
    arrived: torch.Tensor,
    arrival_time_s: torch.Tensor,
    horizon_s: float,
) -> dict[str, Any]:
    """Per-environment metrics of the current episodes (tensors, copies), from the accumulators
    ``m`` and the world's arrival state; what :meth:`cosim.plant.world.World.metrics` returns.

    Keys: ``rounds`` (E,), ``time_s`` (E,), ``done`` (E,), ``arrived`` (E, N),
    ``arrival_time_s`` (E, N; NaN if not arrived), ``travel_time_s`` (E, N; horizon if not
    arrived), ``never_arrived`` (E, N), ``risk_samples``/``risk_hits`` (E, N),
    ``collision_risk`` (E,), ``collision_events`` (E,), ``collision_events_per_uav`` (E, N),
    ``horizon_s`` (float). Feed to :func:`summarize`.
    """
    samples = m.risk_samples.sum(-1)
    hits = m.risk_hits.sum(-1)
    risk = torch.where(
        samples > 0,
        hits.to(torch.float64) / samples.clamp(min=1),
        torch.zeros_like(hits, dtype=torch.float64),
    )
    travel = torch.where(arrived, arrival_time_s, torch.full_like(arrival_time_s, horizon_s))
    return {
        "rounds": m.rounds.clone(),
        "time_s": time_s.clone(),
        "done": done.clone(),
        "arrived": arrived.clone(),
        "arrival_time_s": arrival_time_s.clone(),
        "travel_time_s": travel,
        "never_arrived": ~arrived,
        "risk_samples": m.risk_samples.clone(),
        "risk_hits": m.risk_hits.clone(),
        "collision_risk": risk,
        "collision_events": m.collision_events.clone(),
        "collision_events_per_uav": m.collision_events_per_uav.clone(),
        "horizon_s": horizon_s,
    }


def _as_metric_list(metrics: Mapping[str, Any] | Sequence[Mapping[str, Any]]) -> list:
    return [metrics] if isinstance(metrics, Mapping) else list(metrics)


def summarize(metrics: Mapping[str, Any] | Sequence[Mapping[str, Any]]) -> dict[str, float | int]:
    """Summary over all environments (and over several ``World.metrics()`` dicts if a sequence
    is given, e.g. one per evaluation episode).

    * ``arrived_fraction``: arrived UAVs / all UAVs;
    * ``collision_risk``: at-risk samples / all (active UAV, sub-step) samples, pooled (0 if
      none);
    * ``collision_events``: total onsets;
    * ``travel_time_mean_s``: mean over all UAVs of the travel time (horizon if never arrived);
    * ``travel_time_max_s``: per environment (episode) the max over its UAVs (the mission
      completion time), then the mean over environments.
    """
    ms = _as_metric_list(metrics)
    if not ms:
        raise ValueError("no metrics to summarize")
    n_uavs = int(torch.as_tensor(ms[0]["arrived"]).shape[-1])
    arrived = torch.cat([torch.as_tensor(m["arrived"]).reshape(-1, n_uavs) for m in ms])
    travel = torch.cat(
        [torch.as_tensor(m["travel_time_s"], dtype=torch.float64).reshape(-1, n_uavs) for m in ms]
    )
    hits = sum(int(torch.as_tensor(m["risk_hits"]).sum()) for m in ms)
    samples = sum(int(torch.as_tensor(m["risk_samples"]).sum()) for m in ms)
    events = sum(int(torch.as_tensor(m["collision_events"]).sum()) for m in ms)
    return {
        "arrived_fraction": float(arrived.to(torch.float64).mean()),
        "collision_risk": float(hits / samples) if samples else 0.0,
        "collision_events": int(events),
        "travel_time_mean_s": float(travel.mean()),
        "travel_time_max_s": float(travel.max(dim=-1).values.mean()),
    }
