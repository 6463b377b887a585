"""The UAV world (plant): E environments x N UAVs stepped as one batch, in torch.

:class:`World` takes the scenario's ``world`` section (:class:`cosim.scenario.WorldConfig`, already
validated) as it is. Each environment holds ``N`` UAVs flying at a common altitude over the
region ``[0, area_x] x [0, area_y]``, each towards its destination: the paper's common
destination ``destination_m``, or, with ``start.mode: crossing``, the antipodal point of its
start on a circle (routes meet near the centre; :mod:`cosim.plant.starts`). The state of a UAV is
its position ``p`` (m) and its air-relative velocity ``v`` (m/s); the control is a normalised
acceleration (``agents.spaces.ACT_DIM`` = 2, norm clipped to 1, scaled by ``max_accel_mps2``),
held until the UAV's next action takes effect. :meth:`World.step` takes per-UAV switching times
inside the interval (causal timing: the co-simulation applies an action when the agent has
computed it, after its downlink); until its switch a UAV holds its previous action. The world
integrates an interval ``dt`` in ``ceil(dt / substep_s)`` equal sub-steps (the integrator:
:mod:`cosim.plant.kinematics`; the wind models: :mod:`cosim.plant.wind`), so a 1.0 s step is
computed like ten 0.1 s steps. Wind is independent per UAV and axis and moves the UAV without
changing its air-relative velocity. There is no boundary: a UAV can leave the region.

Arrival. A UAV arrives the first time its path enters the disc of radius ``arrival_radius_m``
around the destination. The path inside a sub-step is taken as the straight segment between the
sub-step's end points, and the arrival time is interpolated along it. An arrived UAV is *landed*:
its state is frozen at the arrival instant, it is no longer an obstacle for anybody (collisions,
negative rewards, risk metrics), its observation no longer changes and its reward is 0 from the
step after its arrival on.

Reward: :mod:`cosim.plant.reward`, on the state at the end of each step. Metrics (collision
risk, collision events, travel time): :mod:`cosim.plant.metrics`, sampled at the end of every
integration sub-step.

Episode end: an environment is ``done`` when all its UAVs arrived or its time reached
``horizon_s``. A sub-step that would start at or after the horizon is not integrated and
``time_s`` is clamped to the horizon (if ``horizon_s`` is not a multiple of the sub-step, the
last sub-step integrates less than ``substep_s`` past it). A done environment is inert (state
frozen, reward 0, no metric updates) until it is reset (``reset(env_mask=...)`` resets a subset).

Randomness (start positions, wind) comes only from the ``torch.Generator`` passed to
:meth:`World.reset` (kept for later steps) or to :meth:`World.step`. A sequence of E generators
gives every environment its own stream, so that a batch equals E separate runs with the same
seeds (this path loops over environments for the random draws only and is slower).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any, NamedTuple

import torch

from agents.spaces import ACT_DIM
from cosim.plant.contacts import Contacts
from cosim.plant.intervals import Substeps, substeps
from cosim.plant.kinematics import action_to_accel, enter_disc, integrate_substep, norm2
from cosim.plant.metrics import EpisodeMetrics, episode_metrics, summarize
from cosim.plant.reward import reward_terms
from cosim.plant.rng import resolve_generator
from cosim.plant.starts import sample_starts
from cosim.plant.wind import initial_wind, wind_draws, wind_substep
from cosim.scenario import WorldConfig

__all__ = ["World", "TIME_EPS_S"]

TIME_EPS_S = 1e-6
"""Tolerance (s) of horizon comparisons (float time accumulated over many steps)."""


class _EndOfStep(NamedTuple):
    """What the end-of-step state gives: the reward's terms and the last metrics sample."""

    reward: torch.Tensor
    r_plus: torch.Tensor
    r_minus: torch.Tensor
    d_goal: torch.Tensor
    active: torch.Tensor
    nearest: torch.Tensor
    at_risk: torch.Tensor
    onsets: torch.Tensor


class World:
    """Batched UAV plant. See the module docstring for the model.

    Shapes: E = ``n_envs``, N = ``cfg.num_uavs``. Observations ``(E, N, cfg.obs_dim)``:
    ``((p - p_goal,n) / area_scale, v / max_speed)`` and, with ``observe_position``,
    ``(p - area centre) / area_scale``; actions ``(E, N, ACT_DIM)``.
    """

    def __init__(
        self,
        cfg: WorldConfig,
        n_envs: int = 1,
        device: torch.device | str = "cpu",
        dtype: torch.dtype = torch.float32,
    ) -> None:
        if n_envs < 1:
            raise ValueError("n_envs must be >= 1")
        if dtype not in (torch.float32, torch.float64):
            raise ValueError("dtype must be torch.float32 or torch.float64")
        self.cfg = cfg
        self.n_envs = int(n_envs)
        self.n_uavs = cfg.num_uavs
        self.device = torch.device(device)
        self.dtype = dtype
        E, N = self.n_envs, self.n_uavs
        fk = dict(dtype=dtype, device=self.device)
        self._area = torch.tensor(cfg.area_m, **fk)
        self._centre = self._area / 2
        self.position = torch.zeros(E, N, 2, **fk)
        self.velocity = torch.zeros(E, N, 2, **fk)
        self.wind_mps = torch.zeros(E, N, 2, **fk)
        # each UAV's destination (the common one unless the start mode gives its own)
        self.destination = torch.tensor(cfg.destination_m, **fk).expand(E, N, 2).clone()
        self.action = torch.zeros(E, N, ACT_DIM, **fk)  # held until the next switch
        self.arrived = torch.zeros(E, N, dtype=torch.bool, device=self.device)
        self.arrival_time_s = torch.full((E, N), math.nan, dtype=torch.float64, device=self.device)
        self.time_s = torch.zeros(E, dtype=torch.float64, device=self.device)
        self.done = torch.ones(E, dtype=torch.bool, device=self.device)
        self._contacts = Contacts(E, N, cfg.collision_radius_m, dtype, self.device)
        self._metrics = EpisodeMetrics(E, N, self.device)
        self._generator: torch.Generator | list[torch.Generator] | None = None
        self.on_substep: Any = None  # an observer of the sub-steps (plant.flight_energy)
        self._was_reset = False

    # ------------------------------------------------------------------ helpers
    def _env_mask(self, env_mask: Any) -> torch.Tensor:
        if env_mask is None:
            return torch.ones(self.n_envs, dtype=torch.bool, device=self.device)
        m = torch.as_tensor(env_mask, device=self.device)
        if m.dtype != torch.bool or m.shape != (self.n_envs,):
            raise ValueError(f"env_mask must be a bool tensor of shape ({self.n_envs},)")
        return m

    def _given(self, value: Any, idx: torch.Tensor) -> torch.Tensor:
        """A caller's ``(E, N, 2)`` (or broadcastable) tensor, rows ``idx``."""
        fk = dict(dtype=self.dtype, device=self.device)
        return torch.as_tensor(value, **fk).expand(self.n_envs, self.n_uavs, 2)[idx]

    # ------------------------------------------------------------------ reset
    def reset(
        self,
        generator: torch.Generator | Sequence[torch.Generator] | None = None,
        env_mask: torch.Tensor | None = None,
        positions: Any = None,
        velocities: Any = None,
        destinations: Any = None,
    ) -> torch.Tensor:
        """Start new episodes (all environments, or those where ``env_mask`` is True).

        Start positions are sampled (``cfg.start``) unless ``positions`` ``(E, N, 2)`` are
        given (hand-built scenarios; UAVs given inside the arrival disc count as arrived at 0 s).
        ``velocities`` default to 0; ``destinations`` (with ``positions``) default to the
        common ``destination_m``. Held actions start at 0. The generator (or sequence of E
        generators) is kept for the following steps. Returns the observations
        ``(E, N, obs_dim)``.
        """
        wind = self.cfg.wind
        needs_rand = positions is None or (wind.model == "ou" and wind.std_mps > 0)
        gen = resolve_generator(generator, self._generator, self.n_envs, needs_rand)
        if gen is not None:
            self._generator = gen
        mask = self._env_mask(env_mask)
        idx = mask.nonzero().flatten()
        if int(idx.numel()) == 0:
            return self.observe()
        fk = dict(dtype=self.dtype, device=self.device)
        # draw order: starts, then the wind state
        if positions is None:
            new_p, new_g = sample_starts(self.cfg, idx, gen, **fk)
        else:
            goal = self.cfg.destination_m if destinations is None else destinations
            new_p, new_g = self._given(positions, idx), self._given(goal, idx)
        k, N = int(idx.numel()), self.n_uavs
        new_v = torch.zeros(k, N, 2, **fk) if velocities is None else self._given(velocities, idx)
        one_stream = gen is None or isinstance(gen, torch.Generator)
        streams = gen if one_stream else [gen[int(i)] for i in idx]
        new_w = initial_wind(wind, (k, N, 2), streams, **fk)
        self._write_starts(idx, new_p, new_v, new_w, new_g)
        self._metrics.reset(mask)
        self._was_reset = True
        return self.observe()

    def _write_starts(
        self, idx: torch.Tensor, new_p: torch.Tensor, new_v: torch.Tensor, new_w: torch.Tensor,
        new_g: torch.Tensor,
    ) -> None:
        """Write a fresh episode into the environments ``idx``: state, arrivals at 0 s (UAVs
        starting inside the arrival disc), clock, and the contacts already present."""
        self.position[idx] = new_p
        self.velocity[idx] = new_v
        self.wind_mps[idx] = new_w
        self.destination[idx] = new_g
        self.action[idx] = 0.0
        inside = torch.linalg.vector_norm(new_p - new_g, dim=-1) <= self.cfg.arrival_radius_m
        self.arrived[idx] = inside
        self.arrival_time_s[idx] = torch.where(
            inside,
            torch.zeros((), dtype=torch.float64),
            torch.tensor(math.nan, dtype=torch.float64),
        )
        self.time_s[idx] = 0.0
        self.done[idx] = inside.all(-1)
        self._contacts.reset(idx, new_p, ~self.arrived[idx])

    # ------------------------------------------------------------------ observe
    def observe(self) -> torch.Tensor:
        """Observations ``(E, N, obs_dim)``: ``((p - p_goal,n) / area_scale, v / max_speed)``,
        then ``(p - area centre) / area_scale`` with ``observe_position``. Own state only: a
        UAV senses nobody else; what it knows of the others comes in the helper's message."""
        scale = self.cfg.area_scale_m
        rel = (self.position - self.destination) / scale
        vel = torch.clamp(self.velocity / self.cfg.max_speed_mps, -1.0, 1.0)
        parts = (rel, vel, (self.position - self._centre) / scale) if (
            self.cfg.observe_position) else (rel, vel)
        return torch.cat(parts, dim=-1)

    def n_substeps(self, dt_s: float) -> int:
        """Number of equal sub-steps used for an interval ``dt_s``."""
        return substeps(dt_s, self.cfg.substep_s, self.n_envs, self.device).n

    # ------------------------------------------------------------------ step
    def step(
        self,
        action: Any,
        dt_s: float = 0.1,
        generator: torch.Generator | Sequence[torch.Generator] | None = None,
        switch_s: Any = None,
        reward_rate_s: float | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor, dict[str, Any]]:
        """Advance ``dt_s`` seconds; ``action`` ``(E, N, ACT_DIM)`` takes effect per UAV at
        ``switch_s`` ``(E, N)`` seconds after the step's start (clamped to ``[0, dt_s]``);
        before that the UAV holds its previous action (:attr:`action`). ``switch_s=None``: at
        once (training and the perfect-channel evaluation: the message arrives with no delay).

        Returns ``(obs (E, N, obs_dim), reward (E, N), info)`` (:mod:`cosim.plant.reward`).
        ``info``: ``time_s`` (E,), ``done`` (E,), ``arrived`` (E, N, cumulative),
        ``just_arrived``, ``truncated`` (horizon reached, not arrived), ``active`` (not arrived,
        environment live), ``arrival_time_s`` (NaN until arrival), ``distance_to_goal_m``,
        ``nearest_m`` (nearest active other UAV, inf if none), ``at_risk``, ``r_plus``,
        ``r_minus`` (all E, N; ``r_minus`` includes the collision penalty),
        ``collision_onsets`` (E, over the step's sub-steps), ``wind_mps`` (E, N, 2: OU state,
        or the last sub-step's mean wind velocity for ``gaussian``), ``n_substeps`` (int),
        ``substep_s`` (float, the sub-step length used).

        ``dt_s`` may also be one interval per environment (``(E,)``, a tensor or a sequence:
        the batched control round with the radio, whose intervals emerge per environment);
        each environment then integrates exactly as it would alone with its own float
        interval (its own number of sub-steps, its own wind draws from a per-environment
        generator), and ``n_substeps`` and ``substep_s`` are ``(E,)`` tensors.
        ``reward_rate_s``: the reward's state terms are rates per that many seconds, weighted
        by each step's length (:mod:`cosim.plant.reward`; None: once per step)."""
        if not self._was_reset:
            raise RuntimeError("call reset() before step()")
        sub = substeps(dt_s, self.cfg.substep_s, self.n_envs, self.device)
        a = self._action_tensor(action)
        acc = action_to_accel(a, self.cfg.max_accel_mps2)
        switch = self._switch_times(switch_s, sub.dt)
        acc_old = None if switch is None else action_to_accel(self.action, self.cfg.max_accel_mps2)
        gen = resolve_generator(generator, self._generator, self.n_envs, wind_draws(self.cfg.wind))

        live = ~self.done
        rewarded = live[:, None] & ~self.arrived
        t0 = self.time_s
        d_before = (norm2(self.position - self.destination)
                    if self.cfg.reward.progress_weight > 0 else None)
        just_arrived, steps_on, onsets = self._integrate(sub, live, acc, acc_old, switch, gen)
        timeout = self._advance_clock(live, t0, steps_on, sub.h)
        self.action = torch.where(live[:, None, None], a, self.action)
        last_on = live & (t0 + (sub.count - 1) * sub.h < self.cfg.horizon_s - TIME_EPS_S)
        weight = None if reward_rate_s is None else torch.as_tensor(
            sub.dt, dtype=torch.float64).expand(self.n_envs) / reward_rate_s
        end = self._end_of_step(live, rewarded, last_on, d_before, weight)
        onsets += end.onsets
        self._metrics.count_round(live)
        return self.observe(), end.reward, self._step_info(
            end, just_arrived, timeout, onsets, sub.count, sub.h)

    def _action_tensor(self, action: Any) -> torch.Tensor:
        # the plant is not differentiable: an action straight from a network is taken as data
        a = torch.as_tensor(action, dtype=self.dtype, device=self.device).detach()
        shape = (self.n_envs, self.n_uavs, ACT_DIM)
        if a.shape != shape:
            raise ValueError(f"action must have shape {shape}, got {tuple(a.shape)}")
        return a

    def _switch_times(self, switch_s: Any, dt: float | torch.Tensor) -> torch.Tensor | None:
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
        sw = sw.clamp(0.0, dt) if isinstance(dt, float) else torch.minimum(
            sw.clamp(min=0.0), dt[:, None])
        return sw if bool((sw > 0).any()) else None

    def _integrate(
        self, sub: Substeps, live: torch.Tensor, acc: torch.Tensor,
        acc_old: torch.Tensor | None, switch: torch.Tensor | None, gen: Any,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The step's sub-steps, each followed by a metrics sample (the last one is sampled by
        :meth:`_end_of_step`, with the reward's distances). Returns ``(just_arrived (E, N),
        sub-steps integrated per environment (E,), contact onsets (E,))``."""
        t0 = self.time_s
        just_arrived = torch.zeros_like(self.arrived)
        steps_on = torch.zeros(self.n_envs, dtype=torch.float64, device=self.device)
        horizon = self.cfg.horizon_s - TIME_EPS_S
        onsets = torch.zeros(self.n_envs, dtype=torch.int64, device=self.device)
        for i in range(sub.n):
            env_on = live & (t0 + i * sub.h < horizon)
            in_step = sub.on(i)  # per-environment intervals: the environments still stepping
            if in_step is not None:
                env_on = env_on & in_step
            just_arrived |= self._substep(i, sub, env_on, acc, acc_old, switch, gen, in_step)
            steps_on = steps_on + env_on.to(torch.float64)
            if i + 1 < sub.n:
                sampled = env_on if in_step is None else env_on & sub.on(i + 1)
                active_i = sampled[:, None] & ~self.arrived
                d_i = self._contacts.masked_distances(self.position, active_i)
                onsets += self._contacts.sample(d_i, sampled, active_i, self._metrics)[2]
        return just_arrived, steps_on, onsets

    def _advance_clock(
        self, live: torch.Tensor, t0: torch.Tensor, steps_on: torch.Tensor,
        h: float | torch.Tensor,
    ) -> torch.Tensor:
        """Move the live environments' clocks (clamped to the horizon) and end the episodes
        that are over; returns the environments at the horizon (E,)."""
        horizon_s = self.cfg.horizon_s
        self.time_s = torch.where(live, torch.clamp(t0 + steps_on * h, max=horizon_s), t0)
        timeout = self.time_s >= horizon_s - TIME_EPS_S
        self.done = self.done | (live & (self.arrived.all(-1) | timeout))
        return timeout

    def _substep(
        self, i: int, sub: Substeps, env_on: torch.Tensor, acc: torch.Tensor,
        acc_old: torch.Tensor | None, switch: torch.Tensor | None, gen: Any,
        in_step: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Integrate sub-step ``i`` (kinematics, wind, arrival) in place; returns the UAVs that
        arrived in it. A UAV whose switch falls inside the sub-step integrates its old action
        up to the switch and the new one after it (exact piecewise-constant acceleration).
        ``in_step``: with per-environment intervals, the environments that have a sub-step
        ``i`` (only they draw wind from a per-environment generator)."""
        v_max = self.cfg.max_speed_mps
        p, v, w = self.position, self.velocity, self.wind_mps
        moving = env_on[:, None] & ~self.arrived
        h, h_t = sub.state_h(self.dtype), sub.time_h()
        if switch is None:
            p1, v1 = integrate_substep(p, v, acc, h, v_max)
        else:
            f = ((switch - i * h_t) / h_t).clamp(0.0, 1.0).to(self.dtype)[..., None]
            pm, vm = integrate_substep(p, v, acc_old, f * h, v_max)
            p1, v1 = integrate_substep(pm, vm, acc, (1.0 - f) * h, v_max)
        if wind_draws(self.cfg.wind):
            w_new, disp = wind_substep(self.cfg.wind, w, sub.h, gen, in_step)
            if in_step is not None:  # an environment past its last sub-step keeps its wind
                w_new = torch.where(in_step[:, None, None], w_new, w)
            w = w_new
            p1 = p1 + disp
        p1, v1, newly = self._land(i, h_t, moving, p, v, p1, v1)
        if self.on_substep is not None:
            self.on_substep(self, i, h_t, moving, v, v1, newly)
        m3 = moving[..., None]
        self.position = torch.where(m3, p1, p)
        self.velocity = torch.where(m3, v1, v)
        self.wind_mps = w
        return newly

    def _land(
        self, i: int, h: float | torch.Tensor, moving: torch.Tensor, p: torch.Tensor,
        v: torch.Tensor, p1: torch.Tensor, v1: torch.Tensor,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Arrivals of the ``moving`` UAVs in sub-step ``i`` (:func:`enter_disc`) and their
        arrival times. Returns ``(p1, v1, newly arrived)``."""
        radius = self.cfg.arrival_radius_m
        p1, v1, newly, s = enter_disc(p, v, p1, v1, self.destination, radius, moving)
        if newly is None:
            return p1, v1, torch.zeros_like(moving)
        self.arrival_time_s = torch.where(
            newly, self.time_s[:, None] + (i + s.to(torch.float64)) * h, self.arrival_time_s
        )
        self.arrived = self.arrived | newly
        return p1, v1, newly

    def _end_of_step(
        self, live: torch.Tensor, rewarded: torch.Tensor, last_on: torch.Tensor,
        d_goal_before: torch.Tensor | None = None, weight: torch.Tensor | None = None,
    ) -> _EndOfStep:
        """The reward on the end-of-step state and the last sub-step's metrics sample (of the
        environments that integrated it, ``last_on``), from one masked distance tensor."""
        active = live[:, None] & ~self.arrived
        d_m = self._contacts.masked_distances(self.position, active, out=True)
        d_goal = norm2(self.position - self.destination)
        reward, r_plus, r_minus = reward_terms(
            d_goal, d_m, rewarded, self.cfg.reward, self.n_uavs, self._contacts.scratch,
            d_goal_before, weight)
        nearest, at_risk, onsets = self._contacts.sample(
            d_m, last_on, active & last_on[:, None], self._metrics)
        return _EndOfStep(reward, r_plus, r_minus, d_goal, active, nearest, at_risk, onsets)

    def _step_info(
        self, end: _EndOfStep, just_arrived: torch.Tensor, timeout: torch.Tensor,
        onsets: torch.Tensor, n_sub: int | torch.Tensor, h: float | torch.Tensor,
    ) -> dict[str, Any]:
        """The ``info`` of :meth:`step`."""
        return {
            "time_s": self.time_s, "done": self.done, "arrived": self.arrived,
            "just_arrived": just_arrived,
            "truncated": timeout[:, None] & ~self.arrived, "active": end.active,
            "arrival_time_s": self.arrival_time_s,
            "distance_to_goal_m": end.d_goal,
            "nearest_m": end.nearest.masked_fill(~end.active, math.inf), "at_risk": end.at_risk,
            "r_plus": end.r_plus, "r_minus": end.r_minus,
            "collision_onsets": onsets, "wind_mps": self.wind_mps,
            "n_substeps": n_sub,
            "substep_s": h,
        }

    # ------------------------------------------------------------------ metrics
    def metrics(self) -> dict[str, Any]:
        """Per-environment metrics of the current episodes (tensors, copies; the keys:
        :func:`cosim.plant.metrics.episode_metrics`). Feed to :func:`summarize`."""
        return episode_metrics(
            self._metrics, time_s=self.time_s, done=self.done, arrived=self.arrived,
            arrival_time_s=self.arrival_time_s, horizon_s=self.cfg.horizon_s,
        )

    def summary(self) -> dict[str, float | int]:
        """``summarize(self.metrics())``."""
        return summarize(self.metrics())

    # ------------------------------------------------------------------ checkpoints
    _STATE_TENSORS = ("position", "velocity", "wind_mps", "destination", "action", "arrived",
                      "arrival_time_s", "time_s", "done")
    _METRIC_TENSORS = ("rounds", "risk_samples", "risk_hits", "collision_events",
                       "collision_events_per_uav")

    def state_dict(self) -> dict[str, Any]:
        """The dynamic state (plain tensors and flags) for checkpoints; the generator is not
        included (its owner saves it and passes it back to :meth:`step`)."""
        state: dict[str, Any] = {n: getattr(self, n).clone() for n in self._STATE_TENSORS}
        state["_contact"] = self._contacts.contact.clone()  # key as in earlier checkpoints
        state["metrics"] = {n: getattr(self._metrics, n).clone() for n in self._METRIC_TENSORS}
        state["any_contact"] = bool(self._contacts.any)
        state["was_reset"] = bool(self._was_reset)
        return state

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        """Restore what :meth:`state_dict` returned (same ``n_envs`` and ``num_uavs``)."""
        for n in self._STATE_TENSORS:
            setattr(self, n, _restored(n, state[n], getattr(self, n)))
        self._contacts.contact = _restored("_contact", state["_contact"], self._contacts.contact)
        for n in self._METRIC_TENSORS:
            getattr(self._metrics, n).copy_(torch.as_tensor(state["metrics"][n]))
        self._contacts.any = bool(state["any_contact"])
        self._was_reset = bool(state["was_reset"])


def _restored(name: str, saved: Any, current: torch.Tensor) -> torch.Tensor:
    """A checkpointed tensor as a copy on ``current``'s dtype and device (same shape)."""
    value = torch.as_tensor(saved)
    if value.shape != current.shape:
        raise ValueError(f"world state {name!r}: shape {tuple(value.shape)}, expected "
                         f"{tuple(current.shape)}")
    return value.to(dtype=current.dtype, device=current.device).clone()
