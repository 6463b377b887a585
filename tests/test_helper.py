"""Tests for the helper's message functions (helper/attention.py, helper/messages.py)."""

from __future__ import annotations

import math

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from helper import (
    ISHA,
    MHA,
    HelperBank,
    Vanilla,
    build_message_fn,
    isha_scores,
    message_dim,
)
from helper.attention import normalize

D = 63
NS = (2, 4, 7)
BATCHES = ((), (3,), (2, 5))
METHODS = ("vanilla", "mha1", "mha3", "isha1", "isha3", "isha6")


def _valid(name: str, n: int) -> bool:
    return not (name.startswith("isha") and int(name[4:]) > n - 1)


CASES = [(name, n) for name in METHODS for n in NS if _valid(name, n)]


# ----------------------------------------------------------------------------- references
# Loop-over-agents reimplementations of the paper's formulas, written independently of the
# vectorised code; they read the modules' weights through the documented layout
# (w_qkv[:, j, (h,) :] = Q/K/V map (in, out) for j = 0/1/2).


def _ref_norm(z: torch.Tensor) -> torch.Tensor:
    mean = z.mean()
    var = ((z - mean) ** 2).mean()
    return (z - mean) / torch.sqrt(var + 1e-5)


def _ref_isha_sets(rho_row: torch.Tensor, n: int, n_iter: int, beta: float) -> list:
    """Algorithm 1 for one agent n, plain Python; returns (alphas, eliminated order)."""
    z = [float(v) for v in (rho_row.detach() / beta)]
    eliminated = [n]
    alphas = []
    for _ in range(n_iter):
        keep = [m for m in range(len(z)) if m not in eliminated]
        zmax = max(z[m] for m in keep)
        w = {m: math.exp(z[m] - zmax) for m in keep}
        total = sum(w.values())
        alphas.append([w[m] / total if m in w else 0.0 for m in range(len(z))])
        best = keep[0]
        for m in keep:  # first index wins ties, like torch.argmax
            if z[m] > z[best]:
                best = m
        eliminated.append(best)
    return alphas, eliminated[1:]


@torch.no_grad()
def _ref_mha(mod: MHA, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    n_agents, h = x.shape[0], mod.n_heads
    ys = torch.zeros(h, n_agents, D, dtype=x.dtype)
    scores = torch.zeros(n_agents, h, n_agents, dtype=x.dtype)
    for c in range(h):
        wq, wk, wv = (mod.w_qkv[:, j, c, :] for j in range(3))
        q = [_ref_norm(x[n] @ wq) for n in range(n_agents)]
        k = [_ref_norm(x[n] @ wk) for n in range(n_agents)]
        v = [_ref_norm(x[n] @ wv) for n in range(n_agents)]
        for n in range(n_agents):
            others = [m for m in range(n_agents) if m != n]
            e = torch.stack([torch.exp(torch.dot(q[n], k[m]) / mod.beta) for m in others])
            a = e / e.sum()
            for i, m in enumerate(others):
                scores[n, c, m] = a[i]
                ys[c, n] += a[i] * v[m]
    if mod.combine == "mean":
        out = ys.mean(0) @ mod.w_out
    else:
        out = torch.cat([ys[c] for c in range(h)], dim=1) @ mod.w_out
    return out, scores


@torch.no_grad()
def _ref_isha(mod: ISHA, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    n_agents, k_it = x.shape[0], mod.n_iter
    act = torch.tanh if mod.activation == "tanh" else torch.relu
    wq, wk, wv = (mod.w_qkv[:, j, :] for j in range(3))
    q = [_ref_norm(x[n] @ wq) for n in range(n_agents)]
    k = [_ref_norm(x[n] @ wk) for n in range(n_agents)]
    v = [_ref_norm(x[n] @ wv) for n in range(n_agents)]
    msgs, scores = [], torch.zeros(n_agents, k_it, n_agents, dtype=x.dtype)
    for n in range(n_agents):
        rho = torch.stack([torch.dot(q[n], k[m]) for m in range(n_agents)])
        alphas, _ = _ref_isha_sets(rho, n, k_it, mod.beta)
        parts = []
        for c, a in enumerate(alphas):
            scores[n, c] = torch.tensor(a, dtype=x.dtype)
            y = sum(a[m] * v[m] for m in range(n_agents))
            parts.append(act(y @ mod.w_out[c]))
        msgs.append(torch.cat(parts))
    return torch.stack(msgs), scores


# ----------------------------------------------------------------------------- shapes


@pytest.mark.parametrize("batch", BATCHES, ids=str)
@pytest.mark.parametrize("name,n", CASES)
def test_output_shapes(name, n, batch):
    torch.manual_seed(0)
    fn = build_message_fn(name, n)
    x = torch.randn(*batch, n, D)
    m, scores = fn(x)
    assert fn.message_dim == message_dim(name, n)
    assert m.shape == (*batch, n, fn.message_dim)
    assert torch.isfinite(m).all()
    if name == "vanilla":
        assert scores is None
    else:
        heads = int(name.removeprefix("mha").removeprefix("isha"))
        assert scores.shape == (*batch, n, heads, n)
        assert torch.isfinite(scores).all()


@pytest.mark.parametrize("batch", ((), (2, 3)), ids=str)
@pytest.mark.parametrize("name", ("mha3", "isha3"))
def test_batched_equals_unbatched(name, batch):
    torch.manual_seed(1)
    fn = build_message_fn(name, 5).double()
    x = torch.randn(*batch, 5, D, dtype=torch.float64)
    m, s = fn(x)
    flat_x = x.reshape(-1, 5, D)
    flat_m = m.reshape(-1, 5, fn.message_dim)
    flat_s = s.reshape(-1, *s.shape[-3:])
    for i in range(flat_x.shape[0]):
        mi, si = fn(flat_x[i])
        torch.testing.assert_close(mi, flat_m[i])
        torch.testing.assert_close(si, flat_s[i])


def test_message_sizes_match_paper_table1_bits():
    # Table 1, all-DL bits per round at N = 4 (float32): vanilla 2.42e4, mha3 8.06e3,
    # isha3 8.06e3, isha1 2.69e3; UL is 63 floats per agent (8.06e3 in all).
    bits = {name: 4 * 32 * message_dim(name, 4) for name in ("vanilla", "mha3", "isha3", "isha1")}
    assert bits == {"vanilla": 24192, "mha3": 8064, "isha3": 8064, "isha1": 2688}


@pytest.mark.parametrize("n", (2, 3, 9, 64))
def test_message_dim_matches_built_module(n):
    names = ["vanilla", "mha2", "mha5", "isha1"] + [f"isha{k}" for k in (2, 5) if k <= n - 1]
    for name in names:
        assert message_dim(name, n) == build_message_fn(name, n).message_dim
    assert message_dim("isha1", n, sub_dim=7) == 7
    assert message_dim("vanilla", n, embed_dim=10) == (n - 1) * 10


# ----------------------------------------------------------------------------- semantics


@pytest.mark.parametrize("batch", ((), (3,)), ids=str)
@pytest.mark.parametrize("n", NS)
def test_vanilla_concatenates_others_in_ascending_order(n, batch):
    torch.manual_seed(2)
    fn = Vanilla(n)
    x = torch.randn(*batch, n, D)
    m, _ = fn(x)
    blocks = m.reshape(*batch, n, n - 1, D)
    for i in range(n):
        others = [j for j in range(n) if j != i]
        torch.testing.assert_close(blocks[..., i, :, :], x[..., others, :], rtol=0, atol=0)
    assert list(fn.parameters()) == []


@pytest.mark.parametrize(
    "combine,n,heads", [("mean", 4, 3), ("concat", 4, 3), ("mean", 2, 1), ("concat", 7, 2)]
)
def test_mha_matches_loop_reference(combine, n, heads):
    torch.manual_seed(3)
    fn = MHA(heads, combine=combine).double()
    x = torch.randn(n, D, dtype=torch.float64)
    m, scores = fn(x)
    m_ref, s_ref = _ref_mha(fn, x)
    torch.testing.assert_close(m, m_ref)
    torch.testing.assert_close(scores, s_ref)


@pytest.mark.parametrize(
    "k,n,activation",
    [(1, 2, "tanh"), (1, 4, "tanh"), (3, 4, "tanh"), (3, 7, "relu"), (6, 7, "tanh")],
)
def test_isha_matches_loop_reference(k, n, activation):
    torch.manual_seed(4)
    fn = ISHA(k, activation=activation).double()
    x = torch.randn(n, D, dtype=torch.float64)
    m, scores = fn(x)
    m_ref, s_ref = _ref_isha(fn, x)
    torch.testing.assert_close(m, m_ref)
    torch.testing.assert_close(scores, s_ref)


def test_normalize_has_zero_mean_unit_variance_and_no_parameters():
    z = torch.randn(5, 7, D) * 3 + 2
    y = normalize(z)
    torch.testing.assert_close(y.mean(-1), torch.zeros(5, 7), atol=1e-5, rtol=0)
    torch.testing.assert_close(y.var(-1, unbiased=False), torch.ones(5, 7), atol=1e-3, rtol=0)


def test_beta_changes_sharpness():
    rho = torch.tensor([[0.0, 1.0, 2.0], [3.0, 0.0, 1.0], [0.0, 0.0, 0.0]])
    sharp = isha_scores(rho, 1, 0.1)[:, 0]
    soft = isha_scores(rho, 1, 10.0)[:, 0]
    # agent 0: exp(2/b) / (exp(1/b) + exp(2/b)) = 1 / (1 + exp(-1/b))
    assert sharp[0, 2].item() == pytest.approx(1 / (1 + math.exp(-10)))
    assert soft[0, 2].item() == pytest.approx(1 / (1 + math.exp(-0.1)))
    assert soft[2, 1].item() == pytest.approx(0.5)


# ----------------------------------------------------------------------------- equivariance


def _perm_inputs(n: int, seed: int):
    g = torch.Generator().manual_seed(seed)
    perm = torch.randperm(n, generator=g)
    x = torch.randn(2, n, D, generator=g, dtype=torch.float64)
    return perm, x


@pytest.mark.parametrize(
    "name,options",
    [
        ("mha3", {}),
        ("mha2", {"combine": "concat"}),
        ("isha3", {}),
        ("isha6", {}),
        ("isha2", {"activation": "relu"}),
    ],
    ids=str,
)
def test_permutation_equivariance(name, options):
    n = 7
    torch.manual_seed(5)
    fn = build_message_fn(name, n, **options).double()
    perm, x = _perm_inputs(n, 6)
    m, s = fn(x)
    m_p, s_p = fn(x[:, perm])
    torch.testing.assert_close(m_p, m[:, perm])
    # agent i in the permuted order is agent perm[i]; its score over permuted agent j is its
    # score over agent perm[j].
    torch.testing.assert_close(s_p, s[:, perm][..., perm])


@pytest.mark.parametrize("n", (2, 4, 7))
def test_vanilla_permutation_multiset(n):
    fn = Vanilla(n).double()
    perm, x = _perm_inputs(n, 7)
    blocks = fn(x)[0].reshape(2, n, n - 1, D)
    blocks_p = fn(x[:, perm])[0].reshape(2, n, n - 1, D)

    def as_sorted(b):  # sort the N - 1 blocks of each agent by their first coordinate
        order = b[..., 0].argsort(dim=-1)
        return torch.take_along_dim(b, order.unsqueeze(-1), dim=-2)

    torch.testing.assert_close(as_sorted(blocks_p), as_sorted(blocks[:, perm]), rtol=0, atol=0)


# ----------------------------------------------------------------------------- isha_scores


def _distinct_rho(batch, n, seed):
    g = torch.Generator().manual_seed(seed)
    rho = torch.stack([torch.randperm(n * n, generator=g) for _ in range(math.prod(batch))])
    rho = rho.reshape(*batch, n, n).double() / n
    return rho


@pytest.mark.parametrize("n,n_iter", [(2, 1), (4, 3), (6, 5), (6, 2)])
def test_isha_elimination_follows_descending_relevance(n, n_iter):
    batch = (2, 3)
    rho = _distinct_rho(batch, n, 8)
    rho[0, :, 0, 0] = 1e3  # self relevance is the largest: it must still be excluded
    alpha = isha_scores(rho, n_iter, beta=0.7)
    eye = torch.eye(n, dtype=torch.bool)
    # expected elimination order: others sorted by descending relevance
    order = rho.masked_fill(eye, float("-inf")).argsort(dim=-1, descending=True)
    assert torch.equal(alpha.argmax(dim=-1), order[..., :n_iter])
    eliminated = torch.zeros(*batch, n, n, dtype=torch.bool) | eye
    for c in range(n_iter):
        a = alpha[..., c, :]
        assert torch.all(a[eliminated] == 0.0)  # self and eliminated: exactly zero
        assert torch.all(a[~eliminated] > 0.0)
        torch.testing.assert_close(a.sum(-1), torch.ones(*batch, n, dtype=rho.dtype))
        eliminated.scatter_(-1, a.argmax(-1, keepdim=True), True)


def test_isha_all_iterations_attend_each_other_agent_once():
    n = 5
    rho = _distinct_rho((), n, 9) * 50  # very sharp: each set is nearly one-hot
    alpha = isha_scores(rho, n - 1, beta=1.0)
    top = alpha.argmax(-1)  # (N, N - 1)
    for i in range(n):
        assert sorted(top[i].tolist()) == [j for j in range(n) if j != i]


@pytest.mark.parametrize("dtype", (torch.float32, torch.float64), ids=str)
def test_isha_masking_holds_for_huge_relevance(dtype):
    # masking must not depend on how large the masked logits are (no "minus a big number")
    rho = torch.tensor([[1e30, 1.0, 0.0], [2.0, 1e30, 0.0], [3e30, 1e30, -1e30]], dtype=dtype)
    alpha = isha_scores(rho, 2, beta=1.0)
    expected_first = torch.tensor(
        [
            [0.0, 1 / (1 + math.exp(-1)), 1 / (1 + math.e)],
            [1 / (1 + math.exp(-2)), 0.0, 0.0],
            [1.0, 0.0, 0.0],
        ],
        dtype=dtype,
    )
    expected_first[1, 2] = 1 - expected_first[1, 0]
    torch.testing.assert_close(alpha[:, 0], expected_first)
    # second iteration: agent 0 eliminated 1 -> all on 2; agent 1 eliminated 0 -> all on 2;
    # agent 2 eliminated 0 -> all on 1
    expected_second = torch.tensor([[0.0, 0.0, 1.0], [0.0, 0.0, 1.0], [0.0, 1.0, 0.0]], dtype=dtype)
    torch.testing.assert_close(alpha[:, 1], expected_second, rtol=0, atol=0)


def test_isha_scores_float32_masks_exactly():
    rho = torch.randn(3, 6, 6) * 20
    alpha = isha_scores(rho, 4, beta=0.5)
    assert alpha.dtype == torch.float32
    diag = alpha.diagonal(dim1=-3, dim2=-1)  # (3, K, N): alpha[b, n, c, n]
    assert torch.all(diag == 0.0)
    torch.testing.assert_close(alpha.sum(-1), torch.ones(3, 6, 4))


@pytest.mark.parametrize("n_iter", (1, 2, 3))
def test_isha_scores_gradcheck(n_iter):
    rho = _distinct_rho((2,), 4, 10) + 0.01 * torch.randn(2, 4, 4, dtype=torch.float64)
    rho.requires_grad_(True)
    assert torch.autograd.gradcheck(lambda r: isha_scores(r, n_iter, 0.8), (rho,))


def test_isha_scores_gradient_is_zero_on_masked_entries():
    rho = _distinct_rho((), 4, 11).requires_grad_(True)
    alpha = isha_scores(rho, 1, 1.0)
    (alpha * torch.randn_like(alpha)).sum().backward()
    assert torch.all(rho.grad.diagonal() == 0.0)
    assert torch.all(rho.grad[~torch.eye(4, dtype=torch.bool)] != 0.0)


@settings(max_examples=150, deadline=None)
@given(data=st.data())
def test_isha_scores_property(data):
    n = data.draw(st.integers(2, 6), label="N")
    n_iter = data.draw(st.integers(1, n - 1), label="n_iter")
    dtype = data.draw(st.sampled_from([torch.float32, torch.float64]), label="dtype")
    beta = data.draw(st.floats(0.05, 20.0), label="beta")
    vals = data.draw(
        st.lists(
            st.floats(-30.0, 30.0, allow_nan=False, allow_infinity=False, width=32),
            min_size=n * n,
            max_size=n * n,
        ),
        label="rho",
    )
    rho = torch.tensor(vals, dtype=dtype).reshape(n, n)
    alpha = isha_scores(rho, n_iter, beta)
    assert alpha.shape == (n, n_iter, n)
    assert torch.all(alpha >= 0)
    tol = 1e-5 if dtype == torch.float32 else 1e-12
    torch.testing.assert_close(alpha.sum(-1), torch.ones(n, n_iter, dtype=dtype), rtol=0, atol=tol)
    for i in range(n):
        ref, order = _ref_isha_sets(rho[i], i, n_iter, beta)
        torch.testing.assert_close(alpha[i], torch.tensor(ref, dtype=dtype), rtol=tol, atol=tol)
        assert alpha[i, :, i].eq(0).all()  # self never attended
        for c in range(1, n_iter):  # everything eliminated before c is exactly zero in set c
            assert alpha[i, c, order[:c]].eq(0).all()


# ----------------------------------------------------------------------------- gradients


@pytest.mark.parametrize(
    "name,options",
    [
        ("mha3", {}),
        ("mha3", {"combine": "concat"}),
        ("isha3", {}),
        ("isha1", {}),
        ("isha3", {"activation": "relu"}),
    ],
    ids=str,
)
def test_gradients_reach_every_parameter(name, options):
    torch.manual_seed(12)
    bank = HelperBank(name, 5, **options)
    x = torch.randn(3, 5, D)
    loss = 0.0
    for kind in ("policy", "q1", "q2", "v"):
        m, _ = bank(kind, x)
        loss = loss + (m * torch.randn_like(m)).sum()
    loss.backward()
    params = dict(bank.named_parameters())
    assert len(params) == 8
    for pname, p in params.items():
        assert p.grad is not None, pname
        assert p.grad.abs().sum() > 0, pname


def test_vanilla_passes_gradient_to_embeddings():
    x = torch.randn(4, D, requires_grad=True)
    m, _ = Vanilla(4)(x)
    m.sum().backward()
    # each embedding appears in the messages of the N - 1 = 3 other agents
    torch.testing.assert_close(x.grad, torch.full((4, D), 3.0))


# ----------------------------------------------------------------------------- bank and counts


@pytest.mark.parametrize(
    "name,expected",
    [
        ("vanilla", 0),
        ("mha3", 4 * (3 * 3 * 63 * 63 + 63 * 63)),
        ("isha3", 4 * (3 * 63 * 63 + 3 * 63 * 21)),
        ("isha1", 4 * (3 * 63 * 63 + 63 * 21)),
    ],
)
def test_param_counts_match_table1(name, expected):
    bank = HelperBank(name, 4)
    assert bank.param_count() == expected
    assert expected in (0, 158760, 63504, 52920)
    assert bank.param_count() == sum(p.numel() for p in bank.parameters())


def test_mha_concat_param_count():
    assert HelperBank("mha3", 4, combine="concat").param_count() == 4 * (
        3 * 3 * 63 * 63 + 3 * 63 * 63
    )


def test_bank_has_four_independent_modules():
    bank = HelperBank("isha3", 4)
    assert set(bank.fns.keys()) == {"policy", "q1", "q2", "v"}
    assert bank.message_dim == 63 and bank.name == "isha3"
    x = torch.randn(4, D)
    outs = [bank(kind, x)[0] for kind in ("policy", "q1", "q2", "v")]
    for i in range(4):
        for j in range(i + 1, 4):
            assert not torch.allclose(outs[i], outs[j])
    with pytest.raises(KeyError, match="'pi'"):
        bank("pi", x)


def test_names_are_case_insensitive():
    assert build_message_fn("ISHA3", 4).name == "isha3"
    assert build_message_fn("Mha12", 4).name == "mha12"
    assert build_message_fn(" Vanilla ", 4).name == "vanilla"
    assert message_dim("IsHa2", 4) == 42


def test_options_are_passed_through():
    fn = build_message_fn("isha2", 4, sub_dim=5, beta=2.0, activation="relu")
    assert fn.message_dim == 10 and fn.beta == 2.0 and fn.activation == "relu"
    assert fn(torch.randn(4, D))[0].min() >= 0  # relu
    assert build_message_fn("mha2", 4).beta == pytest.approx(math.sqrt(63))
    assert build_message_fn("mha2", 4, combine="concat").w_out.shape == (2 * 63, 63)


# ----------------------------------------------------------------------------- errors


@pytest.mark.parametrize("bad", ["foo", "mha", "isha", "mha0", "isha0", "isha-1", "", "isha03"])
def test_unknown_names_raise(bad):
    with pytest.raises(ValueError, match=r"unknown message function") as info:
        build_message_fn(bad, 4)
    assert repr(bad) in str(info.value)
    assert "vanilla" in str(info.value) and "ishaK" in str(info.value)
    with pytest.raises(ValueError, match=r"unknown message function"):
        message_dim(bad, 4)


@pytest.mark.parametrize("k,n", [(4, 4), (2, 2), (8, 7)])
def test_isha_with_too_many_iterations_raises(k, n):
    with pytest.raises(ValueError, match=rf"isha{k}.*N - 1"):
        build_message_fn(f"isha{k}", n)
    with pytest.raises(ValueError, match=rf"isha{k}"):
        message_dim(f"isha{k}", n)
    with pytest.raises(ValueError, match="n_iter"):
        ISHA(k)(torch.randn(n, D))


@pytest.mark.parametrize("n_iter", (0, -1, 4, 10))
def test_isha_scores_bad_n_iter(n_iter):
    with pytest.raises(ValueError, match="n_iter"):
        isha_scores(torch.randn(4, 4), n_iter, 1.0)


def test_other_bad_inputs():
    with pytest.raises(ValueError, match="shape"):
        isha_scores(torch.randn(4, 3), 1, 1.0)
    with pytest.raises(ValueError, match="beta"):
        isha_scores(torch.randn(4, 4), 1, 0.0)
    with pytest.raises(ValueError, match="2 agents"):
        build_message_fn("vanilla", 1)
    with pytest.raises(ValueError, match="63"):
        build_message_fn("mha3", 4)(torch.randn(4, 62))
    with pytest.raises(ValueError, match="N=4"):
        Vanilla(4)(torch.randn(5, D))
    with pytest.raises(TypeError, match="sub_dim"):
        build_message_fn("mha3", 4, sub_dim=3)
    with pytest.raises(ValueError, match="combine"):
        MHA(3, combine="sum")
    with pytest.raises(ValueError, match="activation"):
        ISHA(1, activation="gelu")
