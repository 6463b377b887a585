"""The helper node: the base-station side of the co-simulation transport.

The helper holds the latest embedding x^m it received from every UAV (stale fallback: a UAV
whose uplink was aborted or lost keeps its older x^m; a UAV never heard from counts as zeros).
When the orchestrator says the uplink phase of round k is over (an ``UL_END`` frame carrying
the mask of the UAVs delivered in round k and the mask of the UAVs still flying), it computes
every m^n in *one* batched call of the policy message module with the flying mask (landed UAVs
are silent: their held x^m enters nobody's message), publishes one ``DOWNLINK`` frame per
flying UAV on channel ``"dl"`` and, if asked, the attention scores as one ``ATTENTION`` frame
on channel ``"att"``. A flying UAV whose uplink was not delivered is *stale*: its held x^m is
used. An ``UL_END`` of shape ``(N,)`` (delivered mask only) means every UAV flies.

zenoh does not order messages across different keys: ``UL_END`` (on the helper's control key)
can overtake the forwarded uplinks (on ``ul/rx/<n>``) it announces. The helper then waits for
the announced uplinks -- computing as soon as the last one arrives -- and, should one never
come, computes with what it holds once :meth:`HelperNode.poll` finds ``wait_s`` passed.

Like the agent node it knows neither zenoh nor the codec module: ``codec`` (``cosim.net.wire``)
and ``publish(channel, payload, uav)`` are injected; :meth:`HelperNode.handle` takes the bytes
of one message and the channel it arrived on (``"ul"`` or ``"ctl"``) and never raises.
"""

from __future__ import annotations

import json
from collections.abc import Callable

import numpy as np
import torch

__all__ = ["HelperNode"]

Publish = Callable[[str, bytes, "int | None"], None]


def _reason(exc: BaseException) -> str:
    reason = getattr(exc, "reason", None)
    return reason if isinstance(reason, str) and reason else type(exc).__name__


class HelperNode:
    """The helper of ``n_agents`` UAVs running message module ``message_fn``.

    ``message_fn``: a module called as ``message_fn(x, flying)`` with ``x (N, embed_dim)`` and
    ``flying (N,)`` bool returning
    ``(m (N, msg_dim), scores (N, H, N) or None)`` -- e.g. ``bank["policy"]`` of a
    ``helper.HelperBank``. ``msg_shape``: the wire shape of one m^n (``(msg_dim,)``, or
    ``(N - 1, embed_dim)`` for Vanilla). ``dtype``: wire dtype of the messages.
    ``send_attention``: also publish the scores (for the trace); a ``RESET`` frame of shape
    ``(1,)`` sets it for the episode it starts (1.0: on, 0.0: off).
    """

    name = "helper"

    def __init__(
        self,
        n_agents: int,
        message_fn,
        msg_shape: tuple[int, ...],
        *,
        codec,
        publish: Publish,
        embed_dim: int = 63,
        dtype: str = "float32",
        send_attention: bool = False,
        wait_s: float = 0.5,
        clock=None,
    ):
        self.n = int(n_agents)
        self.message_fn = message_fn
        self.msg_shape = tuple(int(s) for s in msg_shape)
        self.embed_dim = int(embed_dim)
        self.codec = codec
        self.kind = codec.Kind
        self._publish = publish
        self.dtype = dtype
        self.send_attention = bool(send_attention)
        self.wait_s = float(wait_s)
        if clock is None:
            import time

            clock = time.perf_counter
        self.clock = clock
        self.stopped = False
        self.drops: dict[str, int] = {}
        self.missing = 0  # UL_END said "delivered" but the bytes were not here (never expected)
        self.computed = 0
        self.last_scores: np.ndarray | None = None
        self.reset()

    def reset(self) -> None:
        """A new episode: forget every held x^m."""
        self.x = np.zeros((self.n, self.embed_dim), dtype=np.float32)
        self.x_round = np.full(self.n, -1, dtype=np.int64)
        self.round = -1  # last round computed
        # (round, t_sim_s, delivered mask, flying mask, wall deadline) awaiting uplinks
        self.pending = None

    # ------------------------------------------------------------------ input
    def handle(self, channel: str, payload: bytes, key: str = "") -> None:
        try:
            if channel == "ul":
                self._on_uplink(payload, key)
            elif channel == "ctl":
                self._on_control(payload, key)
            else:
                self._drop(key, "channel", payload)
        except Exception as exc:  # noqa: BLE001 - the helper survives any input
            self._drop(key, _reason(exc), payload)

    def _on_uplink(self, payload: bytes, key: str) -> None:
        try:
            msg = self.codec.decode(payload, expect_kind=self.kind.UPLINK,
                                    expect_shape=(self.embed_dim,))
        except ValueError as exc:
            self._drop(key, _reason(exc), payload)
            return
        n = msg.sender
        if msg.receiver != self.codec.HELPER or not 0 <= n < self.n:
            self._drop(key, "address", payload)
            return
        if msg.round <= self.round or msg.round < self.x_round[n]:
            self._drop(key, "late", payload)
            return
        self.x[n] = msg.array
        self.x_round[n] = msg.round
        p = self.pending
        if p is not None and msg.round == p[0] and not (p[2] & (self.x_round != p[0])).any():
            self._compute(*p[:4])

    def _on_control(self, payload: bytes, key: str) -> None:
        try:
            msg = self.codec.decode(payload)
        except ValueError as exc:
            self._drop(key, _reason(exc), payload)
            return
        k = self.kind
        shapes = {k.UL_END: ((self.n,), (2, self.n)), k.RESET: ((0,), (1,)), k.SHUTDOWN: ((0,),)}
        if msg.kind not in shapes:
            self._drop(key, "kind", payload)
        elif msg.array.shape not in shapes[msg.kind]:
            self._drop(key, "shape", payload)
        elif msg.sender != self.codec.EMULATOR or msg.receiver != self.codec.HELPER:
            self._drop(key, "address", payload)
        elif msg.kind == k.UL_END:
            if msg.round <= self.round:
                self._drop(key, "late", payload)
                return
            if self.pending is not None:  # a newer round overtook: finish the older one
                self._compute(*self.pending[:4])
            delivered, flying = _masks(msg.array)
            if (delivered & (self.x_round != msg.round)).any():
                self.pending = (msg.round, msg.t_sim_s, delivered, flying,
                                self.clock() + self.wait_s)
            else:
                self._compute(msg.round, msg.t_sim_s, delivered, flying)
        elif msg.kind == k.RESET:
            self.reset()
            if msg.array.shape == (1,):  # the episode's setting: publish attention scores?
                self.send_attention = bool(msg.array[0] > 0.5)
        else:
            self.stopped = True

    def poll(self) -> None:
        """Compute a pending round whose announced uplinks did not all come within wait_s."""
        p = self.pending
        if p is not None and self.clock() >= p[4]:
            self._compute(*p[:4])

    # ------------------------------------------------------------------ compute
    def _compute(self, rnd: int, t_sim_s: float, delivered: np.ndarray,
                 flying: np.ndarray) -> None:
        self.pending = None
        self.round = rnd
        self.missing += int(np.count_nonzero(delivered & (self.x_round != rnd)))
        with torch.inference_mode():
            m, scores = self.message_fn(torch.from_numpy(self.x), torch.from_numpy(flying))
        m = m.numpy()
        self.computed += 1
        enc = self.codec.encode
        for n in np.flatnonzero(flying).tolist():  # a landed UAV gets no downlink
            data = enc(m[n].reshape(self.msg_shape), kind=self.kind.DOWNLINK,
                       sender=self.codec.HELPER, receiver=n, round=rnd, t_sim_s=t_sim_s,
                       dtype=self.dtype)
            self._publish("dl", data, n)
        if scores is not None:
            self.last_scores = scores.numpy()
            if self.send_attention:
                data = enc(self.last_scores, kind=self.kind.ATTENTION, sender=self.codec.HELPER,
                           receiver=self.codec.EMULATOR, round=rnd, t_sim_s=t_sim_s)
                self._publish("att", data, None)

    def _drop(self, key: str, reason: str, payload) -> None:
        self.drops[reason] = self.drops.get(reason, 0) + 1
        try:
            size = len(payload)
        except TypeError:
            size = 0
        report = {"node": self.name, "key": str(key), "reason": reason, "bytes": size,
                  "round": self.round}
        try:
            self._publish("drop", json.dumps(report).encode(), None)
        except Exception:  # noqa: BLE001
            pass


def _masks(array: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(delivered, flying) of an ``UL_END`` array: ``(N,)`` (all fly) or ``(2, N)``."""
    if array.ndim == 1:
        return array > 0.5, np.ones(array.shape, dtype=bool)
    flying = array[1] > 0.5
    return (array[0] > 0.5) & flying, flying
