"""Stacked per-agent linear layers: all N agents' weights of one layer in one ``(N, in, out)``
tensor, so one ``torch.baddbmm`` evaluates the layer for every agent and batch element (or, with
``shared=True``, one weight set serves every agent as a single large matmul).

Tensors are laid out ``(*batch, N, features)``; inside a stack the agent-major layout
``(N, M, features)`` avoids a transpose per layer.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable, Sequence

import torch
from torch import Tensor, nn

# --------------------------------------------------------------------------------------------
# Stacked layers
# --------------------------------------------------------------------------------------------


def stacked_affine(h: Tensor, weight: Tensor, bias: Tensor | None) -> Tensor:
    """``h @ weight + bias`` in the agent-major layout: ``h`` ``(R, M, in)`` with ``R`` a
    multiple of the ``k`` weight sets ``(k, in, out)``; each weight set serves ``R / k``
    consecutive rows (one per agent: per-agent weights; N: one set shared by N agents, then a
    single large product of ``N*M`` rows, which runs far closer to the machine's matmul peak)."""
    k = weight.shape[0]
    if h.shape[0] == k:
        return torch.bmm(h, weight) if bias is None else torch.baddbmm(bias, h, weight)
    rows, m = h.shape[0], h.shape[1]
    flat = h.reshape(k, (rows // k) * m, h.shape[2])
    out = torch.bmm(flat, weight) if bias is None else torch.baddbmm(bias, flat, weight)
    return out.view(rows, m, weight.shape[2])


class StackedLinear(nn.Module):
    """N independent linear layers evaluated with one ``baddbmm``.

    ``weight`` has shape ``(N, in, out)`` and ``bias`` ``(N, 1, out)``; agent k computes
    ``x @ weight[k] + bias[k]``, i.e. ``weight[k].T`` is the weight of an equivalent
    ``nn.Linear(in, out)``. Each agent is initialised like ``nn.Linear`` (kaiming-uniform with
    ``a = sqrt(5)`` on the weight, uniform(±1/sqrt(in)) on the bias). ``shared``: one set
    ``(1, in, out)`` for every agent (parameter sharing; the layer then takes any N).
    """

    def __init__(self, n_agents: int, in_features: int, out_features: int, bias: bool = True,
                 shared: bool = False):
        super().__init__()
        if n_agents < 1 or in_features < 1 or out_features < 1:
            raise ValueError(
                f"StackedLinear needs positive sizes, got n_agents={n_agents}, "
                f"in_features={in_features}, out_features={out_features}"
            )
        self.n_agents = n_agents
        self.shared = bool(shared)
        self.in_features = in_features
        self.out_features = out_features
        sets = 1 if self.shared else n_agents
        self.weight = nn.Parameter(torch.empty(sets, in_features, out_features))
        if bias:
            self.bias = nn.Parameter(torch.empty(sets, 1, out_features))
        else:
            self.register_parameter("bias", None)
        self.reset_parameters()

    def reset_parameters(self) -> None:
        bound = 1.0 / math.sqrt(self.in_features)
        with torch.no_grad():
            for k in range(self.weight.shape[0]):  # init only; forward has no loop
                # weight[k].T is an (out, in) view, so fan_in is computed as for nn.Linear.
                nn.init.kaiming_uniform_(self.weight[k].T, a=math.sqrt(5))
            if self.bias is not None:
                nn.init.uniform_(self.bias, -bound, bound)

    def forward_agent_major(self, h: Tensor) -> Tensor:
        """``(N, M, in) -> (N, M, out)``: the layout the stacked matmul works in."""
        return stacked_affine(h, self.weight, self.bias)

    def forward(self, x: Tensor) -> Tensor:
        """``(*B, N, in) -> (*B, N, out)``."""
        n = x.shape[-2] if self.shared and x.dim() >= 2 else self.n_agents
        return _agent_major_apply(self.forward_agent_major, x, n, self.in_features)

    def extra_repr(self) -> str:
        return (
            f"n_agents={self.n_agents}, in_features={self.in_features}, "
            f"out_features={self.out_features}, bias={self.bias is not None}, "
            f"shared={self.shared}"
        )


def _agent_major_apply(
    fn: Callable[[Tensor], Tensor], x: Tensor, n_agents: int, in_features: int
) -> Tensor:
    """Flatten the batch dims, move the agent axis first, apply ``fn``, and undo the layout."""
    if x.dim() < 2 or x.shape[-2] != n_agents or x.shape[-1] != in_features:
        raise ValueError(
            f"expected input of shape (*batch, {n_agents}, {in_features}), got {tuple(x.shape)}"
        )
    batch = x.shape[:-2]
    h = fn(x.reshape(-1, n_agents, in_features).transpose(0, 1))  # (N, M, out)
    return h.transpose(0, 1).reshape(*batch, n_agents, h.shape[-1])


def _make_activation(activation: type[nn.Module] | Callable[[], nn.Module]) -> nn.Module:
    return activation()


class StackedMLP(nn.Module):
    """A stack of :class:`StackedLinear` layers with activations, N agents at once.

    ``sizes = (in, h1, ..., out)``. ``activation`` (a module class or zero-argument factory) goes
    between layers; ``final_activation`` (same, or None) after the last layer.
    """

    def __init__(
        self,
        n_agents: int,
        sizes: Sequence[int],
        activation: type[nn.Module] | Callable[[], nn.Module] = nn.ReLU,
        final_activation: type[nn.Module] | Callable[[], nn.Module] | None = None,
        shared: bool = False,
    ):
        super().__init__()
        self.shared = bool(shared)
        sizes = tuple(int(s) for s in sizes)
        if len(sizes) < 2:
            raise ValueError(f"StackedMLP needs at least (in, out) sizes, got {sizes}")
        self.n_agents = n_agents
        self.sizes = sizes
        layers: list[nn.Module] = []
        for i, (fan_in, fan_out) in enumerate(itertools.pairwise(sizes)):
            layers.append(StackedLinear(n_agents, fan_in, fan_out, shared=shared))
            last = i == len(sizes) - 2
            if not last:
                layers.append(_make_activation(activation))
            elif final_activation is not None:
                layers.append(_make_activation(final_activation))
        self.layers = nn.ModuleList(layers)

    @property
    def in_features(self) -> int:
        return self.sizes[0]

    @property
    def out_features(self) -> int:
        return self.sizes[-1]

    def forward_agent_major(self, h: Tensor) -> Tensor:
        """``(N, M, in) -> (N, M, out)``."""
        for layer in self.layers:
            if isinstance(layer, StackedLinear):
                h = layer.forward_agent_major(h)
            else:
                h = layer(h)
        return h

    def forward(self, x: Tensor) -> Tensor:
        """``(*B, N, in) -> (*B, N, out)``; one layout change for the whole stack."""
        n = x.shape[-2] if self.shared and x.dim() >= 2 else self.n_agents
        return _agent_major_apply(self.forward_agent_major, x, n, self.in_features)
