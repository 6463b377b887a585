"""The agent node: the UAV side of one UAV n on the co-simulation transport.

Per control round k the node

1. receives its observation o^n (an ``OBSERVATION`` frame: the round starts),
2. computes the embedding x^n with *its own* actor encoder and publishes the serialized bytes
   on its uplink channel,
3. holds the latest helper message m^n it received (a ``DOWNLINK`` frame); before any message
   it uses a zero message and says so (:attr:`AgentNode.m_is_zero`),
4. acts, u^n = pi(x^n, m^n), as soon as the downlink of round k arrives, or when it is told
   that it will not (a ``DL_END`` frame: then with the m^n it holds), and publishes u^n.

With a message of size 0 (the ``none`` method: no helper, no radio) steps 2-3 do not exist:
the node acts on its own state as soon as it has its observation. ``ablation`` (the scenario's
``message.ablation``) replaces what the head reads, after decoding and before the head:
``perfect`` (m^n itself), ``zero``, ``frozen`` (the first m^n of the episode, held). The
``shuffled`` ablation needs every UAV's message of the round, which only the emulator sees: it
is applied there (the node reads what arrives, as with ``perfect``).

The node knows neither zenoh nor the wire format's module: the caller injects a ``codec``
(an object with ``encode``, ``decode``, ``peek_header``, ``Kind``, ``HELPER`` and
``EMULATOR``, i.e. the module ``cosim.net.wire``) and a ``publish(channel, payload, uav)``
function. Incoming bytes are handed to :meth:`AgentNode.handle` with the channel they arrived
on (``"ctl"`` or ``"dl"``). Every malformed, unexpected or late input is dropped and counted
(:attr:`AgentNode.drops`) and reported once on the ``"drop"`` channel (a small JSON object);
it never raises.

The actor is agent n's slice of the stacked SAC policy network, copied once into small float32
numpy arrays (:class:`ActorWeights`): a node runs one agent's network, not all N, and numpy is
several times faster than torch for 63-wide layers of a single sample.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

__all__ = ["ABLATIONS", "ActorWeights", "AgentNode", "drop_reason"]

ABLATIONS = ("perfect", "zero", "frozen", "shuffled")

Publish = Callable[[str, bytes, "int | None"], None]


def drop_reason(exc: BaseException) -> str:
    """A short reason code for a rejected message (``WireError.reason`` when there is one)."""
    reason = getattr(exc, "reason", None)
    return reason if isinstance(reason, str) and reason else type(exc).__name__


def _layers(mlp, n: int) -> list[tuple[np.ndarray, np.ndarray]]:
    """Agent n's (weight (in, out), bias (out,)) pairs of a StackedMLP, as float32 copies."""
    out = []
    for layer in mlp.layers:
        weight = getattr(layer, "weight", None)
        if weight is None:
            continue  # an activation
        k = n if weight.shape[0] > 1 else 0  # shared parameters: one set for every agent
        w = weight.detach()[k].to("cpu").numpy().astype(np.float32, copy=True)
        b = layer.bias.detach()[k, 0].to("cpu").numpy().astype(np.float32, copy=True)
        out.append((np.ascontiguousarray(w), b))
    return out


@dataclass
class ActorWeights:
    """One agent's actor: policy encoder ``obs -> 63 -> 63 -> 63`` (ReLU after each layer) and
    head ``63 + |m| -> 100 -> 100 -> 100 -> 2 * ACT_DIM`` (ReLU between), as numpy arrays.

    Same function as ``SACAgents.actor_embed`` / ``SACAgents.act`` for agent n (float32)."""

    encoder: list[tuple[np.ndarray, np.ndarray]]
    head: list[tuple[np.ndarray, np.ndarray]]
    log_std_bounds: tuple[float, float]
    msg_dim: int

    @classmethod
    def from_agents(cls, agents, n: int) -> ActorWeights:
        """Copy agent ``n``'s policy network out of a stacked ``SACAgents``."""
        if not 0 <= n < agents.n_agents:
            raise ValueError(f"agent index {n} outside 0..{agents.n_agents - 1}")
        return cls(
            encoder=_layers(agents.policy.encoder, n),
            head=_layers(agents.policy.head, n),
            log_std_bounds=tuple(float(b) for b in agents.log_std_bounds),
            msg_dim=int(agents.msg_dim),
        )

    @property
    def obs_dim(self) -> int:
        return self.encoder[0][0].shape[0]

    @property
    def embed_dim(self) -> int:
        return self.encoder[-1][0].shape[1]

    def embed(self, obs: np.ndarray) -> np.ndarray:
        """x^n ``(embed_dim,)`` from the observation ``(obs_dim,)``."""
        h = np.asarray(obs, dtype=np.float32)
        for w, b in self.encoder:
            h = np.maximum(h @ w + b, 0.0)
        return h

    def policy_params(self, x: np.ndarray, m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Mean and bounded log-std of the pre-tanh Gaussian, each ``(ACT_DIM,)``."""
        h = np.concatenate((np.asarray(x, np.float32), np.asarray(m, np.float32).reshape(-1)))
        last = len(self.head) - 1
        for i, (w, b) in enumerate(self.head):
            h = h @ w + b
            if i < last:
                h = np.maximum(h, 0.0)
        half = h.shape[0] // 2
        mean, raw = h[:half], h[half:]
        low, high = self.log_std_bounds
        return mean, low + 0.5 * (high - low) * (np.tanh(raw) + 1.0)

    def act(self, x: np.ndarray, m: np.ndarray, deterministic: bool = True,
            rng: np.random.Generator | None = None) -> np.ndarray:
        """u^n = tanh(mean) (deterministic) or tanh(mean + std * eps), in ``[-1, 1]^2``."""
        mean, log_std = self.policy_params(x, m)
        if deterministic:
            pre = mean
        else:
            if rng is None:
                raise ValueError("a stochastic action needs a numpy Generator")
            pre = mean + np.exp(log_std) * rng.standard_normal(mean.shape).astype(np.float32)
        return np.tanh(pre).astype(np.float32)


class AgentNode:
    """UAV ``uav`` on the transport (see the module docstring for the protocol).

    ``msg_shape``: the shape of m^n on the wire (``(msg_dim,)``, or ``(N - 1, 63)`` for
    Vanilla). ``dtype``: the wire dtype of x^n (``float32``, ``float16``, ``int8``).
    ``publish(channel, payload, uav)`` is called with ``"ul"`` (x^n), ``"act"`` (u^n) and
    ``"drop"`` (a JSON drop report) -- never from inside a zenoh callback by construction:
    the caller's runner calls :meth:`handle` from its own thread.
    """

    def __init__(
        self,
        uav: int,
        actor: ActorWeights,
        msg_shape: tuple[int, ...],
        *,
        codec,
        publish: Publish,
        dtype: str = "float32",
        deterministic: bool = True,
        seed: int | None = None,
        ablation: str = "perfect",
    ):
        if ablation not in ABLATIONS:
            raise ValueError(f"ablation must be one of {ABLATIONS}, got {ablation!r}")
        self.ablation = ablation
        self.uav = int(uav)
        self.name = f"uav{self.uav}"
        self.actor = actor
        self.msg_shape = tuple(int(s) for s in msg_shape)
        if math.prod(self.msg_shape) != actor.msg_dim:
            raise ValueError(f"message shape {self.msg_shape} does not hold {actor.msg_dim} "
                             "floats")
        self.codec = codec
        self._publish = publish
        self.dtype = dtype
        self.deterministic = bool(deterministic)
        self.rng = np.random.default_rng(seed)
        self.kind = k = codec.Kind
        # the policy's own observation size (4, or 6 with world.observe_position)
        self._control_shapes = {k.OBSERVATION: (actor.obs_dim,), k.DL_END: (0,), k.RESET: (0,),
                                k.SHUTDOWN: (0,)}
        self.stopped = False
        self.drops: dict[str, int] = {}
        self.published = 0
        self.reset()

    # ------------------------------------------------------------------ state
    def reset(self) -> None:
        """A new episode: forget the held message and the current round."""
        self.round = -1  # the round in progress (last observation)
        self.t_round_s = 0.0
        self.x: np.ndarray | None = None
        self.m = np.zeros(self.actor.msg_dim, dtype=np.float32)
        self.m_round = -1  # round of the held m^n; -1: none yet (zero message)
        self.m_first: np.ndarray | None = None  # the episode's first m^n (frozen ablation)
        self.acted_round = -1
        self.action: np.ndarray | None = None

    @property
    def radio(self) -> bool:
        """False for a message of size 0 (``none``): no uplink, no downlink."""
        return self.actor.msg_dim > 0

    @property
    def m_is_zero(self) -> bool:
        """True while no m^n was ever received this episode (the zero message is used)."""
        return self.m_round < 0

    # ------------------------------------------------------------------ input
    def handle(self, channel: str, payload: bytes, key: str = "") -> None:
        """Process one incoming message; never raises for bad input."""
        try:
            if channel == "dl":
                self._on_downlink(payload, key)
            elif channel == "ctl":
                self._on_control(payload, key)
            else:
                self._drop(key, "channel", payload)
        except Exception as exc:  # noqa: BLE001 - a node survives any input
            self._drop(key, drop_reason(exc), payload)

    def _decode(self, payload, key, kind, shape=None):
        try:
            msg = self.codec.decode(payload, expect_kind=kind, expect_shape=shape)
        except ValueError as exc:  # WireError
            self._drop(key, drop_reason(exc), payload)
            return None
        return msg

    def _on_control(self, payload: bytes, key: str) -> None:
        msg = self._decode(payload, key, None)
        if msg is None:
            return
        k = self.kind
        shape = self._control_shapes.get(msg.kind)
        if shape is None:
            self._drop(key, "kind", payload)
        elif msg.array.shape != shape:
            self._drop(key, "shape", payload)
        elif msg.receiver != self.uav or msg.sender != self.codec.EMULATOR:
            self._drop(key, "address", payload)
        elif msg.kind == k.OBSERVATION:
            self._on_observation(msg, key, payload)
        elif msg.kind == k.DL_END:
            if msg.round != self.round:
                self._drop(key, "late", payload)
            else:
                self._act(msg.t_sim_s)
        elif msg.kind == k.RESET:
            self.reset()
        else:
            self.stopped = True

    def _on_observation(self, msg, key, payload) -> None:
        if msg.round <= self.round:
            self._drop(key, "late", payload)
            return
        self.round, self.t_round_s = msg.round, msg.t_sim_s
        self.x = self.actor.embed(msg.array)
        if not self.radio:  # nothing to send, nothing to wait for: act on the own state
            self._act(msg.t_sim_s)
            return
        data = self.codec.encode(self.x, kind=self.kind.UPLINK, sender=self.uav,
                                 receiver=self.codec.HELPER, round=msg.round,
                                 t_sim_s=msg.t_sim_s, dtype=self.dtype)
        self._send("ul", data)

    def _on_downlink(self, payload: bytes, key: str) -> None:
        msg = self._decode(payload, key, self.kind.DOWNLINK, self.msg_shape)
        if msg is None:
            return
        if msg.receiver != self.uav or msg.sender != self.codec.HELPER:
            self._drop(key, "address", payload)
            return
        if msg.round != self.round or self.acted_round == self.round:
            self._drop(key, "late", payload)
            return
        self.m = msg.array.reshape(-1)
        if self.m_first is None:
            self.m_first = self.m.copy()
        self.m_round = msg.round
        self._act(msg.t_sim_s)

    # ------------------------------------------------------------------ output
    def _act(self, t_sim_s: float) -> None:
        if self.x is None or self.acted_round == self.round:
            return
        self.acted_round = self.round
        self.action = self.actor.act(self.x, self.head_message(), self.deterministic,
                                     self.rng)
        data = self.codec.encode(self.action, kind=self.kind.ACTION, sender=self.uav,
                                 receiver=self.codec.EMULATOR, round=self.round,
                                 t_sim_s=t_sim_s)
        self._send("act", data)

    def head_message(self) -> np.ndarray:
        """What the head reads in place of the held m^n (``ablation``, module docstring)."""
        if self.ablation == "zero":
            return np.zeros_like(self.m)
        if self.ablation == "frozen" and self.m_first is not None:
            return self.m_first
        return self.m

    def _send(self, channel: str, data: bytes) -> None:
        self._publish(channel, data, self.uav)
        self.published += 1

    def _drop(self, key: str, reason: str, payload) -> None:
        self.drops[reason] = self.drops.get(reason, 0) + 1
        try:
            size = len(payload)
        except TypeError:
            size = 0
        report = {"node": self.name, "key": str(key), "reason": reason, "bytes": size,
                  "round": self.round}
        try:
            self._publish("drop", json.dumps(report).encode(), self.uav)
        except Exception:  # noqa: BLE001 - reporting must not take the node down
            pass

