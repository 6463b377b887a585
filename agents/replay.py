"""Joint replay buffer: one entry holds the transition of *all* N agents of one environment.

The helper's messages couple the agents (agent n's critic reads a message computed from every
agent's embedding), so a sample must contain the whole team at one instant: the buffer stores
joint transitions, preallocated as ``(capacity, N, ...)`` tensors and filled as a ring.

Fields of one entry (all ``(N, ...)``):

* ``obs``, ``next_obs`` ``(N, obs_dim)``, ``act`` ``(N, act_dim)``, ``rew`` ``(N,)``;
* ``active`` ``(N,)`` bool: the agent was flying at the start of the transition (a landed agent
  is still in the entry, because the others' messages read its embedding, but it is masked out
  of every loss);
* ``arrived`` ``(N,)`` bool: the agent reached the destination during the transition (the
  learner bootstraps it from the absorbing goal state instead of the target V);
* ``steps`` ``(N,)`` float, only in a buffer made with ``multi_step=True`` (n-step targets,
  :mod:`agents.nstep`, or rounds of different length): the discount exponent of the bootstrap
  for that agent, ``gamma ** steps`` (``rew`` is then the discounted sum);
* ``held_*``, only in a buffer made with ``held_messages=True`` (training with the radio): what
  the message each agent acted on was computed from -- ``held_obs`` ``(N, N, obs_dim)``, row
  n the observations behind the embeddings the helper held for every UAV when it computed
  agent n's held message; ``held_have`` ``(N, N)`` bool, whether it held one at all (else
  zeros); ``held_fly`` ``(N, N)`` bool, the flying mask of that round; ``held_has`` ``(N,)``
  bool, whether agent n held any message (else it read zeros); ``held_round`` ``(N,)`` int,
  the round that message was computed in (agents whose messages share it share the sources:
  the learner computes each such set once);
* ``ctx`` ``(N, context_dim)``, only in a buffer made with ``context_dim`` (the networks read
  the radio context, :mod:`agents.context`): the context each agent acted with.

``sample`` draws indices with the caller's ``torch.Generator`` and gathers with
``index_select``; nothing in ``add`` or ``sample`` reads a tensor value on the host (the fill
level is a Python int known from the shapes). ``state_dict`` returns the filled part as plain
tensors (for checkpoints that load with ``weights_only=True``).
"""

from __future__ import annotations

from typing import Any, NamedTuple

import torch
from torch import Tensor

__all__ = ["Batch", "Held", "HELD_FIELDS", "ReplayBuffer"]

_FIELDS = ("obs", "act", "rew", "next_obs", "active", "arrived")
HELD_FIELDS = ("held_obs", "held_have", "held_fly", "held_has", "held_round")


class Held(NamedTuple):
    """What the held messages of a minibatch were computed from (module docstring)."""

    obs: Tensor  # (B, N, N, obs_dim)
    have: Tensor  # (B, N, N)
    fly: Tensor  # (B, N, N)
    has: Tensor  # (B, N)
    round: Tensor  # (B, N) int64: the round the message was computed in


class Batch(NamedTuple):
    """A minibatch of joint transitions, each field ``(B, N, ...)``; ``steps`` is None for
    one-step transitions, ``held`` None under a perfect channel."""

    obs: Tensor
    act: Tensor
    rew: Tensor
    next_obs: Tensor
    active: Tensor
    arrived: Tensor
    steps: Tensor | None = None
    held: Held | None = None
    ctx: Tensor | None = None  # (B, N, context_dim): the radio context of the actions


class ReplayBuffer:
    """Ring buffer of joint transitions, preallocated (see module docstring)."""

    def __init__(
        self,
        capacity: int,
        n_agents: int,
        obs_dim: int,
        act_dim: int,
        device: torch.device | str = "cpu",
        dtype: torch.dtype = torch.float32,
        multi_step: bool = False,
        held_messages: bool = False,
        context_dim: int = 0,
    ):
        if capacity < 1 or n_agents < 1 or obs_dim < 1 or act_dim < 1:
            raise ValueError(
                f"ReplayBuffer needs positive sizes, got capacity={capacity}, n_agents={n_agents}, "
                f"obs_dim={obs_dim}, act_dim={act_dim}"
            )
        self.capacity = int(capacity)
        self.n_agents, self.obs_dim, self.act_dim = int(n_agents), int(obs_dim), int(act_dim)
        c, n = self.capacity, self.n_agents
        f = dict(dtype=dtype, device=device)
        b = dict(dtype=torch.bool, device=device)
        self.obs = torch.zeros(c, n, obs_dim, **f)
        self.act = torch.zeros(c, n, act_dim, **f)
        self.rew = torch.zeros(c, n, **f)
        self.next_obs = torch.zeros(c, n, obs_dim, **f)
        self.active = torch.zeros(c, n, **b)
        self.arrived = torch.zeros(c, n, **b)
        self.fields = _FIELDS + (("steps",) if multi_step else ())
        if multi_step:
            self.steps = torch.ones(c, n, **f)
        self.held_messages = bool(held_messages)
        if held_messages:
            self.held_obs = torch.zeros(c, n, n, obs_dim, **f)
            self.held_have = torch.zeros(c, n, n, **b)
            self.held_fly = torch.zeros(c, n, n, **b)
            self.held_has = torch.zeros(c, n, **b)
            self.held_round = torch.zeros(c, n, dtype=torch.int64, device=device)
            self.fields = self.fields + HELD_FIELDS
        self.context_dim = int(context_dim)
        if context_dim:
            self.ctx = torch.zeros(c, n, context_dim, **f)
            self.fields = self.fields + ("ctx",)
        self.pos = 0  # next write index
        self.size = 0  # filled entries

    def __len__(self) -> int:
        return self.size

    def add(
        self,
        obs: Tensor,
        act: Tensor,
        rew: Tensor,
        next_obs: Tensor,
        active: Tensor,
        arrived: Tensor,
        steps: Tensor | None = None,
        held: Held | tuple | None = None,
        ctx: Tensor | None = None,
    ) -> None:
        """Append K joint transitions (each argument ``(K, N, ...)``), overwriting the oldest.
        ``steps`` is required by a ``multi_step`` buffer and refused by the others; ``held``
        likewise by a ``held_messages`` one, ``ctx`` by one with a ``context_dim``."""
        k = int(obs.shape[0])
        if (steps is not None) != ("steps" in self.fields):
            raise ValueError("steps must be given exactly when the buffer is multi_step")
        if (held is not None) != self.held_messages:
            raise ValueError("held must be given exactly when the buffer holds held_messages")
        if (ctx is not None) != bool(self.context_dim):
            raise ValueError("ctx must be given exactly when the buffer has a context_dim")
        if k == 0:
            return
        values = (obs, act, rew, next_obs, active, arrived) + (() if steps is None else (steps,))
        values = values + (() if held is None else tuple(held)) + (() if ctx is None else (ctx,))
        if k > self.capacity:  # keep the newest capacity entries
            values = tuple(t[-self.capacity :] for t in values)
            k = self.capacity
        end = self.pos + k
        if end <= self.capacity:
            self._write(slice(self.pos, end), *values)
        else:
            first = self.capacity - self.pos
            self._write(slice(self.pos, self.capacity), *(t[:first] for t in values))
            self._write(slice(0, k - first), *(t[first:] for t in values))
        self.pos = end % self.capacity
        self.size = min(self.size + k, self.capacity)

    def _write(self, sl: slice, *values: Tensor) -> None:
        for name, value in zip(self.fields, values, strict=True):
            getattr(self, name)[sl] = value

    def sample(self, batch_size: int, generator: torch.Generator | None = None) -> Batch:
        """``batch_size`` entries drawn uniformly with replacement."""
        if self.size == 0:
            raise ValueError("cannot sample from an empty replay buffer")
        idx = torch.randint(
            self.size, (batch_size,), generator=generator, device=self.obs.device
        )
        got = {name: torch.index_select(getattr(self, name), 0, idx) for name in self.fields}
        held = (Held(*(got.pop(name) for name in HELD_FIELDS)) if self.held_messages
                else None)
        return Batch(**got, held=held)

    # ------------------------------------------------------------------ checkpoints
    def state_dict(self) -> dict[str, Any]:
        """Plain data: the filled entries (in storage order) and the ring position."""
        state: dict[str, Any] = {
            "capacity": self.capacity,
            "pos": self.pos,
            "size": self.size,
        }
        for name in self.fields:
            state[name] = getattr(self, name)[: self.size].clone()
        return state

    def load_state_dict(self, state: dict[str, Any]) -> None:
        if int(state["capacity"]) != self.capacity:
            raise ValueError(
                f"replay buffer capacity mismatch: checkpoint {state['capacity']}, "
                f"scenario {self.capacity}"
            )
        size = int(state["size"])
        for name in self.fields:
            if name not in state:
                raise ValueError(f"replay buffer field {name!r} is missing (n-step setting?)")
            value = state[name]
            target = getattr(self, name)
            if tuple(value.shape[1:]) != tuple(target.shape[1:]) or value.shape[0] != size:
                raise ValueError(f"replay buffer field {name!r} has shape {tuple(value.shape)}")
            target.zero_()
            target[:size] = value
        self.size, self.pos = size, int(state["pos"])
