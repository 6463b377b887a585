"""Attention primitives shared by the helper's message functions.

``normalize`` is the parameter-free normalization that follows every Q/K/V map (DESIGN.md,
"Models"). ``isha_scores`` is Algorithm 1 of the paper (iterative attention score calculation)
written for a whole batch of agents at once: the only Python loop is over the ``n_iter``
iterations, which is inherently sequential (iteration c depends on what c - 1 eliminated).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F

__all__ = ["normalize", "isha_scores", "check_beta", "masked_softmax", "key_mask"]


def normalize(x: torch.Tensor, eps: float = 1e-5) -> torch.Tensor:
    """Layer normalization over the last dimension, without learned scale or shift."""
    return F.layer_norm(x, x.shape[-1:], weight=None, bias=None, eps=eps)


def masked_softmax(logits: torch.Tensor, dim: int) -> torch.Tensor:
    """Softmax over ``dim`` where ``-inf`` entries get weight 0 and a row with no finite entry
    (every key masked: no other agent flying) gives all zeros instead of NaN, with finite
    gradients everywhere."""
    ok = (logits > float("-inf")).any(dim=dim, keepdim=True)
    safe = torch.where(ok, logits, torch.zeros((), dtype=logits.dtype, device=logits.device))
    return torch.softmax(safe, dim=dim) * ok


def key_mask(n_agents: int, flying: torch.Tensor | None, device: torch.device) -> torch.Tensor:
    """``(*B, N, N)`` bool, True where key ``m`` must not be attended by query ``n``: itself,
    and every agent that is not flying (``flying`` ``(*B, N)``; None: all fly). Landed UAVs are
    silent (DESIGN.md, timing model): they send no uplink, so the helper has no key of theirs."""
    eye = torch.eye(n_agents, dtype=torch.bool, device=device)
    if flying is None:
        return eye
    return eye | ~flying.to(torch.bool).unsqueeze(-2)


def check_beta(beta: float) -> float:
    """Return ``beta`` as a float, or raise ValueError unless it is finite and > 0."""
    try:
        value = float(beta)
    except (TypeError, ValueError):
        raise ValueError(f"temperature beta must be a positive number, got {beta!r}") from None
    if not math.isfinite(value) or value <= 0.0:
        raise ValueError(f"temperature beta must be finite and > 0, got {beta!r}")
    return value


def _check_n_iter(n_iter: int, n_agents: int) -> int:
    if isinstance(n_iter, bool) or not isinstance(n_iter, int):
        raise ValueError(f"n_iter must be an int, got {n_iter!r}")
    if n_iter < 1:
        raise ValueError(f"ISHA needs n_iter >= 1 iterations, got n_iter={n_iter}")
    if n_iter > n_agents - 1:
        raise ValueError(
            f"ISHA with n_iter={n_iter} needs at least n_iter + 1 = {n_iter + 1} agents "
            f"(each iteration eliminates one of the N - 1 = {n_agents - 1} other agents), "
            f"got N={n_agents}"
        )
    return n_iter


def isha_scores(
    rho: torch.Tensor, n_iter: int, beta: float, flying: torch.Tensor | None = None
) -> torch.Tensor:
    """Iterative single-head attention scores (Algorithm 1 of the paper).

    Args:
        rho: relevance scores of shape ``(*B, N, N)``; row ``n`` holds ``rho^{n,m}`` for the
            queries of agent ``n`` against the keys of every agent ``m``.
        n_iter: number of iterations ``N_I`` (1 <= n_iter <= N - 1).
        beta: softmax temperature (> 0); the logits are ``rho / beta``.
        flying: optional ``(*B, N)`` bool; agents not flying are eliminated from the start
            (a set with nothing left to attend is all zeros).

    Returns:
        Attention scores of shape ``(*B, N, n_iter, N)``: ``out[..., n, c, :]`` is the score set
        ``alpha_c^n``. The eliminated set starts as ``{n}``; iteration ``c`` is a softmax over
        the agents not yet eliminated (eliminated entries are masked with ``-inf`` and are
        exactly 0), and then the argmax of that iteration is eliminated. Each set sums to 1.
        The result is differentiable in ``rho`` (the argmax only selects the mask).
        Ties in the argmax go to the lowest agent index.
    """
    if rho.dim() < 2 or rho.shape[-1] != rho.shape[-2]:
        raise ValueError(f"rho must have shape (*B, N, N), got {tuple(rho.shape)}")
    n_agents = rho.shape[-1]
    _check_n_iter(n_iter, n_agents)
    beta = check_beta(beta)

    # Masked logits: self (and every agent not flying) is eliminated before the first iteration.
    logits = (rho / beta).masked_fill(key_mask(n_agents, flying, rho.device), float("-inf"))
    sets = []
    for c in range(n_iter):
        sets.append(torch.softmax(logits, dim=-1) if flying is None
                    else masked_softmax(logits, dim=-1))
        if c + 1 < n_iter:
            # argmax of alpha_c == argmax of its (masked) logits; softmax is monotone, and
            # taking it on the logits avoids ties created by rounding in exp.
            top = logits.detach().argmax(dim=-1, keepdim=True)
            logits = logits.scatter(-1, top, float("-inf"))
    return torch.stack(sets, dim=-2)
