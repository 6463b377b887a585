"""PettingZoo ``ParallelEnv`` adapter over the batched :class:`cosim.plant.world.World` (E = 1).

Built from the scenario's ``world`` section (:class:`cosim.scenario.WorldConfig`; its defaults
when none is given). Agents ``uav_0 .. uav_{N-1}``. Observation ``Box(4,)`` float32 (offset to
the destination / area scale, unbounded because wind can push a UAV out of the region;
velocity / max speed in [-1, 1]); action ``Box(-1, 1, (2,))`` float32 (normalised
acceleration). One ``step`` holds the actions for ``control_interval_s``. An agent
*terminates* when it arrives (it is then removed from ``agents``); all remaining agents are
*truncated* at the horizon. Agents missing from the action dict (none, in normal use) get a
zero action. Seeding: ``reset(seed=...)`` creates the world's ``torch.Generator``; ``reset()``
without a seed continues the current generator (seeded 0 on first use).
"""

from __future__ import annotations

import functools
from typing import Any

import numpy as np
import torch
from gymnasium import spaces
from pettingzoo import ParallelEnv

from agents.spaces import ACT_DIM, OBS_DIM
from cosim.plant.world import World
from cosim.scenario import WorldConfig

__all__ = ["UavParallelEnv"]


class UavParallelEnv(ParallelEnv):
    metadata = {"render_modes": ["ansi"], "name": "uav_cosim_v0", "is_parallelizable": True}

    def __init__(
        self,
        cfg: WorldConfig | None = None,
        render_mode: str | None = None,
        control_interval_s: float = 0.1,
    ) -> None:
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be None or one of {self.metadata['render_modes']}")
        if not control_interval_s > 0:
            raise ValueError("control_interval_s must be > 0")
        self.cfg = cfg if cfg is not None else WorldConfig()
        self.render_mode = render_mode
        self.control_interval_s = float(control_interval_s)
        self.world = World(self.cfg, n_envs=1)
        self.possible_agents = [f"uav_{i}" for i in range(self.cfg.num_uavs)]
        self.agents: list[str] = []
        self._index = {a: i for i, a in enumerate(self.possible_agents)}
        self._generator: torch.Generator | None = None
        high = np.array([np.inf, np.inf, 1.0, 1.0], dtype=np.float32)
        assert high.shape == (OBS_DIM,)
        self._obs_space = spaces.Box(-high, high, dtype=np.float32)
        self._act_space = spaces.Box(-1.0, 1.0, shape=(ACT_DIM,), dtype=np.float32)
        self._last_obs: np.ndarray | None = None

    @functools.lru_cache(maxsize=None)  # noqa: B019 - one space object per agent, as required
    def observation_space(self, agent: str) -> spaces.Box:
        return self._obs_space

    @functools.lru_cache(maxsize=None)  # noqa: B019
    def action_space(self, agent: str) -> spaces.Box:
        return self._act_space

    # ------------------------------------------------------------------ helpers
    def _obs_dict(self, obs: torch.Tensor, agents: list[str]) -> dict[str, np.ndarray]:
        arr = obs[0].cpu().numpy().astype(np.float32)
        self._last_obs = arr
        return {a: arr[self._index[a]].copy() for a in agents}

    def _info(self, i: int, info: dict[str, Any] | None = None) -> dict[str, Any]:
        w = self.world
        out = {
            "time_s": float(w.time_s[0]),
            "arrived": bool(w.arrived[0, i]),
            # None until arrival (NaN would break equality checks of infos)
            "arrival_time_s": float(w.arrival_time_s[0, i]) if bool(w.arrived[0, i]) else None,
            "position_m": w.position[0, i].cpu().numpy().astype(np.float64),
        }
        if info is not None:
            out["distance_to_goal_m"] = float(info["distance_to_goal_m"][0, i])
            out["nearest_m"] = float(info["nearest_m"][0, i])
            out["at_risk"] = bool(info["at_risk"][0, i])
        return out

    # ------------------------------------------------------------------ API
    def reset(
        self, seed: int | None = None, options: dict | None = None
    ) -> tuple[dict[str, np.ndarray], dict[str, dict]]:
        if seed is not None:
            self._generator = torch.Generator().manual_seed(int(seed))
        elif self._generator is None:
            self._generator = torch.Generator().manual_seed(0)
        obs = self.world.reset(self._generator)
        arrived = self.world.arrived[0]
        self.agents = [a for a in self.possible_agents if not bool(arrived[self._index[a]])]
        return self._obs_dict(obs, self.agents), {
            a: self._info(self._index[a]) for a in self.agents
        }

    def step(self, actions: dict[str, Any]):
        if not self.agents:
            raise RuntimeError("step() called with no live agents; call reset()")
        N = self.cfg.num_uavs
        act = np.zeros((1, N, ACT_DIM), dtype=np.float32)
        for a, u in actions.items():
            if a in self._index:
                act[0, self._index[a]] = np.asarray(u, dtype=np.float32).reshape(ACT_DIM)
        obs, reward, info = self.world.step(torch.from_numpy(act), self.control_interval_s)
        live = self.agents
        obs_d = self._obs_dict(obs, live)
        r = reward[0].cpu().numpy()
        arrived = info["arrived"][0]
        truncated = info["truncated"][0]
        rewards = {a: float(r[self._index[a]]) for a in live}
        terms = {a: bool(arrived[self._index[a]]) for a in live}
        truncs = {a: bool(truncated[self._index[a]]) and not terms[a] for a in live}
        infos = {a: self._info(self._index[a], info) for a in live}
        self.agents = [a for a in live if not (terms[a] or truncs[a])]
        return obs_d, rewards, terms, truncs, infos

    def render(self) -> str | None:
        if self.render_mode is None:
            return None
        w = self.world
        lines = [f"t = {float(w.time_s[0]):.2f} s"]
        for a in self.possible_agents:
            i = self._index[a]
            x, y = (float(c) for c in w.position[0, i])
            vx, vy = (float(c) for c in w.velocity[0, i])
            state = "arrived" if bool(w.arrived[0, i]) else "flying"
            lines.append(f"{a}: p=({x:.1f}, {y:.1f}) m v=({vx:.1f}, {vy:.1f}) m/s {state}")
        return "\n".join(lines)

    def state(self) -> np.ndarray:
        """Global state: all UAVs' observations, flattened ``(N * OBS_DIM,)`` float32."""
        return self.world.observe()[0].cpu().numpy().astype(np.float32).reshape(-1)

    def metrics(self) -> dict[str, Any]:
        return self.world.metrics()

    def close(self) -> None:
        pass
