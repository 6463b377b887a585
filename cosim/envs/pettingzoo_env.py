"""The batched control round with the radio as a PettingZoo ``ParallelEnv``: one environment
(E = 1) of :class:`~cosim.envs.core.RadioEnvCore`, the same round, radio and observations as
the TorchRL environment.

Agents ``uav_0 .. uav_{N-1}``. Each observes a ``Dict`` of the core's fields (own state, the
held message, in ``comm="raw"`` its mask and ages, the radio context) and acts with a
``Box(-1, 1, (2 [+ vector_dim],))``. An agent *terminates* when it arrives (it leaves
``agents``; the round goes on for the others and its slot in their messages goes silent); the
agents still flying are *truncated* at the horizon. Agents missing from the action dict get a
zero action (and upload a zero vector). Infos: the simulated time, the length of the round
just flown (``interval_s``: the discount counts seconds), whether the UAV is at collision
risk. Seeding: ``reset(seed=...)`` seeds the plant and the channel; ``reset()`` without one
continues the current generators (seeded 0 at construction).
"""

from __future__ import annotations

import functools
from typing import Any

import numpy as np
import torch
from gymnasium import spaces
from pettingzoo import ParallelEnv

from cosim.envs.core import RadioEnvCore

__all__ = ["RadioParallelEnv"]


def _space(shape: tuple[int, ...], dtype: torch.dtype) -> spaces.Space:
    if dtype == torch.bool:
        return spaces.MultiBinary(list(shape))
    return spaces.Box(-np.inf, np.inf, shape=shape, dtype=np.float32)


class RadioParallelEnv(ParallelEnv):
    """PettingZoo view of a one-environment :class:`RadioEnvCore` (module docstring); build
    it with :func:`cosim.envs.make_pettingzoo_env`."""

    metadata = {"render_modes": [], "name": "uav_cosim_radio_v0", "is_parallelizable": True}

    def __init__(self, core: RadioEnvCore):
        if core.E != 1:
            raise ValueError(f"the PettingZoo environment flies one environment, got {core.E}")
        self.core = core
        self.render_mode = None
        self.possible_agents = [f"uav_{i}" for i in range(core.N)]
        self.agents: list[str] = []
        self._index = {a: i for i, a in enumerate(self.possible_agents)}
        self._fields = {k: v for k, v in core.fields.items() if k != "mask"}
        self._obs_space = spaces.Dict({k: _space(*v) for k, v in self._fields.items()})
        self._act_space = spaces.Box(-1.0, 1.0, shape=(core.action_dim,), dtype=np.float32)

    @functools.lru_cache(maxsize=None)  # noqa: B019 - one space object per agent, as required
    def observation_space(self, agent: str) -> spaces.Dict:
        return self._obs_space

    @functools.lru_cache(maxsize=None)  # noqa: B019
    def action_space(self, agent: str) -> spaces.Box:
        return self._act_space

    # ------------------------------------------------------------------ helpers
    def _obs(self, obs: dict[str, torch.Tensor], agents: list[str]) -> dict[str, dict]:
        arrays = {}
        for k, (_, dtype) in self._fields.items():
            a = obs[k][0].numpy()
            arrays[k] = a.astype(np.int8) if dtype == torch.bool else a.astype(np.float32)
        return {a: {k: v[self._index[a]].copy() for k, v in arrays.items()} for a in agents}

    def _info(self, i: int, interval_s: float, at_risk: torch.Tensor | None) -> dict[str, Any]:
        w = self.core.round.world
        return {"time_s": float(w.time_s[0]), "interval_s": interval_s,
                "arrived": bool(w.arrived[0, i]),
                "at_risk": False if at_risk is None else bool(at_risk[0, i])}

    # ------------------------------------------------------------------ API
    def reset(self, seed: int | None = None, options: dict | None = None):
        if seed is not None:
            self.core.seed(int(seed))
        obs = self.core.reset()
        flying = obs["mask"][0]
        self.agents = [a for a in self.possible_agents if bool(flying[self._index[a]])]
        return self._obs(obs, self.agents), {
            a: self._info(self._index[a], 0.0, None) for a in self.agents}

    def step(self, actions: dict[str, Any]):
        if not self.agents:
            raise RuntimeError("step() called with no live agents; call reset()")
        act = np.zeros((1, self.core.N, self.core.action_dim), dtype=np.float32)
        for a, u in actions.items():
            if a in self._index:
                act[0, self._index[a]] = np.asarray(u, dtype=np.float32).reshape(-1)
        s = self.core.step(torch.from_numpy(act))
        live = self.agents
        arrived, done = s.info["arrived"][0], bool(s.done[0])
        r = s.reward[0].numpy()
        rewards = {a: float(r[self._index[a]]) for a in live}
        terms = {a: bool(arrived[self._index[a]]) for a in live}
        truncs = {a: done and not terms[a] for a in live}
        interval = float(s.interval_s[0])
        infos = {a: self._info(self._index[a], interval, s.info["at_risk"]) for a in live}
        obs = self._obs(s.obs, live)
        self.agents = [a for a in live if not (terms[a] or truncs[a])]
        return obs, rewards, terms, truncs, infos

    def state(self) -> np.ndarray:
        """Global state: every UAV's own observation, flattened ``(N * obs_dim,)``."""
        return self.core.pending.obs[0].numpy().astype(np.float32).reshape(-1)

    def metrics(self) -> dict:
        return self.core.metrics()

    def close(self) -> None:
        pass
