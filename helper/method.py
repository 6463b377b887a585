"""The method grammar ``none | vanilla | mhaK | ishaK``, parsed once into a :class:`Method`.

Everything that depends on the method name -- its message size and wire shape for N agents, the
bits it puts on the air per round, its display label -- is a
property of this value, so that no other module parses the name again.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

EMBED_DIM = 63  # x^n, DESIGN.md "Models"
SUB_DIM = 21  # ISHA sub-message size per iteration (paper: 63 x 21 output map)
KINDS = ("none", "vanilla", "mha", "isha")
ACCEPTED = ("'none', 'vanilla', 'mhaK' or 'ishaK' with K a positive integer "
            "(e.g. 'mha3', 'isha1')")

_NAME_RE = re.compile(r"(mha|isha)([1-9][0-9]*)")


@dataclass(frozen=True)
class Method:
    """One communication method: ``kind`` (none, vanilla, mha, isha) and ``k`` (MHA heads or
    ISHA iterations; 0 for none and vanilla)."""

    kind: str
    k: int = 0

    @classmethod
    def parse(cls, name: str | Method) -> Method:
        """'none', 'vanilla', 'mhaK', 'ishaK' (case-insensitive, K >= 1); ValueError otherwise."""
        if isinstance(name, Method):
            return name
        if not isinstance(name, str):
            raise ValueError(f"message function name must be a str ({ACCEPTED}), got {name!r}")
        key = name.strip().lower()
        if key in ("vanilla", "none"):
            return cls(key)
        match = _NAME_RE.fullmatch(key)
        if match is None:
            raise ValueError(f"unknown message function {name!r}: expected {ACCEPTED}")
        return cls(match.group(1), int(match.group(2)))

    @classmethod
    def is_name(cls, text: str) -> bool:
        """Whether ``text`` is a method name spelled canonically (what scenario files accept)."""
        try:
            return cls.parse(text).name == text
        except ValueError:
            return False

    @property
    def name(self) -> str:
        """The canonical spelling: 'none', 'vanilla', 'mha3', 'isha1'."""
        return f"{self.kind}{self.k}" if self.k else self.kind

    def __str__(self) -> str:
        return self.name

    @property
    def label(self) -> str:
        """Plain-text name as the paper writes it: Vanilla, MHA_3, ISHA_1, none."""
        if self.kind in ("none", "vanilla"):
            return {"none": "none", "vanilla": "Vanilla"}[self.kind]
        return f"{self.kind.upper()}_{self.k}"

    @property
    def tex_label(self) -> str:
        """The label with a TeX subscript, for plots: ISHA$_{1}$."""
        if self.kind in ("none", "vanilla"):
            return self.label
        return f"{self.kind.upper()}$_{{{self.k}}}$"

    @property
    def has_radio(self) -> bool:
        """``none`` has no helper and no radio: no uplink, no downlink."""
        return self.kind != "none"

    @property
    def has_scores(self) -> bool:
        """Whether the helper computes attention scores (MHA heads, ISHA iterations)."""
        return self.kind in ("mha", "isha")

    @property
    def score_axis(self) -> str:
        """What one row of the helper's attention scores is: an MHA head or an ISHA iteration."""
        return "head" if self.kind == "mha" else "iteration"

    def agents_problem(self, n_agents: int) -> str | None:
        """Why this method cannot run with ``n_agents`` agents, or None when it can."""
        if self.kind == "none":
            return None
        if n_agents < 2:
            return f"{self.name!r} needs at least 2 agents, got n_agents={n_agents}"
        if self.kind == "isha" and self.k > n_agents - 1:
            return (f"{self.name!r} needs n_iter <= N - 1: ISHA with {self.k} iterations needs "
                    f"at least {self.k + 1} agents, got n_agents={n_agents}")
        return None

    def check_agents(self, n_agents: int) -> None:
        """ValueError when this method cannot run with ``n_agents`` agents."""
        if isinstance(n_agents, bool) or not isinstance(n_agents, int) or n_agents < 1:
            raise ValueError(f"n_agents must be a positive int, got {n_agents!r}")
        problem = self.agents_problem(n_agents)
        if problem is not None:
            raise ValueError(problem)

    def message_dim(self, n_agents: int, embed_dim: int = EMBED_DIM,
                    sub_dim: int = SUB_DIM) -> int:
        """Floats in one agent's downlink message m^n."""
        if self.kind == "none":
            return 0
        if self.kind == "vanilla":
            return (n_agents - 1) * embed_dim
        if self.kind == "mha":
            return embed_dim
        return self.k * sub_dim

    def message_shape(self, n_agents: int, msg_dim: int, embed_dim: int = EMBED_DIM) -> tuple:
        """Wire shape of one m^n: the N - 1 other embeddings for Vanilla, a vector otherwise."""
        if self.kind == "vanilla":
            return (n_agents - 1, embed_dim)
        return (msg_dim,)

    def bits_per_round(self, n_agents: int, float_bits: int, embed_dim: int = EMBED_DIM,
                       sub_dim: int = SUB_DIM) -> tuple[int, int]:
        """(all uplinks, all downlinks) payload bits of one round with every agent flying."""
        if not self.has_radio:
            return 0, 0
        dl = n_agents * self.message_dim(n_agents, embed_dim, sub_dim) * float_bits
        return n_agents * embed_dim * float_bits, dl
