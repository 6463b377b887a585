"""n-step transitions from a batch of environments stepped together.

With one-step targets ``y = r + gamma V'(s')`` the value of an arrival travels one round back
per lag of the target V (1 / tau updates), which is what bounds how fast a sparse goal is
learnt. An n-step target sums n rounds of reward before it bootstraps,

    y = sum_{j < m} gamma^j r_{t+j}  +  gamma^m V'(s_{t+m}),

with m = n, or fewer where the window ends early: at the agent's arrival (the absorbing goal
value replaces V', as in the one-step target) or at the episode's end (truncation: V' at the
last state). Replay samples the transitions off-policy without correction, as n-step SAC and
Rainbow-style learners do; the bias is that of the window's old actions, small for small n.

:class:`NStepWindow` holds the last n batched steps of all E environments (tensors, no loop
over environments or agents) and, once it is full, returns the n-step transition that starts
at its oldest step for every environment that was live then. All agents of one environment
share the window's next state (the helper's messages at s_{t+m} read every agent's state);
each agent has its own ``steps`` (m, shorter for an agent that arrived inside the window).

Rounds of different length (training with the radio): ``push(..., duration=d)`` gives each
environment's step its length in reference rounds (``(E,)``, the interval over
``control.training_interval_s``); the discount then counts simulated time, the reward of step
j is discounted by ``gamma ** (elapsed before j)`` and ``steps`` is the window's elapsed
length. ``extra``: tensors of the window's first step handed back with its transition (what
the held messages were computed from).
"""

from __future__ import annotations

from collections import deque
from typing import Any

import torch
from torch import Tensor

__all__ = ["NStepWindow"]

_STEP_FIELDS = ("obs", "act", "rew", "next_obs", "active", "arrived", "live", "done")


class NStepWindow:
    """The last ``n`` batched env steps; :meth:`push` returns n-step transitions."""

    def __init__(self, n: int, gamma: float):
        if n < 1:
            raise ValueError(f"n-step window needs n >= 1, got {n}")
        self.n, self.gamma = int(n), float(gamma)
        self.steps: deque[dict[str, Tensor]] = deque()

    def push(self, obs: Tensor, act: Tensor, rew: Tensor, next_obs: Tensor, active: Tensor,
             arrived: Tensor, live: Tensor, done: Tensor, duration: Tensor | None = None,
             extra: tuple[Tensor, ...] = ()) -> tuple[Tensor, ...] | None:
        """Add one batched step (``(E, N, ...)`` tensors; ``live`` (E,): the env held an episode
        at the step's start; ``done`` (E,): the episode ended in this step; ``arrived``: the
        agent arrived in this step). Returns ``(obs, act, rew, next_obs, active, arrived,
        steps)``, each ``(K, N, ...)`` for the K envs live at the oldest step, once n steps are
        held (followed by the oldest step's ``extra``); else None."""
        values = (obs, act, rew, next_obs, active, arrived, live, done)
        # copies: the world may update its state tensors in place at a reset
        step = {k: v.clone() for k, v in zip(_STEP_FIELDS, values, strict=True)}
        if duration is not None:
            step["duration"] = duration.to(rew.dtype).clone()
        for i, t in enumerate(extra):
            step[f"extra{i}"] = t.clone()
        self.steps.append(step)
        if len(self.steps) < self.n:
            return None
        out = self._oldest()
        self.steps.popleft()
        return out

    def _oldest(self) -> tuple[Tensor, ...]:
        first = self.steps[0]
        env_on = first["live"].clone()  # (E,) the oldest step's episode is still running
        alive = first["active"].clone()  # (E, N) flying, not yet arrived inside the window
        rew = torch.zeros_like(first["rew"])
        steps = torch.zeros_like(first["rew"])
        arrived = torch.zeros_like(first["arrived"])
        last = torch.zeros(env_on.shape, dtype=torch.long)  # the window's last step per env
        timed = "duration" in first
        for j, s in enumerate(self.steps):  # over the n steps of the window, not envs or agents
            if j > 0:
                env_on = env_on & ~self.steps[j - 1]["done"]
            on = alive & env_on[:, None]
            if timed:  # discount by the simulated time elapsed before this step
                rew = rew + torch.pow(self.gamma, steps) * s["rew"] * on
                steps = steps + on * s["duration"][:, None]
            else:
                rew = rew + (self.gamma ** j) * s["rew"] * on
                steps = steps + on
            just = on & s["arrived"]
            arrived |= just
            alive = alive & ~just
            last = torch.where(env_on, j, last)
        envs = torch.arange(env_on.shape[0])
        next_obs = torch.stack([s["next_obs"] for s in self.steps])[last, envs]
        idx = first["live"].nonzero().squeeze(1)
        # an agent landed before the window (inactive) spans one step, as in the one-step case
        one = first["duration"][:, None].expand_as(steps) if timed else torch.ones_like(steps)
        steps = torch.where(first["active"], steps, one)
        extra = tuple(first[k] for k in sorted(k for k in first if k.startswith("extra")))
        return tuple(t[idx] for t in (first["obs"], first["act"], rew, next_obs,
                                      first["active"], arrived, steps, *extra))

    def state_dict(self) -> dict[str, Any]:
        return {"n": self.n, "steps": [{k: v.clone() for k, v in s.items()} for s in self.steps]}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        if int(state["n"]) != self.n:
            raise ValueError(f"n-step window mismatch: checkpoint n={state['n']}, "
                             f"this run n={self.n}")
        self.steps = deque({k: v.clone() for k, v in s.items()} for s in state["steps"])
