"""Training under the emulated radio (``training.channel: emulated``): the trainer's env steps
go through the batched control round (:class:`cosim.runtime.batched.BatchedRound`), so the
policy learns with the delays, stale messages, emergent intervals and late action switches it
is flown with.

Per episode each environment draws its link budget: the BS power uniformly from
``training.downlink_power_dbm`` (and the UAVs' from ``training.uplink_power_dbm``), so one
policy serves a power sweep; without a range, the scenario's power.

What the replay stores beside the transition: the sources of the message each agent acted on
(:mod:`agents.replay`, ``held_*``), so that the learner recomputes that message, with the
rounds it really came from, and its gradients reach the helper and the encoders.

Discount: per simulated second. A round of Delta seconds discounts the future by
``gamma ** (Delta / control.training_interval_s)`` (the semi-MDP discount): the value of
arriving then means the same time ahead whether the radio made the rounds 0.1 s or 0.6 s long,
as under the perfect channel's fixed 0.1 s rounds, instead of a horizon that stretches
sixfold in seconds when the links slow down (``gamma ** 1`` per round would make waiting in a
slow round look six times cheaper). The n-step sums discount each round's reward by the time
elapsed before it (:mod:`agents.nstep`).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from agents.spaces import ACT_DIM
from cosim.runtime.batched import BatchedRound, RoundOut, refusal

__all__ = ["RadioSteps"]

_CHANNEL_STREAM, _BUDGET_STREAM = 5, 6


class RadioSteps:
    """The batched round a :class:`~cosim.jobs.train.Trainer` steps under the emulated
    channel; its :attr:`world` is the trainer's world."""

    def __init__(self, trainer):
        scn = trainer.scn
        problem = refusal(scn, "perfect")
        if problem is not None:
            raise problem
        seed = trainer.seed
        self.scn = scn
        self.round = BatchedRound(
            scn, trainer.policy, trainer.n_envs, deterministic=False, track_sources=True,
            channel_rng=np.random.default_rng(np.random.SeedSequence([seed, _CHANNEL_STREAM])))
        self.budget_rng = np.random.default_rng(np.random.SeedSequence([seed, _BUDGET_STREAM]))
        self.t_ref = float(scn.control.training_interval_s)

    @property
    def world(self):
        return self.round.world

    def reset(self, generator: torch.Generator, env_mask: torch.Tensor) -> torch.Tensor:
        """New episodes in ``env_mask``, each with its own link budget."""
        obs = self.round.reset(generator, env_mask=env_mask)
        m = env_mask.numpy()
        t = self.scn.training
        for rng_range, powers in ((t.downlink_power_dbm, self.round.dl_power_dbm),
                                  (t.uplink_power_dbm, self.round.ul_power_dbm)):
            draw = self.budget_rng.uniform(0.0, 1.0, int(m.sum()))  # drawn with or without one
            if rng_range is not None:
                lo, hi = rng_range
                powers[m] = lo + (hi - lo) * draw
        return obs

    def step(self, uniform: bool, act_gen: torch.Generator,
             env_gen: torch.Generator) -> tuple[RoundOut, torch.Tensor, tuple]:
        """One round: actions uniform at random (``uniform``) or sampled from the actor on the
        held messages; returns the round, its duration in reference rounds (E,) and the
        sources of the messages acted on (clones, ``(E, N, ...)``)."""
        ag = self.round.agents

        def act(obs, x, m, ctx, flying):
            if uniform:
                return torch.rand(obs.shape[:-1] + (ACT_DIM,), generator=act_gen) * 2 - 1
            a, _ = ag.act(x, m, deterministic=False, generator=act_gen, ctx=ctx)
            return a

        out = self.round.step(act=act, generator=env_gen)
        r = self.round
        held = (r.msg_src_obs.clone(), r.msg_src_have.clone(), r.msg_src_fly.clone(),
                r.has_first, torch.from_numpy(r.m_round.copy()))  # holds any; its round
        return out, torch.from_numpy(out.interval_s / self.t_ref), held

    # ------------------------------------------------------------------ checkpoints
    def state_dict(self) -> dict[str, Any]:
        return {"round": self.round.state_dict(),
                "budget_rng": self.budget_rng.bit_generator.state}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.round.load_state_dict(state["round"])
        self.budget_rng.bit_generator.state = state["budget_rng"]
