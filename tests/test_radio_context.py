"""The radio context (``world.observe_message_age``, :mod:`agents.context`): the held message's
age and the last interval, read by the heads after the message.

- the co-simulation's agent nodes and the batched round compute the same context: a policy
  that reads it flies ``cosim run --transport direct`` and ``--engine batched`` bit for bit;
- the context moves the actions (its weights ablated, the flight changes) and it carries what
  it says: ages grow while downlinks are stale, 0 on delivery;
- a policy without the context warm-starts one with it into the same actions;
- a training that reads it trains, stores it, and resumes exactly.
"""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
import torch
from conftest import ROOT, run_interrupted
from test_batched_round import _assert_same_files, _scenario

from agents.context import AGE_CAP_ROUNDS, CONTEXT_DIM, message_context
from cosim import scenario as scn_mod
from cosim.jobs.run import RuntimeOptions, run_scenario
from cosim.jobs.train import CHECKPOINT, LOG, Trainer, train
from cosim.policy import Policy
from cosim.runtime.batched import BatchedRound
from cosim.runtime.options import episode_seed

CROSSING = ROOT / "scenarios" / "crossing.yaml"
SHIPPED = ROOT / "cosim" / "policies" / "crossing"


def _context_policy(method: str, scale: float) -> Policy:
    """The shipped crossing policy with a context read by weights of size ``scale``."""
    base = Policy.load(SHIPPED / f"{method}.pt")
    pol = Policy.fresh(method, base.num_uavs, obs_dim=base.agents.obs_dim,
                       share_parameters=base.agents.shared, context_dim=CONTEXT_DIM,
                       **base.helper_options)
    pol.agents.warm_start_from(base.agents, message_rows=base.agents.msg_dim)
    pol.helper.load_state_dict(base.helper.state_dict())
    with torch.no_grad():
        w = pol.agents.policy.head.layers[0].weight  # (sets, in, hidden): context rows last
        w[:, -CONTEXT_DIM:] = scale * torch.randn(w[:, -CONTEXT_DIM:].shape,
                                                  generator=torch.Generator().manual_seed(1))
    return pol


def test_the_context_says_how_old_the_held_message_is():
    ctx = message_context(np.array([True, True, False]), np.array([0, 3, 5]),
                          np.array([0.0, 0.9, 7.0]), 0.25)
    assert ctx.dtype == np.float32 and ctx.shape == (3, CONTEXT_DIM)
    np.testing.assert_allclose(ctx[0], [0.0, 0.0, 0.25])
    np.testing.assert_allclose(ctx[1], [3 / AGE_CAP_ROUNDS, 0.45, 0.25])
    np.testing.assert_allclose(ctx[2], [1.0, 1.0, 0.25])  # no message: the caps


def test_in_the_round_ages_grow_while_downlinks_are_stale():
    scn = _scenario(CROSSING, method="isha3", **{"radio.downlink.power_dbm": 32.0})
    rnd = BatchedRound(scn, _context_policy("isha3", 1.0), 4)
    rnd.reset([torch.Generator().manual_seed(episode_seed(0, e)) for e in range(4)])
    prev = prev_t = None
    held_over = 0
    for _ in range(40):
        out = rnd.step()
        ctx, got, f = out.ctx.numpy(), out.dl.delivered, out.flying.numpy()
        t = np.broadcast_to(out.t_k[:, None], f.shape)
        assert (ctx[got][:, :2] == 0).all()  # delivered this round: age 0
        if prev is not None:
            stale = f & ~got & (prev[..., 0] < 1.0)
            held_over += int(stale.sum())
            np.testing.assert_allclose(ctx[stale][:, 0], prev[stale][:, 0] + 1 / AGE_CAP_ROUNDS,
                                       rtol=1e-6)
            np.testing.assert_allclose(ctx[f][:, 2], (t - prev_t)[f], rtol=1e-6)
        prev, prev_t = ctx, t
    assert held_over > 0


@pytest.mark.slow
def test_a_context_policy_flies_the_cosimulation_and_the_batched_round_alike(tmp_path):
    """Direct nodes and the batched round: every transfer and episode column equal; with its
    context rows zeroed, the same policy flies differently (the context is read)."""
    scn = _scenario(CROSSING, method="isha3", **{"radio.downlink.power_dbm": 32.0})
    pol = _context_policy("isha3", 3.0)
    pol.save(tmp_path / "ctx.pt")
    for name, engine in (("direct", "cosim"), ("batched", "batched")):
        run_scenario(scn, tmp_path / name, episodes=2, trace=False, progress=False,
                     policy_path=str(tmp_path / "ctx.pt"), engine=engine,
                     options=RuntimeOptions(transport="direct"))
    _assert_same_files(tmp_path)
    with torch.no_grad():
        pol.agents.policy.head.layers[0].weight[:, -CONTEXT_DIM:] = 0.0
    pol.save(tmp_path / "ablated.pt")
    run_scenario(scn, tmp_path / "ablated", episodes=2, trace=False, progress=False,
                 policy_path=str(tmp_path / "ablated.pt"), engine="batched")
    a = pd.read_csv(tmp_path / "batched" / "episodes.csv")
    b = pd.read_csv(tmp_path / "ablated" / "episodes.csv")
    assert not np.allclose(a["travel_time_mean_s"], b["travel_time_mean_s"])


def test_a_policy_without_the_context_warm_starts_the_same_actions():
    scn = _scenario(CROSSING, method="isha1", **{"radio.downlink.power_dbm": 28.0})
    base = Policy.load(SHIPPED / "isha1.pt")
    pol = _context_policy("isha1", 0.0)
    pol.agents.warm_start_actor_from(base.agents)
    acts = []
    for p in (base, pol):
        rnd = BatchedRound(scn, p, 3)
        rnd.reset([torch.Generator().manual_seed(s) for s in range(3)])
        acts.append(torch.stack([rnd.step().action for _ in range(20)]))
    assert torch.equal(acts[0], acts[1])


SMOKE_FAST = [
    "world.horizon_s=5", "training.n_envs=4", "training.batch_size=32",
    "training.warmup_steps=60", "training.checkpoint_every=4", "training.lr=1e-3",
    "training.buffer_size=4000", "training.validation_episodes=2", "training.n_step=3",
    "world.observe_message_age=true",
]


@pytest.mark.parametrize("channel", ["emulated", "perfect"])
def test_a_training_that_reads_the_context_stores_it_and_resumes_exactly(tmp_path, channel):
    over = SMOKE_FAST + [f"training.channel={channel}"] + (
        ["training.downlink_power_dbm=[14,30]"] if channel == "emulated" else [])
    scn = scn_mod.load(ROOT / "scenarios" / "smoke.yaml", over)
    whole = train(scn, "isha1", tmp_path / "whole", episodes=8, seed=0, threads=1,
                  progress=False)
    assert whole["updates"] > 0
    state = torch.load(tmp_path / "whole" / CHECKPOINT, weights_only=True)
    ctx = state["replay"]["ctx"]
    assert ctx.shape[1:] == (3, CONTEXT_DIM)
    assert state["policy"]["context_dim"] == CONTEXT_DIM
    if channel == "emulated":
        assert ctx[..., 0].max() > 0  # some messages held over from earlier rounds
    else:
        assert (ctx[..., :2] == 0).all()  # the perfect channel: always this round's
    (tmp_path / "cut").mkdir()
    tr = Trainer(scn, "isha1", tmp_path / "cut", seed=0, threads=1)
    run_interrupted(tr, 8, after_steps=60)
    train(scn, "isha1", tmp_path / "cut", episodes=8, seed=0, resume=True, threads=1,
          progress=False)
    a, b = (pd.read_csv(tmp_path / d / LOG).drop(columns=["wall_s"]) for d in ("cut", "whole"))
    pd.testing.assert_frame_equal(a, b)


def test_a_long_round_pays_its_state_terms_per_reference_round():
    """reward_rate_s: r+, r- and the collision cost are rates (a 0.6 s round pays six 0.1 s
    rounds' worth), the progress term a distance (the same at any length); at the reference
    length nothing changes, bit for bit."""
    from cosim.plant.world import World

    cfg = _scenario(CROSSING).world
    worlds = [World(cfg, n_envs=3) for _ in range(4)]
    for w in worlds:
        w.reset(torch.Generator().manual_seed(5))
    a = torch.full((3, cfg.num_uavs, 2), 0.5)
    for _ in range(15):  # fly the UAVs towards each other
        for w in worlds:
            w.step(a, 0.1)
    d0 = (worlds[0].position - worlds[0].destination).norm(dim=-1)
    _, r_once, info = worlds[0].step(a, 0.6)
    _, r_rate, _ = worlds[1].step(a, 0.6, reward_rate_s=0.1)
    rw = cfg.reward
    rp = rw.progress_weight / rw.distance_unit_m * (d0 - info["distance_to_goal_m"])
    torch.testing.assert_close(r_rate, rp + 6.0 * (r_once - rp), rtol=1e-4, atol=3e-4)
    assert (info["r_minus"] < 0).any()  # some collision cost is in the comparison
    _, r_ref, _ = worlds[2].step(a, 0.1, reward_rate_s=0.1)
    _, r_plain, _ = worlds[3].step(a, 0.1)
    assert torch.equal(r_ref, r_plain)
