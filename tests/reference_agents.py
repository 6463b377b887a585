"""REFERENCE ONLY (equivalence tests and benchmarks): the four SAC networks of every agent as a
Python list of per-agent ``nn.Sequential`` MLPs evaluated in a loop over agents. The package
uses the stacked :class:`agents.networks.SACAgents`; this loop is what it must agree with.
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence

import torch
from torch import Tensor, nn

from agents.networks import KINDS, SACAgents, bound_log_std, squashed_gaussian
from agents.spaces import ACT_DIM, EMBED_DIM, OBS_DIM
from agents.stacked import StackedLinear


def _mlp(sizes: Sequence[int], final_activation: bool) -> nn.Sequential:
    layers: list[nn.Module] = []
    for i, (fan_in, fan_out) in enumerate(itertools.pairwise(sizes)):
        layers.append(nn.Linear(fan_in, fan_out))
        if i < len(sizes) - 2 or final_activation:
            layers.append(nn.ReLU())
    return nn.Sequential(*layers)


class LoopAgents(nn.Module):
    """REFERENCE ONLY (benchmarks and equivalence tests): the same four networks as
    :class:`SACAgents`, but as a Python list of per-agent ``nn.Sequential`` MLPs evaluated in a
    loop over agents. Do not use it in the simulator or the learner; use :class:`SACAgents`.

    ``nets[kind][n]`` is a ``ModuleDict`` with ``encoder`` and ``head`` for agent n. No target
    network and no log-std bounding beyond what :meth:`act` shares with :class:`SACAgents`.
    """

    def __init__(
        self,
        n_agents: int,
        msg_dim: int,
        obs_dim: int = OBS_DIM,
        act_dim: int = ACT_DIM,
        embed_dim: int = EMBED_DIM,
        hidden: int = 100,
        log_std_bounds: tuple[float, float] = (-5.0, 2.0),
    ):
        super().__init__()
        self.n_agents = n_agents
        self.msg_dim = msg_dim
        self.log_std_bounds = (float(log_std_bounds[0]), float(log_std_bounds[1]))
        spec = {
            "policy": (obs_dim, 2 * act_dim),
            "q1": (obs_dim + act_dim, 1),
            "q2": (obs_dim + act_dim, 1),
            "v": (obs_dim, 1),
        }
        self.nets = nn.ModuleDict()
        for kind, (in_dim, out_dim) in spec.items():
            self.nets[kind] = nn.ModuleList(
                nn.ModuleDict(
                    {
                        "encoder": _mlp((in_dim, embed_dim, embed_dim, embed_dim), True),
                        "head": _mlp((embed_dim + msg_dim, hidden, hidden, hidden, out_dim), False),
                    }
                )
                for _ in range(n_agents)
            )

    @classmethod
    def from_stacked(cls, stacked: SACAgents) -> LoopAgents:
        """A loop copy holding exactly the weights of ``stacked`` (for equivalence checks)."""
        loop = cls(
            stacked.n_agents,
            stacked.msg_dim,
            stacked.obs_dim,
            stacked.act_dim,
            stacked.embed_dim,
            stacked.hidden,
            stacked.log_std_bounds,
        )
        with torch.no_grad():
            for kind in KINDS:
                net = stacked.network(kind)
                for part in ("encoder", "head"):
                    mlp = getattr(net, part)
                    st_layers = [m for m in mlp.layers if isinstance(m, StackedLinear)]
                    for n in range(stacked.n_agents):
                        lin = [m for m in loop.nets[kind][n][part] if isinstance(m, nn.Linear)]
                        for src, dst in zip(st_layers, lin, strict=True):
                            dst.weight.copy_(src.weight[n].T)
                            dst.bias.copy_(src.bias[n, 0])
        return loop

    def embed(self, kind: str, inp: Tensor) -> Tensor:
        return torch.stack(
            [self.nets[kind][n]["encoder"](inp[..., n, :]) for n in range(self.n_agents)], dim=-2
        )

    def head(self, kind: str, x: Tensor, m: Tensor | None) -> Tensor:
        h = x if m is None else torch.cat((x, m), dim=-1)
        return torch.stack(
            [self.nets[kind][n]["head"](h[..., n, :]) for n in range(self.n_agents)], dim=-2
        )

    def actor_embed(self, obs: Tensor) -> Tensor:
        return self.embed("policy", obs)

    def act(
        self,
        x: Tensor,
        m: Tensor | None,
        deterministic: bool = False,
        generator: torch.Generator | None = None,
    ) -> tuple[Tensor, Tensor]:
        mean, raw = self.head("policy", x, m).chunk(2, dim=-1)
        log_std = bound_log_std(raw, *self.log_std_bounds)
        return squashed_gaussian(mean, log_std, deterministic, generator)

    def param_count_per_agent(self) -> dict[str, int]:
        counts = {
            kind: sum(p.numel() for p in self.nets[kind].parameters()) // self.n_agents
            for kind in KINDS
        }
        counts["total"] = sum(counts[k] for k in KINDS)
        return counts
