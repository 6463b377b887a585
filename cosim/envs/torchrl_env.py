"""The batched control round with the radio as a TorchRL ``EnvBase`` (``pip install -e
".[rl]"``): :class:`RadioRoundEnv`, batched over E environments, one group ``"agents"`` of
the N UAVs (TorchRL's multi-agent layout, as its VMAS wrapper has it).

Entries, with batch size ``(E,)`` at the root and ``(E, N)`` in the group:

* ``("agents", "observation")`` and the other fields of :attr:`RadioEnvCore.fields`: own
  state, the held message (and in ``comm="raw"`` its mask and ages), the radio context,
  ``("agents", "mask")`` (the UAV still flies: landed ones stay in the batch, their actions
  are ignored and their reward is 0);
* ``"interval_s"`` ``(E, 1)``: the length of the round that led here (0 after a reset), for
  a discount per simulated second;
* ``("agents", "action")`` ``(E, N, 2 [+ vector_dim])`` in [-1, 1];
* ``("agents", "reward")`` ``(E, N, 1)``;
* ``"done"``, ``"terminated"`` (every UAV arrived), ``"truncated"`` (the horizon) ``(E, 1)``.

A reset with ``"_reset"`` ``(E, 1)`` restarts those environments only (:mod:`cosim.envs.subset`);
``set_seed`` seeds the plant and the channel (:meth:`RadioEnvCore.seed`).
"""

from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from cosim.envs.core import RadioEnvCore

__all__ = ["RadioRoundEnv"]

GROUP = "agents"


class RadioRoundEnv(EnvBase):
    """TorchRL environment over a :class:`~cosim.envs.core.RadioEnvCore` (module docstring);
    build it with :func:`cosim.envs.make_torchrl_env`."""

    def __init__(self, core: RadioEnvCore):
        super().__init__(device="cpu", batch_size=torch.Size([core.E]))
        self.core = core
        self.n_agents = core.N
        self.group_map = {GROUP: [f"uav_{i}" for i in range(core.N)]}
        self._make_specs()

    def _make_specs(self) -> None:
        c = self.core
        E, N = c.E, c.N
        group = {}
        for name, (shape, dtype) in c.fields.items():
            full = (E, N, *shape)
            group[name] = (Categorical(n=2, shape=full, dtype=torch.bool) if dtype == torch.bool
                           else Unbounded(shape=full, dtype=dtype))
        self.observation_spec = Composite(
            {GROUP: Composite(group, shape=(E, N)),
             "interval_s": Unbounded(shape=(E, 1), dtype=torch.float32)}, shape=(E,))
        self.action_spec = Composite(
            {GROUP: Composite({"action": Bounded(-1.0, 1.0, shape=(E, N, c.action_dim),
                                                 dtype=torch.float32)}, shape=(E, N))},
            shape=(E,))
        self.reward_spec = Composite(
            {GROUP: Composite({"reward": Unbounded(shape=(E, N, 1), dtype=torch.float32)},
                              shape=(E, N))}, shape=(E,))
        flag = Categorical(n=2, shape=(E, 1), dtype=torch.bool)
        self.done_spec = Composite(
            {"done": flag, "terminated": flag.clone(), "truncated": flag.clone()}, shape=(E,))

    # ------------------------------------------------------------------ EnvBase
    def _set_seed(self, seed: int | None) -> None:
        self.core.seed(0 if seed is None else int(seed))

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        mask = None
        if tensordict is not None and "_reset" in tensordict.keys():
            mask = tensordict.get("_reset").reshape(self.core.E)
        obs = self.core.reset(mask)  # TorchRL keeps the other environments' entries
        return self._out(obs, torch.zeros(self.core.E, 1), *self.core.flags())

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        s = self.core.step(tensordict.get((GROUP, "action")))
        out = self._out(s.obs, s.interval_s[:, None], s.done, s.terminated, s.truncated)
        out.set((GROUP, "reward"), s.reward[..., None])
        return out

    def _out(self, obs, interval, done, terminated, truncated) -> TensorDict:
        E, N = self.core.E, self.core.N
        return TensorDict(
            {GROUP: TensorDict(obs, batch_size=(E, N)), "interval_s": interval,
             "done": done[:, None], "terminated": terminated[:, None],
             "truncated": truncated[:, None]}, batch_size=(E,))

    # ------------------------------------------------------------------ extras
    def metrics(self) -> dict:
        """The current episodes' plant metrics per environment (collision risk, ...)."""
        return self.core.metrics()
