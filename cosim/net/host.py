"""Hosting the agent and helper nodes on zenoh, in a thread or in their own OS process.

:class:`NodeRunner` gives one node (``agents.node.AgentNode`` or ``helper.node.HelperNode``)
its own zenoh *client* session connected to the emulator's hub, subscribes it to its input
keys, publishes what it sends, and calls ``node.handle(channel, payload, key)`` from its own
thread (never from a zenoh callback, which only queues). Startup order, as the transport
requires: publishers (waiting until the hub's inbox matches them), then subscribers, then the
liveliness token ``alive/<node>``; the orchestrator starts the first round only once it sees
every token.

Transit measurement. Every put carries a 16-byte zenoh attachment ``<dd``: the sender's
``time.perf_counter()`` at the put, and a *reported* transit (NaN if none): a node that
received a forwarded message (hub -> node crossing, measured here on receipt) reports that
crossing on its next message about the same UAV (the agent on its action, the helper on the
downlink to that UAV). The orchestrator adds it to the crossing it measures itself (node ->
hub) to get ``wall_transport_s`` of a transfer. ``perf_counter`` is CLOCK_MONOTONIC on Linux,
comparable across processes of one host.

Run as a program (``--processes``)::

    python -m cosim.net --connect tcp/127.0.0.1:PORT --run-id RUN --policy P.pt \\
        --node agent --uavs 0,1 [--dtype float16] [--stochastic --seed S] [--ablation zero]
    python -m cosim.net --connect ... --run-id RUN --policy P.pt --node helper [--attention]

The process loads the policy file itself, hosts the listed nodes (one session each) and exits
on a ``SHUTDOWN`` frame, when the emulator's liveliness token disappears, or when its parent
process is gone.
"""

from __future__ import annotations

import argparse
import math
import os
import queue
import threading
from collections.abc import Callable

import zenoh

from agents.node import ABLATIONS, ActorWeights, AgentNode
from cosim.net import wire
from cosim.net.keys import Keys
from cosim.net.session import (
    STAMP,
    Liveliness,
    declare_publisher,
    open_client,
    stamp,
    subscribe,
    wait_matching,
)
from helper.node import HelperNode

__all__ = [
    "NodeRunner",
    "serve_many",
    "msg_shape_for",
    "make_agent_node",
    "make_helper_node",
    "agent_wiring",
    "helper_wiring",
    "main",
]

_NAN = float("nan")


def msg_shape_for(method: str, n_agents: int, msg_dim: int, embed_dim: int = 63) -> tuple:
    """Wire shape of one m^n: ``(N - 1, embed_dim)`` for Vanilla, ``(msg_dim,)`` otherwise."""
    if method.strip().lower() == "vanilla":
        return (n_agents - 1, embed_dim)
    return (msg_dim,)


Publish = Callable[[str, bytes, "int | None"], None]


def make_agent_node(policy, n: int, publish: Publish, *, dtype: str = "float32",
                    deterministic: bool = True, seed: int | None = None,
                    ablation: str = "perfect") -> AgentNode:
    """Agent node n of ``policy`` (a ``cosim.policy.Policy``), its actor weights copied out;
    ``ablation``: the scenario's ``message.ablation``."""
    agents = policy.agents
    return AgentNode(
        n, ActorWeights.from_agents(agents, n),
        msg_shape_for(policy.method, agents.n_agents, agents.msg_dim, agents.embed_dim),
        codec=wire, publish=publish, dtype=dtype, deterministic=deterministic, seed=seed,
        ablation=ablation,
    )


def make_helper_node(policy, publish: Publish, *, dtype: str = "float32",
                     send_attention: bool = False) -> HelperNode:
    agents = policy.agents
    return HelperNode(
        agents.n_agents, policy.helper["policy"],
        msg_shape_for(policy.method, agents.n_agents, agents.msg_dim, agents.embed_dim),
        codec=wire, publish=publish, embed_dim=agents.embed_dim, dtype=dtype,
        send_attention=send_attention,
    )


def agent_wiring(keys: Keys, n: int):
    """(subscriptions {key: channel}, publications {(channel, uav): key}, report map)."""
    subs = {keys.agent_ctl(n): "ctl", keys.dl_rx(n): "dl"}
    pubs = {("ul", n): keys.ul_tx(n), ("act", n): keys.act_tx(n),
            ("drop", n): keys.drop_tx(f"uav{n}")}
    return subs, pubs, ("dl", "act")


def helper_wiring(keys: Keys, n_agents: int):
    subs = {keys.ul_rx("*"): "ul", keys.helper_ctl: "ctl"}
    pubs = {("dl", n): keys.dl_tx(n) for n in range(n_agents)}
    pubs[("att", None)] = keys.att_tx
    pubs[("drop", None)] = keys.drop_tx("helper")
    return subs, pubs, ("ul", "dl")


class NodeRunner:
    """One node on its own zenoh client session; :meth:`serve` runs it until told to stop.

    ``subs``: {key expression: channel}; ``pubs``: {(channel, uav): key}; ``report``:
    (channel received, channel published) -- a transit measured on receipt of the first is
    reported on the next put of the second for the same UAV.
    """

    def __init__(self, connect, keys: Keys, name: str, subs: dict, pubs: dict,
                 report: tuple[str, str] | None = None, *, lease_ms: int | None = 1000,
                 watch_hub: bool = False, inbox: queue.SimpleQueue | None = None):
        self.connect = connect
        self.keys = keys
        self.name = name
        self.subs = dict(subs)
        self.pub_keys = dict(pubs)
        self.report_from, self.report_to = report or (None, None)
        self.lease_ms = lease_ms
        self.watch_hub = watch_hub
        self.node = None
        self.session: zenoh.Session | None = None
        self._q: queue.SimpleQueue = inbox if inbox is not None else queue.SimpleQueue()
        self._pubs: dict = {}
        self._subs: list = []
        self._pending: dict = {}
        self._live: Liveliness | None = None
        self.stop_event = threading.Event()
        self.callback_errors = 0

    # ------------------------------------------------------------------ zenoh side
    def _count_callback_error(self) -> None:  # zenoh thread
        self.callback_errors += 1

    def start(self, timeout_s: float = 10.0) -> None:
        """Open the session, declare publishers (matched), subscribers, then the token."""
        kwargs = {} if self.lease_ms is None else {"lease_ms": self.lease_ms}
        self.session = open_client(self.connect, **kwargs)
        for ck, key in self.pub_keys.items():
            self._pubs[ck] = declare_publisher(self.session, key)
        for ck, pub in self._pubs.items():
            if not wait_matching(pub, timeout_s):
                raise RuntimeError(f"{self.name}: nobody subscribes to {self.pub_keys[ck]}")
        for key, channel in self.subs.items():
            self._subs.append(subscribe(self.session, key, self._q, (self, channel),
                                        self._count_callback_error))
        self._live = Liveliness(self.session, self.keys, watch=self.watch_hub)
        self._live.declare(self.name)

    def publish(self, channel: str, payload: bytes, uav: int | None = None) -> None:
        pub = self._pubs.get((channel, uav))
        if pub is None:
            return  # nothing wired for it (e.g. drop reports of a node run without them)
        rep = self._pending.pop(uav, _NAN) if channel == self.report_to else _NAN
        pub.put(payload, attachment=stamp(rep))

    def _note_transit(self, channel, key, att, t_recv) -> None:
        if channel != self.report_from or att is None or len(att) != STAMP.size:
            return
        t_put, _ = STAMP.unpack(att)
        if not math.isfinite(t_put):
            return
        try:
            uav = int(key.rsplit("/", 1)[1])
        except ValueError:
            return
        self._pending[uav] = t_recv - t_put

    # ------------------------------------------------------------------ node side
    def process(self, item) -> None:
        """Hand one queued sample (tagged ``(runner, channel)``) over."""
        channel = item.tag[1]
        self._note_transit(channel, item.key, item.attachment, item.t_wall)
        self.node.handle(channel, item.payload, item.key)

    def serve(self, poll_s: float = 0.25) -> None:
        """Hand queued messages to the node until SHUTDOWN, :attr:`stop_event`, or (with
        ``watch_hub``) the emulator's token vanishing / the parent process dying."""
        serve_many([self], self._q, self.stop_event, poll_s)

    def close(self) -> None:
        for closer in ([self._live.close] if self._live else []) + \
                [s.undeclare for s in self._subs] + \
                ([self.session.close] if self.session is not None else []):
            try:
                closer()
            except Exception:  # noqa: BLE001 - close the rest regardless
                pass
        self._subs = []


def serve_many(runners: list[NodeRunner], q: queue.SimpleQueue, stop_event: threading.Event,
               poll_s: float = 0.25) -> None:
    """One thread serving the nodes of ``runners``, whose samples all arrive on ``q``.

    Returns when every node has stopped (SHUTDOWN), ``stop_event`` is set, or -- for runners
    with ``watch_hub`` -- the emulator's token vanished or the parent process is gone."""
    parent = os.getppid()
    hub_seen = False
    watcher = next((r for r in runners if r.watch_hub), None)
    pollers = [r.node.poll for r in runners if hasattr(r.node, "poll")]
    while not stop_event.is_set() and not all(r.node.stopped for r in runners):
        busy = any(getattr(r.node, "pending", None) is not None for r in runners)
        try:
            item = q.get(timeout=0.01 if busy else poll_s)
        except queue.Empty:
            for poll in pollers:
                poll()
            if watcher is not None:
                alive = watcher._live.alive()
                hub_seen = hub_seen or "emulator" in alive
                if (hub_seen and "emulator" not in alive) or os.getppid() != parent:
                    return
            continue
        item.tag[0].process(item)


# ---------------------------------------------------------------------- process entry


def _parse_uavs(text: str) -> list[int]:
    out: list[int] = []
    for part in text.split(","):
        part = part.strip()
        if "-" in part:
            a, b = part.split("-", 1)
            out.extend(range(int(a), int(b) + 1))
        elif part:
            out.append(int(part))
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m cosim.net",
                                 description="host uav-cosim agent or helper nodes")
    ap.add_argument("--connect", required=True, help="the hub's endpoint")
    ap.add_argument("--run-id", required=True)
    ap.add_argument("--policy", required=True, help="policy file (.pt)")
    ap.add_argument("--node", choices=("agent", "helper"), required=True)
    ap.add_argument("--uavs", default="0", help="agent indices hosted here, e.g. 0,1 or 0-7")
    ap.add_argument("--dtype", default="float32", choices=sorted(wire.DTYPES))
    ap.add_argument("--attention", action="store_true", help="helper: publish the scores")
    ap.add_argument("--stochastic", action="store_true", help="agents: sample actions")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--ablation", default="perfect", choices=ABLATIONS,
                    help="agents: what the head reads in place of m^n (message.ablation)")
    ap.add_argument("--lease-ms", type=int, default=1000)
    ap.add_argument("--threads", type=int, default=1, help="torch threads")
    args = ap.parse_args(argv)

    import torch

    from cosim.policy import Policy

    torch.set_num_threads(max(1, args.threads))
    policy = Policy.load(args.policy)
    keys = Keys(args.run_id)
    runners: list[NodeRunner] = []
    inbox: queue.SimpleQueue = queue.SimpleQueue()  # one thread serves every node hosted here
    if args.node == "helper":
        subs, pubs, rep = helper_wiring(keys, policy.num_uavs)
        r = NodeRunner(args.connect, keys, "helper", subs, pubs, rep, lease_ms=args.lease_ms,
                       watch_hub=True, inbox=inbox)
        r.node = make_helper_node(policy, r.publish, dtype=args.dtype,
                                  send_attention=args.attention)
        runners.append(r)
    else:
        for n in _parse_uavs(args.uavs):
            subs, pubs, rep = agent_wiring(keys, n)
            r = NodeRunner(args.connect, keys, f"uav{n}", subs, pubs, rep,
                           lease_ms=args.lease_ms, watch_hub=True, inbox=inbox)
            r.node = make_agent_node(policy, n, r.publish, dtype=args.dtype,
                                     deterministic=not args.stochastic,
                                     seed=args.seed * 100003 + n, ablation=args.ablation)
            runners.append(r)
    try:
        for r in runners:
            r.start()
        serve_many(runners, inbox, threading.Event())
    except KeyboardInterrupt:
        pass
    finally:
        for r in runners:
            r.close()
    return 0

