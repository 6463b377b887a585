"""Stacked per-agent SAC networks: shapes, equivalence with per-agent layers, the squashed
Gaussian, the target update, gradients and parameter counts."""

from __future__ import annotations

import itertools
import math

import pytest
import torch
from reference_agents import LoopAgents
from torch import nn

from agents.networks import KINDS, SACAgents, squashed_gaussian, tanh_log_det
from agents.spaces import ACT_DIM, EMBED_DIM, OBS_DIM
from agents.stacked import StackedLinear, StackedMLP

BATCHES = [(), (5,), (2, 3)]


def _inputs(batch, n, msg_dim, seed=0, dtype=torch.float32):
    g = torch.Generator().manual_seed(seed)
    obs = torch.randn(*batch, n, OBS_DIM, generator=g, dtype=dtype)
    act = torch.rand(*batch, n, ACT_DIM, generator=g, dtype=dtype) * 2 - 1
    msg = torch.randn(*batch, n, msg_dim, generator=g, dtype=dtype)
    return obs, act, msg


# ---- StackedLinear / StackedMLP ------------------------------------------------------------


@pytest.mark.parametrize("n", [1, 3, 7])
@pytest.mark.parametrize("batch", BATCHES)
@pytest.mark.parametrize("bias", [True, False])
def test_stacked_linear_equals_per_agent_linear(n, batch, bias):
    torch.manual_seed(n)
    layer = StackedLinear(n, 5, 4, bias=bias)
    assert layer.weight.shape == (n, 5, 4)
    if bias:
        assert layer.bias.shape == (n, 1, 4)
    else:
        assert layer.bias is None
    x = torch.randn(*batch, n, 5)
    y = layer(x)
    assert y.shape == (*batch, n, 4)
    for k in range(n):
        ref = nn.Linear(5, 4, bias=bias)
        with torch.no_grad():
            ref.weight.copy_(layer.weight[k].T)
            if bias:
                ref.bias.copy_(layer.bias[k, 0])
        torch.testing.assert_close(y[..., k, :], ref(x[..., k, :]))


def test_stacked_linear_init_like_nn_linear_per_agent():
    torch.manual_seed(0)
    layer = StackedLinear(8, 50, 30)
    bound = 1 / math.sqrt(50)
    assert layer.weight.abs().max() <= bound
    assert layer.bias.abs().max() <= bound
    # roughly uniform over the whole range, independently drawn for each agent
    assert layer.weight.abs().max() > 0.95 * bound
    assert layer.weight.std().item() == pytest.approx(bound / math.sqrt(3), rel=0.05)
    assert not torch.equal(layer.weight[0], layer.weight[1])


def test_stacked_linear_rejects_wrong_shape():
    layer = StackedLinear(3, 5, 4)
    with pytest.raises(ValueError):
        layer(torch.randn(2, 4, 5))  # wrong N
    with pytest.raises(ValueError):
        layer(torch.randn(2, 3, 6))  # wrong in_features


@pytest.mark.parametrize("batch", BATCHES)
def test_stacked_mlp_equals_per_agent_sequential(batch):
    torch.manual_seed(1)
    n, sizes = 4, (3, 8, 8, 2)
    mlp = StackedMLP(n, sizes, final_activation=nn.Tanh)
    x = torch.randn(*batch, n, 3)
    y = mlp(x)
    assert y.shape == (*batch, n, 2)
    linears = [m for m in mlp.layers if isinstance(m, StackedLinear)]
    assert [(m.in_features, m.out_features) for m in linears] == [(3, 8), (8, 8), (8, 2)]
    for k in range(n):
        h = x[..., k, :]
        for i, lin in enumerate(linears):
            h = h @ lin.weight[k] + lin.bias[k, 0]
            h = torch.relu(h) if i < len(linears) - 1 else torch.tanh(h)
        torch.testing.assert_close(y[..., k, :], h)


# ---- SACAgents: shapes and equivalence ----------------------------------------------------


@pytest.mark.parametrize("n", [2, 4, 9])
@pytest.mark.parametrize("batch", BATCHES)
def test_sac_agents_shapes(n, batch):
    msg_dim = 21
    agents = SACAgents(n, msg_dim)
    obs, act, msg = _inputs(batch, n, msg_dim)
    x = agents.actor_embed(obs)
    assert x.shape == (*batch, n, EMBED_DIM)
    a, logp = agents.act(x, msg)
    assert a.shape == (*batch, n, ACT_DIM)
    assert logp.shape == (*batch, n)
    mean, log_std = agents.policy_params(x, msg)
    assert mean.shape == log_std.shape == (*batch, n, ACT_DIM)
    xq1, xq2 = agents.q_embed(obs, act)
    assert xq1.shape == xq2.shape == (*batch, n, EMBED_DIM)
    q1, q2 = agents.q_values(xq1, msg, xq2, msg)
    assert q1.shape == q2.shape == (*batch, n)
    xv = agents.v_embed(obs)
    assert agents.v_value(xv, msg).shape == (*batch, n)
    xt = agents.v_target_embed(obs)
    assert agents.v_target_value(xt, msg).shape == (*batch, n)
    for kind in KINDS:
        inp = torch.cat((obs, act), -1) if kind in ("q1", "q2") else obs
        out_dim = 2 * ACT_DIM if kind == "policy" else 1
        e = agents.embed(kind, inp)
        assert agents.head(kind, e, msg).shape == (*batch, n, out_dim)


def test_encoder_output_is_relu():
    agents = SACAgents(3, 4)
    obs, _, _ = _inputs((64,), 3, 4)
    assert (agents.actor_embed(obs) >= 0).all()


@pytest.mark.parametrize("batch", BATCHES)
def test_stacked_agents_equal_per_agent_loop_with_same_weights(batch):
    torch.manual_seed(3)
    n, msg_dim = 5, 63
    stacked = SACAgents(n, msg_dim)
    loop = LoopAgents.from_stacked(stacked)
    obs, act, msg = _inputs(batch, n, msg_dim, seed=3)
    sa = torch.cat((obs, act), -1)
    for kind in KINDS:
        inp = sa if kind in ("q1", "q2") else obs
        xs, xl = stacked.embed(kind, inp), loop.embed(kind, inp)
        torch.testing.assert_close(xs, xl)
        torch.testing.assert_close(stacked.head(kind, xs, msg), loop.head(kind, xl, msg))
    x = stacked.actor_embed(obs)
    a_s, lp_s = stacked.act(x, msg, generator=torch.Generator().manual_seed(7))
    a_l, lp_l = loop.act(x, msg, generator=torch.Generator().manual_seed(7))
    torch.testing.assert_close(a_s, a_l)
    torch.testing.assert_close(lp_s, lp_l)
    assert stacked.param_count_per_agent() == loop.param_count_per_agent()


def test_head_rejects_wrong_message():
    agents = SACAgents(3, 10)
    x = agents.actor_embed(torch.randn(3, OBS_DIM))
    with pytest.raises(ValueError):
        agents.act(x, torch.randn(3, 9))
    with pytest.raises(ValueError):
        agents.act(x, None)


def test_zero_message_dim_accepts_none():
    agents = SACAgents(3, 0)
    x = agents.actor_embed(torch.randn(3, OBS_DIM))
    a, logp = agents.act(x, None)
    assert a.shape == (3, ACT_DIM) and logp.shape == (3,)


# ---- the tanh-squashed Gaussian ----------------------------------------------------------


def test_actions_within_bounds_even_when_saturated():
    agents = SACAgents(4, 8)
    obs, _, msg = _inputs((200,), 4, 8)
    a, logp = agents.act(agents.actor_embed(obs), msg)
    assert (a.abs() <= 1).all() and torch.isfinite(logp).all()
    # huge pre-tanh values: the action saturates, the log-density stays finite
    mean = torch.full((3, 4, ACT_DIM), 40.0)
    a, logp = squashed_gaussian(mean, torch.zeros_like(mean))
    assert (a.abs() <= 1).all() and torch.isfinite(logp).all()
    low, high = agents.log_std_bounds
    _, log_std = agents.policy_params(agents.actor_embed(obs), msg * 100)
    assert (log_std >= low).all() and (log_std <= high).all()


def test_log_prob_matches_direct_tanh_gaussian_density():
    n, msg_dim = 4, 21
    agents = SACAgents(n, msg_dim).double()
    obs, _, msg = _inputs((50,), n, msg_dim, seed=11, dtype=torch.float64)
    x = agents.actor_embed(obs)
    a, logp = agents.act(x, msg, generator=torch.Generator().manual_seed(5))
    # redo the sampling by hand with the same noise
    mean, log_std = agents.policy_params(x, msg)
    eps = torch.randn(mean.shape, generator=torch.Generator().manual_seed(5), dtype=mean.dtype)
    pre = mean + log_std.exp() * eps
    torch.testing.assert_close(a, torch.tanh(pre))
    gauss = torch.distributions.Normal(mean, log_std.exp()).log_prob(pre).sum(-1)
    direct = gauss - torch.log(1 - torch.tanh(pre) ** 2).sum(-1)
    torch.testing.assert_close(logp, direct)


def test_squashed_density_integrates_to_one():
    # one action dim: p(a) = N(atanh a; mu, s) / (1 - a^2); integrate over a grid in (-1, 1)
    mean, log_std = torch.tensor([[0.3]], dtype=torch.float64), torch.tensor([[-0.5]]).double()
    grid = torch.linspace(-20, 20, 200_001, dtype=torch.float64)
    std = log_std.exp()
    # density of a = tanh(u) evaluated via u, integrated in u with da = (1 - tanh^2 u) du
    eps = (grid - mean[0, 0]) / std[0, 0]
    logp = -(0.5 * eps**2 + log_std[0, 0] + 0.5 * math.log(2 * math.pi)) - tanh_log_det(grid)
    da = (1 - torch.tanh(grid) ** 2) * (grid[1] - grid[0])
    assert torch.sum(logp.exp() * da).item() == pytest.approx(1.0, abs=1e-6)


def test_tanh_log_det_stable_form():
    u = torch.linspace(-8, 8, 101, dtype=torch.float64)
    torch.testing.assert_close(tanh_log_det(u), torch.log(1 - torch.tanh(u) ** 2))
    big = torch.tensor([50.0, -50.0])
    out = tanh_log_det(big)
    assert torch.isfinite(out).all()
    torch.testing.assert_close(out, 2 * math.log(2) - 2 * big.abs())


def test_deterministic_and_generator_reproducible():
    agents = SACAgents(3, 5)
    obs, _, msg = _inputs((4,), 3, 5)
    x = agents.actor_embed(obs)
    mean, log_std = agents.policy_params(x, msg)
    a, logp = agents.act(x, msg, deterministic=True)
    torch.testing.assert_close(a, torch.tanh(mean))
    expected = torch.distributions.Normal(mean, log_std.exp()).log_prob(mean).sum(-1)
    torch.testing.assert_close(logp, expected - tanh_log_det(mean).sum(-1))
    a1, _ = agents.act(x, msg, generator=torch.Generator().manual_seed(1))
    a2, _ = agents.act(x, msg, generator=torch.Generator().manual_seed(1))
    a3, _ = agents.act(x, msg, generator=torch.Generator().manual_seed(2))
    torch.testing.assert_close(a1, a2)
    assert not torch.equal(a1, a3)


# ---- target network ----------------------------------------------------------------------


def test_v_target_is_frozen_copy():
    agents = SACAgents(3, 6)
    for pt, p in zip(agents.v_target.parameters(), agents.v.parameters(), strict=True):
        assert not pt.requires_grad
        assert torch.equal(pt, p) and pt.data_ptr() != p.data_ptr()
    trained = {id(p) for p in agents.kind_parameters()}
    assert not trained & {id(p) for p in agents.v_target.parameters()}
    assert len(trained) == sum(1 for k in KINDS for _ in agents.network(k).parameters())


def test_polyak_update():
    agents = SACAgents(3, 6)
    with torch.no_grad():
        for p in agents.v.parameters():
            p.add_(torch.randn_like(p))
    before = [p.clone() for p in agents.v_target.parameters()]
    online = [p.clone() for p in agents.v.parameters()]
    agents.polyak_update(0.0)
    for pt, b in zip(agents.v_target.parameters(), before, strict=True):
        assert torch.equal(pt, b)
    agents.polyak_update(0.25)
    for pt, b, o in zip(agents.v_target.parameters(), before, online, strict=True):
        torch.testing.assert_close(pt, 0.75 * b + 0.25 * o)
    ptrs = [p.data_ptr() for p in agents.v_target.parameters()]
    agents.hard_update_target()
    for pt, o in zip(agents.v_target.parameters(), online, strict=True):
        torch.testing.assert_close(pt, o)
    assert ptrs == [p.data_ptr() for p in agents.v_target.parameters()]  # in place
    for p, o in zip(agents.v.parameters(), online, strict=True):
        assert torch.equal(p, o)  # the online net is untouched
    with pytest.raises(ValueError):
        agents.polyak_update(1.5)


# ---- gradients ---------------------------------------------------------------------------


def test_gradients_reach_every_parameter():
    n, msg_dim = 4, 21
    agents = SACAgents(n, msg_dim)
    obs, act, msg = _inputs((16,), n, msg_dim)
    msg = msg.requires_grad_()
    x = agents.actor_embed(obs)
    a, logp = agents.act(x, msg)
    xq1, xq2 = agents.q_embed(obs, a)
    q1, q2 = agents.q_values(xq1, msg, xq2, msg)
    xv = agents.v_embed(obs)
    v = agents.v_value(xv, msg)
    with torch.no_grad():
        vt = agents.v_target_value(agents.v_target_embed(obs), msg)
    # (v - vt - 1): at init v_target == v, so a plain (v - vt)^2 would have zero gradient
    loss = (q1 + q2 + (v - vt - 1) ** 2 + logp).mean()
    loss.backward()
    for kind in KINDS:
        for name, p in agents.network(kind).named_parameters():
            assert p.grad is not None, f"{kind}.{name} got no gradient"
            # every agent's slice of every stacked tensor gets a gradient
            per_agent = p.grad.reshape(n, -1).abs().sum(-1)
            assert (per_agent > 0).all(), f"{kind}.{name}: some agent got a zero gradient"
    assert all(p.grad is None for p in agents.v_target.parameters())
    assert msg.grad is not None and msg.grad.abs().sum() > 0


# ---- sizes -------------------------------------------------------------------------------


def _expected_count(msg_dim, out_policy=2 * ACT_DIM):
    def mlp(sizes):
        return sum(a * b + b for a, b in itertools.pairwise(sizes))

    enc = mlp((OBS_DIM, 63, 63, 63))
    enc_q = mlp((OBS_DIM + ACT_DIM, 63, 63, 63))
    head = mlp((63 + msg_dim, 100, 100, 100, 1))
    return {
        "policy": enc + mlp((63 + msg_dim, 100, 100, 100, out_policy)),
        "q1": enc_q + head,
        "q2": enc_q + head,
        "v": enc + head,
    }


@pytest.mark.parametrize("n,msg_dim", [(4, 189), (4, 63), (4, 21), (16, 63)])
def test_param_count_per_agent(n, msg_dim):
    counts = SACAgents(n, msg_dim).param_count_per_agent()
    expected = _expected_count(msg_dim)
    assert {k: counts[k] for k in KINDS} == expected
    assert counts["total"] == sum(expected.values())


def test_param_count_known_values():
    assert SACAgents(4, 189).param_count_per_agent()["total"] == 216_475
    assert SACAgents(4, 63).param_count_per_agent()["total"] == 166_075
    assert SACAgents(4, 21).param_count_per_agent()["total"] == 149_275
