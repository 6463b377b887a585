"""The UAV world (plant): E environments x N UAVs stepped as one batch, in torch.

Each environment holds ``N`` UAVs flying at a common altitude over the region
``[0, area_x] x [0, area_y]``, each towards its destination: the paper's common destination
``destination_m``, or, with ``start.mode: crossing``, the antipodal point of its start on a
circle (routes meet near the centre). The state of a UAV is its position ``p`` (m) and its
air-relative velocity ``v`` (m/s); the control is a normalised acceleration
(``agents.spaces.ACT_DIM`` = 2, norm clipped to 1, scaled by ``max_accel_mps2``), held until the
UAV's next action takes effect. :meth:`World.step` takes per-UAV switching times inside the
interval (causal timing: the co-simulation applies an action when the agent has computed it,
after its downlink); until its switch a UAV holds its previous action. The world integrates an
interval ``dt`` in ``ceil(dt / substep_s)`` equal sub-steps (see :mod:`cosim.plant.kinematics` for
the integrator and the wind models), so a 1.0 s step is computed like ten 0.1 s steps. Wind
is independent per UAV and axis and moves the UAV without changing its air-relative velocity.
There is no boundary: a UAV can leave the region.

Arrival. A UAV arrives the first time its path enters the disc of radius ``arrival_radius_m``
around the destination. The path inside a sub-step is taken as the straight segment between the
sub-step's end points, and the arrival time is interpolated along it. An arrived UAV is *landed*:
its state is frozen at the arrival instant, it is no longer an obstacle for anybody (collisions,
negative rewards, risk metrics), its observation no longer changes and its reward is 0 from the
step after its arrival on.

Reward (paper, System Model), per UAV ``n`` active at the start of the step, evaluated on the
state at the *end* of the step (at the arrival point for a UAV that arrived during the step)::

    d(x)  = max(x, min_distance_m) / distance_unit_m
    r+    = min(d(|p_n - p_g,n|) ** -0.5, goal_cap)
    r-    = -(collision_weight / N) * sum_{m != n, m active at the end of the step}
                d(|p_n - p_m|) ** -0.5
    rc    = -collision_penalty * sum_{m != n, active} max(0, 1 - |p_n - p_m| / safety_radius_m)
    r     = r+ + r- + rc

(``rc`` is ours, 0 in the paper scenario: a cost that SAC cannot trade against travel time,
for benchmarks where avoiding each other must be learnt.)

``N`` is ``num_uavs`` (fixed, as in the paper's 1/N); ``min_distance_m`` guards the singularity.

Episode end: an environment is ``done`` when all its UAVs arrived or its time reached
``horizon_s``. A sub-step that would start at or after the horizon is not integrated and
``time_s`` is clamped to the horizon (if ``horizon_s`` is not a multiple of the sub-step, the
last sub-step integrates less than ``substep_s`` past it). A done environment is inert (state
frozen, reward 0, no metric updates) until it is reset (``reset(env_mask=...)`` resets a subset).

Metrics (DESIGN.md, "Metrics"), sampled at the end of every integration sub-step (so a 1 s
control round is sampled ten times with 0.1 s sub-steps, and a contact inside a round is seen):

* collision risk: over (UAV, sub-step) samples of UAVs active at the end of the sub-step, the
  fraction whose nearest *active* other UAV is closer than ``collision_radius_m`` (strictly);
* collision events: onsets per pair of active UAVs, i.e. the pair's distance was
  ``>= collision_radius_m`` at the previous sample (or at reset) and is ``<`` now; a pair that
  separates and closes in again counts again;
* travel time: per UAV, the (interpolated) first arrival time; UAVs that never arrive are
  counted at the horizon and flagged (``never_arrived``).

Randomness (start positions, wind) comes only from the ``torch.Generator`` passed to
:meth:`World.reset` (kept for later steps) or to :meth:`World.step`. A sequence of E generators
gives every environment its own stream, so that a batch equals E separate runs with the same
seeds (this path loops over environments for the random draws only and is slower).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, fields
from typing import Any

import torch

from agents.spaces import ACT_DIM, OBS_DIM
from cosim.plant.kinematics import (
    WIND_MODELS,
    action_to_accel,
    first_disc_entry,
    gaussian_wind_displacement,
    integrate_substep,
    ou_stationary_sample,
    ou_step,
    standard_uniform,
)

__all__ = [
    "StartParams",
    "WindParams",
    "RewardParams",
    "WorldParams",
    "EpisodeMetrics",
    "World",
    "summarize",
    "TIME_EPS_S",
]

TIME_EPS_S = 1e-6
"""Tolerance (s) of horizon comparisons (float time accumulated over many steps)."""

START_MODES = ("uniform", "clustered", "crossing")
_MAX_START_RETRIES = 1000


# =============================================================================== parameters
def _get(obj: Any, name: str, default: Any) -> Any:
    """Attribute (or mapping key) ``name`` of ``obj``; ``default`` when absent or None."""
    if obj is None:
        return default
    value = obj.get(name, None) if isinstance(obj, Mapping) else getattr(obj, name, None)
    return default if value is None else value


def _pair(value: Any, name: str) -> tuple[float, float]:
    vals = tuple(float(x) for x in value)
    if len(vals) != 2:
        raise ValueError(f"{name} must have two entries, got {value!r}")
    return vals  # type: ignore[return-value]


def _from_config(cls: type, cfg: Any) -> Any:
    defaults = cls()
    return cls(**{f.name: _get(cfg, f.name, getattr(defaults, f.name)) for f in fields(cls)})


@dataclass(frozen=True)
class StartParams:
    """Initial positions. ``uniform``: uniform over the region. ``clustered``: uniform over the
    disc of ``cluster_radius_m`` around ``cluster_center_m`` (the paper's trajectory figure, UAVs
    starting close together). Both keep every pair at least ``min_separation_m`` apart, stay in
    the region and start outside the arrival disc (rejection sampling).

    ``crossing``: the circle of ``crossing_radius_m`` around ``crossing_center_m`` is cut into N
    equal slots with a random rotation; the UAVs take the slots in a random order (so its index
    tells a UAV nothing about where the others are), each at a uniform angle inside the central
    ``crossing_angle_jitter`` fraction of its slot and at a radius jittered uniformly by
    ``+- crossing_radius_jitter_m``; each flies to the antipodal point of its start
    (``2 c - p0``), so all routes pass near the centre, at times that differ by the jitter."""

    mode: str = "uniform"
    cluster_center_m: tuple[float, float] = (800.0, 800.0)
    cluster_radius_m: float = 60.0
    min_separation_m: float = 20.0
    crossing_center_m: tuple[float, float] = (500.0, 500.0)
    crossing_radius_m: float = 250.0
    crossing_radius_jitter_m: float = 0.0
    crossing_angle_jitter: float = 0.0

    def __post_init__(self) -> None:
        object.__setattr__(self, "mode", str(self.mode))
        object.__setattr__(
            self, "cluster_center_m", _pair(self.cluster_center_m, "cluster_center_m")
        )
        object.__setattr__(self, "cluster_radius_m", float(self.cluster_radius_m))
        object.__setattr__(self, "min_separation_m", float(self.min_separation_m))
        object.__setattr__(
            self, "crossing_center_m", _pair(self.crossing_center_m, "crossing_center_m")
        )
        for name in ("crossing_radius_m", "crossing_radius_jitter_m", "crossing_angle_jitter"):
            object.__setattr__(self, name, float(getattr(self, name)))
        if self.crossing_radius_m <= 0:
            raise ValueError("start.crossing_radius_m must be > 0")
        if not 0 <= self.crossing_radius_jitter_m < self.crossing_radius_m:
            raise ValueError("start.crossing_radius_jitter_m must be in [0, crossing_radius_m)")
        if not 0 <= self.crossing_angle_jitter <= 1:
            raise ValueError("start.crossing_angle_jitter must be in [0, 1]")
        if self.mode not in START_MODES:
            raise ValueError(f"start.mode must be one of {START_MODES}, got {self.mode!r}")
        if self.cluster_radius_m <= 0:
            raise ValueError("start.cluster_radius_m must be > 0")
        if self.min_separation_m < 0:
            raise ValueError("start.min_separation_m must be >= 0")

    @classmethod
    def from_config(cls, cfg: Any) -> StartParams:
        return _from_config(cls, cfg)


@dataclass(frozen=True)
class WindParams:
    """Wind: ``none``, ``gaussian`` (white noise; ``std_mps`` is the std of the wind velocity
    over 0.1 s windows, see :mod:`cosim.plant.kinematics`) or ``ou`` (Ornstein-Uhlenbeck, stationary
    std ``std_mps``, correlation time ``tau_s``). Independent per UAV and axis."""

    model: str = "gaussian"
    std_mps: float = 1.0
    tau_s: float = 5.0

    def __post_init__(self) -> None:
        object.__setattr__(self, "model", str(self.model))
        object.__setattr__(self, "std_mps", float(self.std_mps))
        object.__setattr__(self, "tau_s", float(self.tau_s))
        if self.model not in WIND_MODELS:
            raise ValueError(f"wind.model must be one of {WIND_MODELS}, got {self.model!r}")
        if self.std_mps < 0:
            raise ValueError("wind.std_mps must be >= 0")
        if self.tau_s <= 0:
            raise ValueError("wind.tau_s must be > 0")

    @classmethod
    def from_config(cls, cfg: Any) -> WindParams:
        return _from_config(cls, cfg)


@dataclass(frozen=True)
class RewardParams:
    """Paper reward. ``goal_cap`` = r_g; distances are ``max(d, min_distance_m) /
    distance_unit_m`` before the ``** -0.5``; the collision sum is weighted by
    ``collision_weight / N``."""

    goal_cap: float = 1.0
    distance_unit_m: float = 1.0
    collision_weight: float = 1.0
    min_distance_m: float = 1.0
    collision_penalty: float = 0.0
    safety_radius_m: float = 30.0

    def __post_init__(self) -> None:
        for name in ("goal_cap", "distance_unit_m", "collision_weight", "min_distance_m",
                     "collision_penalty", "safety_radius_m"):
            object.__setattr__(self, name, float(getattr(self, name)))
        if self.collision_penalty < 0:
            raise ValueError("reward.collision_penalty must be >= 0")
        if self.safety_radius_m <= 0:
            raise ValueError("reward.safety_radius_m must be > 0")
        if self.goal_cap <= 0:
            raise ValueError("reward.goal_cap must be > 0")
        if self.distance_unit_m <= 0:
            raise ValueError("reward.distance_unit_m must be > 0")
        if self.min_distance_m <= 0:
            raise ValueError("reward.min_distance_m must be > 0")
        if self.collision_weight < 0:
            raise ValueError("reward.collision_weight must be >= 0")

    @classmethod
    def from_config(cls, cfg: Any) -> RewardParams:
        return _from_config(cls, cfg)


_NESTED = {"start": StartParams, "wind": WindParams, "reward": RewardParams}


@dataclass(frozen=True)
class WorldParams:
    """Parameters of the world (the scenario's ``world`` section has the same names)."""

    num_uavs: int = 4
    area_m: tuple[float, float] = (1000.0, 1000.0)
    altitude_m: float = 50.0
    destination_m: tuple[float, float] = (0.0, 0.0)
    start: StartParams = field(default_factory=StartParams)
    max_speed_mps: float = 20.0
    max_accel_mps2: float = 5.0
    wind: WindParams = field(default_factory=WindParams)
    arrival_radius_m: float = 20.0
    collision_radius_m: float = 10.0
    horizon_s: float = 200.0
    substep_s: float = 0.1
    reward: RewardParams = field(default_factory=RewardParams)
    observe_position: bool = False

    def __post_init__(self) -> None:
        object.__setattr__(self, "observe_position", bool(self.observe_position))
        num = self.num_uavs
        if isinstance(num, bool) or int(num) != num:
            raise ValueError(f"num_uavs must be an integer, got {num!r}")
        object.__setattr__(self, "num_uavs", int(num))
        object.__setattr__(self, "area_m", _pair(self.area_m, "area_m"))
        object.__setattr__(self, "destination_m", _pair(self.destination_m, "destination_m"))
        for name in (
            "altitude_m",
            "max_speed_mps",
            "max_accel_mps2",
            "arrival_radius_m",
            "collision_radius_m",
            "horizon_s",
            "substep_s",
        ):
            object.__setattr__(self, name, float(getattr(self, name)))
        for name, cls in _NESTED.items():
            value = getattr(self, name)
            if not isinstance(value, cls):
                object.__setattr__(self, name, cls.from_config(value))
        if self.num_uavs < 1:
            raise ValueError("num_uavs must be >= 1")
        if min(self.area_m) <= 0:
            raise ValueError("area_m entries must be > 0")
        x, y = self.destination_m
        if not (0 <= x <= self.area_m[0] and 0 <= y <= self.area_m[1]):
            raise ValueError("destination_m must lie in the region [0, x] x [0, y]")
        for name in ("max_speed_mps", "horizon_s", "substep_s"):
            if getattr(self, name) <= 0:
                raise ValueError(f"{name} must be > 0")
        for name in ("max_accel_mps2", "arrival_radius_m", "collision_radius_m", "altitude_m"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0")
        if self.start.mode == "crossing":
            sp = self.start
            (cx, cy), r = sp.crossing_center_m, sp.crossing_radius_m + sp.crossing_radius_jitter_m
            if not (r <= cx <= self.area_m[0] - r and r <= cy <= self.area_m[1] - r):
                raise ValueError("start.crossing_center_m: the crossing circle (radius plus "
                                 "jitter) must lie inside the region")

    @property
    def obs_dim(self) -> int:
        """Observation size: :data:`OBS_DIM`, plus 2 with ``observe_position``."""
        return OBS_DIM + (2 if self.observe_position else 0)

    @property
    def area_scale_m(self) -> float:
        """Normalisation of the observed offset to the destination: the larger region side."""
        return max(self.area_m)

    @classmethod
    def from_config(cls, cfg: Any) -> WorldParams:
        """Build from any object with these attribute names (pydantic model, SimpleNamespace,
        mapping); nested ``start``, ``wind``, ``reward`` likewise. Missing or None -> default.
        A whole scenario object with a ``world`` section (and none of these names) is accepted.
        """
        names = [f.name for f in fields(cls)]
        if all(_get(cfg, n, None) is None for n in names) and _get(cfg, "world", None) is not None:
            cfg = _get(cfg, "world", None)
        defaults = cls()
        kwargs: dict[str, Any] = {}
        for n in names:
            if n in _NESTED:
                kwargs[n] = _NESTED[n].from_config(_get(cfg, n, None))
            else:
                kwargs[n] = _get(cfg, n, getattr(defaults, n))
        return cls(**kwargs)


def _norm2(v: torch.Tensor) -> torch.Tensor:
    """Euclidean norm over a last axis of size 2."""
    return torch.hypot(v[..., 0], v[..., 1])


# =============================================================================== metrics
class EpisodeMetrics:
    """Per-environment accumulators of the DESIGN.md metrics (one sample per UAV per round)."""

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


# =============================================================================== world
class World:
    """Batched UAV plant. See the module docstring for the model.

    Shapes: E = ``n_envs``, N = ``params.num_uavs``. Observations ``(E, N, obs_dim)``:
    ``((p - p_goal,n) / area_scale, v / max_speed)`` and, with ``observe_position``,
    ``(p - area centre) / area_scale``; actions ``(E, N, ACT_DIM)``.
    """

    def __init__(
        self,
        params: WorldParams,
        n_envs: int = 1,
        device: torch.device | str = "cpu",
        dtype: torch.dtype = torch.float32,
    ) -> None:
        if n_envs < 1:
            raise ValueError("n_envs must be >= 1")
        if dtype not in (torch.float32, torch.float64):
            raise ValueError("dtype must be torch.float32 or torch.float64")
        self.params = params
        self.n_envs = int(n_envs)
        self.n_uavs = params.num_uavs
        self.device = torch.device(device)
        self.dtype = dtype
        E, N = self.n_envs, self.n_uavs
        fk = dict(dtype=dtype, device=self.device)
        self._area = torch.tensor(params.area_m, **fk)
        self._centre = self._area / 2
        self._upper = torch.ones(N, N, dtype=torch.bool, device=self.device).triu(1)
        self._eye_inf = torch.zeros(N, N, **fk).fill_diagonal_(math.inf)
        self._any_contact = False
        self._buf_d = torch.empty(E, N, N, **fk)  # step() scratch: masked pair distances
        self._buf_inv = torch.empty(E, N, N, **fk)  # step() scratch
        self.position = torch.zeros(E, N, 2, **fk)
        self.velocity = torch.zeros(E, N, 2, **fk)
        self.wind_mps = torch.zeros(E, N, 2, **fk)
        # each UAV's destination (the common one unless the start mode gives its own)
        self.destination = torch.tensor(params.destination_m, **fk).expand(E, N, 2).clone()
        self.action = torch.zeros(E, N, ACT_DIM, **fk)  # held until the next switch
        self.arrived = torch.zeros(E, N, dtype=torch.bool, device=self.device)
        self.arrival_time_s = torch.full((E, N), math.nan, dtype=torch.float64, device=self.device)
        self.time_s = torch.zeros(E, dtype=torch.float64, device=self.device)
        self.done = torch.ones(E, dtype=torch.bool, device=self.device)
        self._contact = torch.zeros(E, N, N, dtype=torch.bool, device=self.device)
        self._metrics = EpisodeMetrics(E, N, self.device)
        self._generator: torch.Generator | list[torch.Generator] | None = None
        self._was_reset = False

    # ------------------------------------------------------------------ helpers
    def _resolve_generator(self, generator: Any, needed: bool) -> Any:
        if generator is None:
            generator = self._generator
        if generator is None:
            if needed:
                raise ValueError("a torch.Generator is required (pass it to reset() or step())")
            return None
        if not isinstance(generator, torch.Generator):
            generator = list(generator)
            if len(generator) != self.n_envs:
                raise ValueError(f"{len(generator)} generators for {self.n_envs} environments")
        return generator

    def _env_mask(self, env_mask: Any) -> torch.Tensor:
        if env_mask is None:
            return torch.ones(self.n_envs, dtype=torch.bool, device=self.device)
        m = torch.as_tensor(env_mask, device=self.device)
        if m.dtype != torch.bool or m.shape != (self.n_envs,):
            raise ValueError(f"env_mask must be a bool tensor of shape ({self.n_envs},)")
        return m

    def _sample_crossing(
        self, k: int, gen: torch.Generator | Sequence[torch.Generator]
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Crossing starts and their antipodal destinations, ``(k, N, 2)`` each (StartParams).
        A configuration with a pair closer than ``min_separation_m`` is redrawn whole."""
        sp, N = self.params.start, self.n_uavs
        fk = dict(dtype=self.dtype, device=self.device)
        c = torch.tensor(sp.crossing_center_m, **fk)
        lower = self._upper.T

        def draw() -> torch.Tensor:
            u = standard_uniform((k, N, 4), gen, **fk)
            slot = torch.argsort(u[..., 0], dim=-1).to(self.dtype)  # a random slot per UAV
            rot = u[:, :1, 1] * (2.0 * math.pi)  # one rotation per environment
            within = (u[..., 2] - 0.5) * sp.crossing_angle_jitter
            th = rot + (slot + within) * (2.0 * math.pi / N)
            r = sp.crossing_radius_m + (2.0 * u[..., 3] - 1.0) * sp.crossing_radius_jitter_m
            return c + torch.stack((r * torch.cos(th), r * torch.sin(th)), dim=-1)

        pos = draw()
        for _ in range(_MAX_START_RETRIES):
            d = torch.linalg.vector_norm(pos[:, :, None, :] - pos[:, None, :, :], dim=-1)
            bad = ((d < sp.min_separation_m) & lower).any(-1).any(-1)
            if not bool(bad.any()):
                return pos, 2.0 * c - pos
            pos = torch.where(bad[:, None, None], draw(), pos)
        raise RuntimeError(
            f"could not place {N} UAVs on the crossing circle (min separation "
            f"{sp.min_separation_m} m) after {_MAX_START_RETRIES} retries; enlarge "
            "crossing_radius_m or reduce num_uavs/min_separation_m/crossing_angle_jitter"
        )

    def _sample_starts(
        self, k: int, gen: torch.Generator | Sequence[torch.Generator]
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Start positions and destinations ``(k, N, 2)``, vectorised over environments.

        Uniform and clustered starts are rejection-sampled: every iteration redraws (all of)
        the UAVs that violate a constraint against a lower-indexed UAV, so the configuration
        converges like random sequential adsorption; their destination is the common one.
        """
        sp = self.params.start
        N = self.n_uavs
        fk = dict(dtype=self.dtype, device=self.device)
        if sp.mode == "crossing":
            return self._sample_crossing(k, gen)
        goal = torch.tensor(self.params.destination_m, **fk)

        def draw() -> torch.Tensor:
            u = standard_uniform((k, N, 2), gen, **fk)
            if sp.mode == "uniform":
                return u * self._area
            r = sp.cluster_radius_m * torch.sqrt(u[..., 0])
            th = (2.0 * math.pi) * u[..., 1]
            c = torch.tensor(sp.cluster_center_m, **fk)
            return c + torch.stack((r * torch.cos(th), r * torch.sin(th)), dim=-1)

        lower = self._upper.T  # [j, i] True for i < j
        pos = draw()
        for _ in range(_MAX_START_RETRIES):
            out = ((pos < 0) | (pos > self._area)).any(-1)
            near_goal = (
                torch.linalg.vector_norm(pos - goal, dim=-1) <= self.params.arrival_radius_m
            )
            d = torch.linalg.vector_norm(pos[:, :, None, :] - pos[:, None, :, :], dim=-1)
            crowded = ((d < sp.min_separation_m) & lower).any(-1)
            bad = out | near_goal | crowded
            if not bool(bad.any()):
                return pos, goal.expand(k, N, 2).clone()
            pos = torch.where(bad[..., None], draw(), pos)
        raise RuntimeError(
            f"could not place {N} UAVs ({sp.mode} start, min separation {sp.min_separation_m} m) "
            f"after {_MAX_START_RETRIES} retries; enlarge the region/cluster_radius_m or reduce "
            "num_uavs/min_separation_m"
        )

    # ------------------------------------------------------------------ API
    def reset(
        self,
        generator: torch.Generator | Sequence[torch.Generator] | None = None,
        env_mask: torch.Tensor | None = None,
        positions: Any = None,
        velocities: Any = None,
        destinations: Any = None,
    ) -> torch.Tensor:
        """Start new episodes (all environments, or those where ``env_mask`` is True).

        Start positions are sampled (``params.start``) unless ``positions`` ``(E, N, 2)`` are
        given (hand-built scenarios; UAVs given inside the arrival disc count as arrived at 0 s).
        ``velocities`` default to 0; ``destinations`` (with ``positions``) default to the
        common ``destination_m``. Held actions start at 0. The generator (or sequence of E
        generators) is kept for the following steps. Returns the observations
        ``(E, N, obs_dim)``.
        """
        wind = self.params.wind
        needs_rand = positions is None or (wind.model == "ou" and wind.std_mps > 0)
        gen = self._resolve_generator(generator, needs_rand)
        if gen is not None:
            self._generator = gen
        mask = self._env_mask(env_mask)
        idx = mask.nonzero().flatten()
        k = int(idx.numel())
        if k == 0:
            return self.observe()
        E, N = self.n_envs, self.n_uavs
        fk = dict(dtype=self.dtype, device=self.device)
        if positions is None:
            if isinstance(gen, torch.Generator):
                new_p, new_g = self._sample_starts(k, gen)
            else:
                drawn = [self._sample_starts(1, gen[int(i)]) for i in idx]
                new_p = torch.cat([p for p, _ in drawn])
                new_g = torch.cat([g for _, g in drawn])
        else:
            new_p = torch.as_tensor(positions, **fk).expand(E, N, 2)[idx]
            goal = self.params.destination_m if destinations is None else destinations
            new_g = torch.as_tensor(goal, **fk).expand(E, N, 2)[idx]
        if velocities is None:
            new_v = torch.zeros(k, N, 2, **fk)
        else:
            new_v = torch.as_tensor(velocities, **fk).expand(E, N, 2)[idx]
        if wind.model == "ou" and wind.std_mps > 0:
            if isinstance(gen, torch.Generator):
                new_w = ou_stationary_sample((k, N, 2), wind.std_mps, gen, **fk)
            else:
                new_w = ou_stationary_sample(
                    (k, N, 2), wind.std_mps, [gen[int(i)] for i in idx], **fk
                )
        else:
            new_w = torch.zeros(k, N, 2, **fk)
        self.position[idx] = new_p
        self.velocity[idx] = new_v
        self.wind_mps[idx] = new_w
        self.destination[idx] = new_g
        self.action[idx] = 0.0
        inside = (
            torch.linalg.vector_norm(new_p - new_g, dim=-1) <= self.params.arrival_radius_m
        )
        self.arrived[idx] = inside
        self.arrival_time_s[idx] = torch.where(
            inside,
            torch.zeros((), dtype=torch.float64),
            torch.tensor(math.nan, dtype=torch.float64),
        )
        self.time_s[idx] = 0.0
        self.done[idx] = inside.all(-1)
        active = ~self.arrived[idx]
        d = self._pair_distances(new_p)
        self._contact[idx] = (
            (d < self.params.collision_radius_m)
            & active[:, :, None]
            & active[:, None, :]
            & self._upper
        )
        self._any_contact = bool(self._contact.any())
        self._metrics.reset(mask)
        self._was_reset = True
        return self.observe()

    def observe(self) -> torch.Tensor:
        """Observations ``(E, N, obs_dim)``: ``((p - p_goal,n) / area_scale, v / max_speed)``,
        then ``(p - area centre) / area_scale`` with ``observe_position``. Own state only: a
        UAV senses nobody else; what it knows of the others comes in the helper's message."""
        scale = self.params.area_scale_m
        rel = (self.position - self.destination) / scale
        vel = torch.clamp(self.velocity / self.params.max_speed_mps, -1.0, 1.0)
        parts = (rel, vel, (self.position - self._centre) / scale) if (
            self.params.observe_position) else (rel, vel)
        return torch.cat(parts, dim=-1)

    @staticmethod
    def _pair_distances(p: torch.Tensor) -> torch.Tensor:
        """``(..., N, N)`` distances (per axis differences: no ``(..., N, N, 2)`` tensor)."""
        x, y = p[..., 0], p[..., 1]
        dx = x[..., :, None] - x[..., None, :]
        dy = y[..., :, None] - y[..., None, :]
        return torch.sqrt(dx * dx + dy * dy)  # same arithmetic as the in-place pass in step()

    def n_substeps(self, dt_s: float) -> int:
        """Number of equal sub-steps used for an interval ``dt_s``."""
        return max(1, math.ceil(dt_s / self.params.substep_s - 1e-9))

    def step(
        self,
        action: Any,
        dt_s: float = 0.1,
        generator: torch.Generator | Sequence[torch.Generator] | None = None,
        switch_s: Any = None,
    ) -> tuple[torch.Tensor, torch.Tensor, dict[str, Any]]:
        """Advance ``dt_s`` seconds; ``action`` ``(E, N, ACT_DIM)`` takes effect per UAV at
        ``switch_s`` ``(E, N)`` seconds after the step's start (clamped to ``[0, dt_s]``);
        before that the UAV holds its previous action (:attr:`action`). ``switch_s=None``: at
        once (training and the perfect-channel evaluation: the message arrives with no delay).

        Returns ``(obs (E, N, obs_dim), reward (E, N), info)`` (reward: module docstring).
        ``info``: ``time_s`` (E,), ``done`` (E,), ``arrived`` (E, N, cumulative),
        ``just_arrived``, ``truncated`` (horizon reached, not arrived), ``active`` (not arrived,
        environment live), ``arrival_time_s`` (NaN until arrival), ``distance_to_goal_m``,
        ``nearest_m`` (nearest active other UAV, inf if none), ``at_risk``, ``r_plus``,
        ``r_minus`` (all E, N; ``r_minus`` includes the collision penalty),
        ``collision_onsets`` (E, over the step's sub-steps), ``wind_mps`` (E, N, 2: OU state,
        or the last sub-step's mean wind velocity for ``gaussian``), ``n_substeps`` (int),
        ``substep_s`` (float, the sub-step length used).
        """
        if not self._was_reset:
            raise RuntimeError("call reset() before step()")
        dt = float(dt_s)
        if not (dt > 0 and math.isfinite(dt)):
            raise ValueError(f"dt_s must be a positive finite number, got {dt_s!r}")
        prm = self.params
        E, N = self.n_envs, self.n_uavs
        # the plant is not differentiable: an action straight from a network is taken as data
        a = torch.as_tensor(action, dtype=self.dtype, device=self.device).detach()
        if a.shape != (E, N, ACT_DIM):
            raise ValueError(f"action must have shape {(E, N, ACT_DIM)}, got {tuple(a.shape)}")
        acc = action_to_accel(a, prm.max_accel_mps2)
        switch = self._switch_times(switch_s, dt)
        acc_old = None if switch is None else action_to_accel(self.action, prm.max_accel_mps2)
        windy = prm.wind.model != "none" and prm.wind.std_mps > 0
        gen = self._resolve_generator(generator, windy)

        n_sub = self.n_substeps(dt)
        h = dt / n_sub
        live = ~self.done
        rewarded = live[:, None] & ~self.arrived
        t0 = self.time_s
        just_arrived = torch.zeros_like(self.arrived)
        steps_on = torch.zeros(E, dtype=torch.float64, device=self.device)
        horizon = prm.horizon_s - TIME_EPS_S
        onsets = torch.zeros(E, dtype=torch.int64, device=self.device)
        for i in range(n_sub):
            env_on = live & (t0 + i * h < horizon)
            just_arrived |= self._substep(i, h, env_on, acc, acc_old, switch, gen)
            steps_on = steps_on + env_on.to(torch.float64)
            if i + 1 < n_sub:  # the last sub-step is sampled below, with the reward's distances
                active_i = env_on[:, None] & ~self.arrived
                d_i = self._masked_distances(self.position, active_i)
                onsets += self._sample_contacts(d_i, env_on, active_i)[2]

        self.time_s = torch.where(live, torch.clamp(t0 + steps_on * h, max=prm.horizon_s), t0)
        timeout = self.time_s >= horizon
        self.done = self.done | (live & (self.arrived.all(-1) | timeout))
        self.action = torch.where(live[:, None, None], a, self.action)

        active = live[:, None] & ~self.arrived
        d_m = self._masked_distances(self.position, active, out=True)
        reward, r_plus, r_minus, d_goal = self._reward(d_m, active, rewarded)
        last_on = live & (t0 + (n_sub - 1) * h < horizon)
        nearest, at_risk, last_onsets = self._sample_contacts(
            d_m, last_on, active & last_on[:, None])
        onsets += last_onsets
        self._metrics.count_round(live)

        info = {
            "time_s": self.time_s,
            "done": self.done,
            "arrived": self.arrived,
            "just_arrived": just_arrived,
            "truncated": timeout[:, None] & ~self.arrived,
            "active": active,
            "arrival_time_s": self.arrival_time_s,
            "distance_to_goal_m": d_goal,
            "nearest_m": nearest.masked_fill(~active, math.inf),
            "at_risk": at_risk,
            "r_plus": r_plus,
            "r_minus": r_minus,
            "collision_onsets": onsets,
            "wind_mps": self.wind_mps,
            "n_substeps": n_sub,
            "substep_s": h,
        }
        return self.observe(), reward, info

    # ------------------------------------------------------------------ step stages
    def _switch_times(self, switch_s: Any, dt: float) -> torch.Tensor | None:
        """``(E, N)`` switching offsets in ``[0, dt]``, or None when every UAV switches at the
        start (the fast path: one acceleration for the whole interval)."""
        if switch_s is None:
            return None
        sw = torch.as_tensor(switch_s, dtype=torch.float64, device=self.device)
        if sw.shape != (self.n_envs, self.n_uavs):
            raise ValueError(f"switch_s must have shape {(self.n_envs, self.n_uavs)}, "
                             f"got {tuple(sw.shape)}")
        if not bool(torch.isfinite(sw).all()):
            raise ValueError("switch_s contains NaN or inf")
        sw = sw.clamp(0.0, dt)
        return sw if bool((sw > 0).any()) else None

    def _substep(
        self, i: int, h: float, env_on: torch.Tensor, acc: torch.Tensor,
        acc_old: torch.Tensor | None, switch: torch.Tensor | None, gen: Any,
    ) -> torch.Tensor:
        """Integrate sub-step ``i`` (kinematics, wind, arrival) in place; returns the UAVs that
        arrived in it. A UAV whose switch falls inside the sub-step integrates its old action
        up to the switch and the new one after it (exact piecewise-constant acceleration)."""
        prm, wind = self.params, self.params.wind
        p, v, w = self.position, self.velocity, self.wind_mps
        moving = env_on[:, None] & ~self.arrived
        if switch is None:
            p1, v1 = integrate_substep(p, v, acc, h, prm.max_speed_mps)
        else:
            f = ((switch - i * h) / h).clamp(0.0, 1.0).to(self.dtype)[..., None]
            pm, vm = integrate_substep(p, v, acc_old, f * h, prm.max_speed_mps)
            p1, v1 = integrate_substep(pm, vm, acc, (1.0 - f) * h, prm.max_speed_mps)
        if wind.model != "none" and wind.std_mps > 0:
            if wind.model == "gaussian":
                disp = gaussian_wind_displacement(
                    p.shape, h, wind.std_mps, gen, dtype=self.dtype, device=self.device
                )
                w = disp / h
            else:  # ou
                w, disp = ou_step(w, h, wind.tau_s, wind.std_mps, gen)
            p1 = p1 + disp
        goal = self.destination
        newly = torch.zeros_like(moving)
        # cheap necessary condition before the exact segment/disc test (triangle inequality)
        reach = _norm2(p - goal) <= prm.arrival_radius_m + _norm2(p1 - p)
        if bool((moving & reach).any()):
            hit, s = first_disc_entry(p, p1, goal, prm.arrival_radius_m)
            newly = moving & hit
            s3 = s[..., None]
            p1 = torch.where(newly[..., None], p + s3 * (p1 - p), p1)
            v1 = torch.where(newly[..., None], v + s3 * (v1 - v), v1)
            self.arrival_time_s = torch.where(
                newly, self.time_s[:, None] + (i + s.to(torch.float64)) * h, self.arrival_time_s
            )
            self.arrived = self.arrived | newly
        m3 = moving[..., None]
        self.position = torch.where(m3, p1, p)
        self.velocity = torch.where(m3, v1, v)
        self.wind_mps = w
        return newly

    def _masked_distances(
        self, p: torch.Tensor, active: torch.Tensor, out: bool = False
    ) -> torch.Tensor:
        """``[e, n, m]`` pair distance with inf where m == n or m is inactive: one tensor for
        r-, the nearest neighbour and contacts (rsqrt(inf) = 0), no masked (E, N, N) writes.
        ``out``: computed in a preallocated buffer (fresh multi-MB temporaries are several
        times slower on CPU at N = 64); valid until the next call with ``out``."""
        x, y = p[..., 0], p[..., 1]
        d_m = self._buf_d if out else torch.empty_like(self._buf_d)
        tmp = self._buf_inv
        torch.sub(x[:, :, None], x[:, None, :], out=d_m)
        torch.sub(y[:, :, None], y[:, None, :], out=tmp)
        d_m.square_().addcmul_(tmp, tmp).sqrt_()
        inactive_inf = torch.zeros(active.shape, dtype=self.dtype, device=self.device)
        inactive_inf.masked_fill_(~active, math.inf)
        return d_m.add_(self._eye_inf).add_(inactive_inf[:, None, :])

    def _reward(
        self, d_m: torch.Tensor, active: torch.Tensor, rewarded: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """``(reward, r_plus, r_minus, d_goal)`` on the end-of-step state (module docstring)."""
        rw, N = self.params.reward, self.n_uavs
        d_goal = _norm2(self.position - self.destination)
        inv_unit = 1.0 / rw.distance_unit_m
        r_plus = torch.clamp(
            torch.rsqrt(torch.clamp(d_goal, min=rw.min_distance_m) * inv_unit), max=rw.goal_cap
        )
        inv = self._buf_inv
        torch.clamp(d_m, min=rw.min_distance_m, out=inv)
        inv.mul_(inv_unit).rsqrt_()
        r_minus = inv.sum(-1) * -(rw.collision_weight / N)
        if rw.collision_penalty > 0:
            ramp = (1.0 - d_m / rw.safety_radius_m).clamp_(min=0.0).sum(-1)
            r_minus = r_minus - rw.collision_penalty * ramp
        zero = torch.zeros_like(r_plus)
        r_plus = torch.where(rewarded, r_plus, zero)
        r_minus = torch.where(rewarded, r_minus, zero)
        return r_plus + r_minus, r_plus, r_minus, d_goal

    def _sample_contacts(
        self, d_m: torch.Tensor, env_on: torch.Tensor, active: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """One metrics sample on masked distances ``d_m``: risk samples of the ``active`` UAVs
        and contact onsets of the environments that integrated (``env_on``). Returns
        ``(nearest, at_risk, onsets per environment)``."""
        E = self.n_envs
        r = self.params.collision_radius_m
        nearest = d_m.amin(-1)
        at_risk = active & (nearest < r)
        onset_count = torch.zeros(E, dtype=torch.int64, device=self.device)
        # contacts exist iff some UAV is at risk; skip the (E, N, N) pass when none is/was
        if self._any_contact or bool(at_risk.any()):
            contact = (d_m < r) & active[:, :, None] & self._upper
            onsets = contact & ~self._contact
            self._contact = torch.where(env_on[:, None, None], contact, self._contact)
            self._any_contact = bool(self._contact.any())
            if bool(onsets.any()):
                onset_count = torch.count_nonzero(onsets, dim=(-1, -2))
                per_uav = torch.count_nonzero(onsets, dim=-1) + torch.count_nonzero(onsets, dim=-2)
                self._metrics.add_events(onset_count, per_uav)
        self._metrics.sample(active, at_risk)
        return nearest, at_risk, onset_count

    def metrics(self) -> dict[str, Any]:
        """Per-environment metrics of the current episodes (tensors, copies).

        Keys: ``rounds`` (E,), ``time_s`` (E,), ``done`` (E,), ``arrived`` (E, N),
        ``arrival_time_s`` (E, N; NaN if not arrived), ``travel_time_s`` (E, N; horizon if not
        arrived), ``never_arrived`` (E, N), ``risk_samples``/``risk_hits`` (E, N),
        ``collision_risk`` (E,), ``collision_events`` (E,), ``collision_events_per_uav`` (E, N),
        ``horizon_s`` (float). Feed to :func:`summarize`.
        """
        m = self._metrics
        samples = m.risk_samples.sum(-1)
        hits = m.risk_hits.sum(-1)
        risk = torch.where(
            samples > 0,
            hits.to(torch.float64) / samples.clamp(min=1),
            torch.zeros_like(hits, dtype=torch.float64),
        )
        travel = torch.where(
            self.arrived,
            self.arrival_time_s,
            torch.full_like(self.arrival_time_s, self.params.horizon_s),
        )
        return {
            "rounds": m.rounds.clone(),
            "time_s": self.time_s.clone(),
            "done": self.done.clone(),
            "arrived": self.arrived.clone(),
            "arrival_time_s": self.arrival_time_s.clone(),
            "travel_time_s": travel,
            "never_arrived": ~self.arrived,
            "risk_samples": m.risk_samples.clone(),
            "risk_hits": m.risk_hits.clone(),
            "collision_risk": risk,
            "collision_events": m.collision_events.clone(),
            "collision_events_per_uav": m.collision_events_per_uav.clone(),
            "horizon_s": self.params.horizon_s,
        }

    def summary(self) -> dict[str, float | int]:
        """``summarize(self.metrics())``."""
        return summarize(self.metrics())

    # ------------------------------------------------------------------ checkpoints
    _STATE_TENSORS = ("position", "velocity", "wind_mps", "destination", "action", "arrived",
                      "arrival_time_s", "time_s", "done", "_contact")
    _METRIC_TENSORS = ("rounds", "risk_samples", "risk_hits", "collision_events",
                       "collision_events_per_uav")

    def state_dict(self) -> dict[str, Any]:
        """The dynamic state (plain tensors and flags) for checkpoints; the generator is not
        included (its owner saves it and passes it back to :meth:`step`)."""
        state: dict[str, Any] = {n: getattr(self, n).clone() for n in self._STATE_TENSORS}
        state["metrics"] = {n: getattr(self._metrics, n).clone() for n in self._METRIC_TENSORS}
        state["any_contact"] = bool(self._any_contact)
        state["was_reset"] = bool(self._was_reset)
        return state

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        """Restore what :meth:`state_dict` returned (same ``n_envs`` and ``num_uavs``)."""
        for n in self._STATE_TENSORS:
            cur = getattr(self, n)
            value = torch.as_tensor(state[n])
            if value.shape != cur.shape:
                raise ValueError(f"world state {n!r}: shape {tuple(value.shape)}, expected "
                                 f"{tuple(cur.shape)}")
            setattr(self, n, value.to(dtype=cur.dtype, device=cur.device).clone())
        for n in self._METRIC_TENSORS:
            getattr(self._metrics, n).copy_(torch.as_tensor(state["metrics"][n]))
        self._any_contact = bool(state["any_contact"])
        self._was_reset = bool(state["was_reset"])
