"""The co-simulation runtime: world + SimPy link emulator + nodes on a real transport.

One :class:`Runtime` owns the plant (``cosim.plant.world.World`` with E = 1), the link emulator
(``cosim.link.emulator``), the emulator's zenoh hub session, one agent node per UAV and one helper
node. A control round k at simulation time t_k follows DESIGN.md's timing model exactly; only
the UAVs still flying at t_k take part (landed UAVs are silent: no observation, no uplink, no
downlink, no energy, and no phase waits for them):

1. ``OBSERVATION`` o^n -> agent n (``ctl/uav<n>``). The agent encodes x^n with its own actor
   slice and publishes the bytes on ``ul/tx/<n>``.
2. The emulator collects the uplinks (wall-clock deadline per node), validates them, and times
   each from its real size (``radio.timed_bits``: payload + header, or payload only) and the
   UAV's current rate at the uplink power: tau = bits / R. Delivered ones are forwarded
   unchanged on ``ul/rx/<n>`` at their simulated delivery time (in SimPy time order); the rest
   are aborted at ``max_delay_s``. The uplink phase ends when all are delivered or aborted.
3. ``UL_END`` (delivered and flying masks) -> helper (``ctl/helper``): the helper computes
   every flying m^n in one batched call from the x it holds (landed UAVs left out) and
   publishes ``dl/tx/<n>`` (and ``att/tx/helper``).
4. Downlinks are timed the same way with the base-station power and forwarded on
   ``dl/rx/<n>``; an agent acts as soon as its downlink arrives and publishes u^n on
   ``act/tx/<n>``. Only the agents whose downlink is not delivered get a ``DL_END``
   (``ctl/uav<n>``) and act with the m^n they hold.
5. The control interval is Delta_k = max(control.min_interval_s, UL phase + DL phase). UAV n's
   new action takes effect at t_k + UL phase + its DL delay (the DL phase end when its DL was
   not delivered): ``switch_s`` of ``World.step``, recorded on its DL ``/link`` record. Until
   then the plant holds its previous action; wind acts throughout.

Without a radio (``none``, message size 0) a round is steps 1 and 5 only: no helper node, the
agents act on their own state at once, Delta_k = T_min. ``message.ablation``: ``zero`` and
``frozen`` are applied by the agents (after decoding, before the head); ``shuffled`` by the
emulator, the only party that sees every m^n of a round (it forwards on UAV n's downlink the
frame made for another UAV, readdressed), from a generator of the episode seed's own.

Per round that is six sequential one-way zenoh crossings (obs, UL tx, UL rx, DL tx, DL rx,
action) -- the minimum for nodes that compute on the transport while the plant lives in the
orchestrator.

Robustness. Every wait on a node has a wall-clock deadline (``node_timeout_s``); liveliness
tokens tell a dead node (vanished: not waited for at all) from a slow one (waited for up to
the deadline; after three misses in a row only ``unresponsive_timeout_s``). A dead or silent
node's traffic counts as lost and the run completes. Any malformed, truncated, wrong-version,
wrong-shape, NaN, misaddressed or late message on any key is dropped, counted and traced
(``/drops``) by whoever receives it -- the emulator here, the nodes via drop reports.

Transports. ``transport="zenoh"`` (default): nodes in threads of this process, each with its
own client session, or (``processes=True``) in separate OS processes (``python -m
cosim.net.host``) that load the policy file themselves. ``transport="direct"``: the same node
objects called directly, no zenoh (the benchmark's baseline; the physics are identical).
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import queue
import subprocess
import sys
import tempfile
import threading
import time
import uuid
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from cosim.link.emulator import HeldCopies, LinkEmulator, RadioChannel, Transfer, make_transfers
from cosim.net import wire
from cosim.net.host import (
    NodeRunner,
    agent_wiring,
    helper_wiring,
    make_agent_node,
    make_helper_node,
    msg_shape_for,
    serve_many,
)
from cosim.net.keys import Keys
from cosim.net.session import (
    DEFAULT_LISTEN,
    Liveliness,
    Sample,
    declare_publisher,
    open_hub,
    read_stamp,
    stamp,
    subscribe,
    wait_matching,
)
from cosim.plant.world import World
from cosim.trace.writer import TraceWriter

__all__ = ["RuntimeOptions", "Runtime", "EpisodeResult", "RoundInfo", "episode_seed"]

_NAN = float("nan")
_MISSES_BEFORE_UNRESPONSIVE = 3


def episode_seed(base_seed: int, episode: int) -> int:
    """The seed of episode ``episode`` of a scenario with seed ``base_seed`` (deterministic)."""
    ss = np.random.SeedSequence([int(base_seed), int(episode)])
    return int(ss.generate_state(1, np.uint32)[0])


@dataclass
class RuntimeOptions:
    """How the nodes run. None of this changes the physics."""

    transport: str = "zenoh"  # "zenoh" or "direct"
    processes: bool = False  # zenoh only: nodes in separate OS processes
    agents_per_process: int = 1  # --processes: agent nodes hosted per process
    node_threads: str = "per-node"  # in-process: a thread per node, or one "shared" thread
    listen: tuple[str, ...] = ()  # extra hub endpoints for outside observers
    trace_attention: bool = True  # helper publishes attention scores (when a trace is written)
    node_timeout_s: float = 2.0  # wall deadline of one wait on a node
    unresponsive_timeout_s: float = 0.05  # deadline once a live node missed 3 waits in a row
    startup_timeout_s: float = 60.0  # wait for every node's liveliness token
    node_lease_ms: int = 1000  # a hung node process is declared dead after this
    deterministic: bool = True  # u = tanh(mean) (evaluation)
    torch_threads: int | None = 1  # torch threads while the runtime is open (None: leave)
    log_dir: str | None = None  # node process logs (default: a temporary directory)

    def __post_init__(self):
        if self.transport not in ("zenoh", "direct"):
            raise ValueError(f"transport must be 'zenoh' or 'direct', got {self.transport!r}")
        if self.processes and self.transport != "zenoh":
            raise ValueError("processes=True needs transport='zenoh'")
        if self.node_threads not in ("per-node", "shared"):
            raise ValueError(f"node_threads must be 'per-node' or 'shared', got "
                             f"{self.node_threads!r}")
        if self.agents_per_process < 1:
            raise ValueError("agents_per_process must be >= 1")
        self.listen = tuple(self.listen or ())


@dataclass
class RoundInfo:
    """What :meth:`Runtime.run_episode` passes to ``on_round`` after every round."""

    episode: int
    round: int
    t_s: float
    interval_s: float
    ul_phase_s: float
    dl_phase_s: float
    done: bool
    wall_s: float


@dataclass
class EpisodeResult:
    index: int
    seed: int
    summary: dict[str, Any]
    rounds: int
    sim_time_s: float
    wall_s: float
    mean_interval_s: float
    stale_ul_fraction: float
    stale_dl_fraction: float
    energy_j: np.ndarray  # (N, 2): [:, 0] uplink, [:, 1] downlink
    records: list[dict]  # /link records
    rounds_log: list[dict]  # /round records
    lost: dict[str, int]  # messages that never came: ul, dl, act, att
    drops: dict[str, int]  # reason -> count (emulator and node reports)
    drop_log: list[dict]
    transit_s: list[float]  # one-way zenoh crossings measured this episode
    stage_wall_s: dict[str, float] = field(default_factory=dict)  # wall time per round stage
    interrupted: bool = False

    @property
    def energy_ul_j(self) -> float:
        return float(self.energy_j[:, 0].sum())

    @property
    def energy_dl_j(self) -> float:
        return float(self.energy_j[:, 1].sum())


# ---------------------------------------------------------------------------- buses


class _DirectBus:
    """No transport: ``send`` calls the receiving node's ``handle``; nodes' publishes land in
    the orchestrator's inbox."""

    direct = True

    def __init__(self):
        self.routes: dict[str, tuple[Any, str]] = {}
        self.inbox: deque[Sample] = deque()
        self.nodes: dict[str, Any] = {}

    def add(self, node, subs: dict[str, str], pubs: dict) -> None:
        self.nodes[node.name] = node
        for key, channel in subs.items():
            self.routes[key] = (node, channel)

    def publisher(self, pubs: dict) -> Callable:
        inbox = self.inbox

        def publish(channel, payload, uav=None):
            key = pubs.get((channel, uav))
            if key is not None:
                inbox.append(Sample(key, payload, None, 0.0))
        return publish

    def send(self, key: str, payload: bytes) -> None:
        node, channel = self.routes[key]
        node.handle(channel, payload, key)

    def recv(self, timeout_s: float) -> Sample | None:
        return self.inbox.popleft() if self.inbox else None

    def alive(self) -> set[str]:
        return {name for name, node in self.nodes.items() if not node.stopped}

    def close(self) -> None:
        pass


class _ZenohBus:
    """The emulator's hub session: an inbox on ``*/tx/*``, publishers to the nodes, and the
    liveliness watcher."""

    direct = False

    def __init__(self, keys: Keys, listen: tuple[str, ...]):
        endpoints = [DEFAULT_LISTEN, *listen]
        self.hub = open_hub(endpoints, allow_remote=bool(listen))
        self.q: queue.SimpleQueue = queue.SimpleQueue()
        self.pubs: dict[str, Any] = {}
        try:
            self.sub = subscribe(self.hub.session, keys.inbox, self.q)
            self.live = Liveliness(self.hub.session, keys)
            self.live.declare("emulator")
        except BaseException:
            self.hub.close()
            raise
        # nodes connect to the default loopback listener, not to the extra (observer) ones
        loop = [e for e in self.hub.locators if ("127.0.0.1" in e or "[::1]" in e)
                and e not in listen]
        self.endpoint = (loop or self.hub.locators)[0]

    def declare(self, keys: list[str]) -> None:
        for k in keys:
            if k not in self.pubs:
                self.pubs[k] = declare_publisher(self.hub.session, k)

    def send(self, key: str, payload: bytes) -> None:
        self.pubs[key].put(payload, attachment=stamp())

    def recv(self, timeout_s: float) -> Sample | None:
        try:
            if timeout_s <= 0:
                return self.q.get_nowait()
            return self.q.get(timeout=timeout_s)
        except queue.Empty:
            return None

    def alive(self) -> set[str]:
        return self.live.alive()

    def close(self) -> None:
        for closer in (self.live.close, self.sub.undeclare, self.hub.close):
            try:
                closer()
            except Exception:  # noqa: BLE001
                pass


# ---------------------------------------------------------------------------- runtime


class Runtime:
    """The orchestrator. Use as a context manager::

        with Runtime(scenario, policy) as rt:
            result = rt.run_episode(0, trace_path="trace.mcap")

    ``policy``: a ``cosim.policy.Policy`` for ``scenario.world.num_uavs`` UAVs (its method is
    used). ``policy_path``: the file it came from (node processes load it; saved to a
    temporary file when missing). ``channel``: a link model with ``state(positions,
    power_dbm)`` (default: the scenario's UMi-AV ``RadioChannel``, reseeded per episode).
    """

    def __init__(self, scenario, policy, *, policy_path: str | os.PathLike | None = None,
                 options: RuntimeOptions | None = None, channel=None, run_id: str | None = None):
        self.scenario = scenario
        self.policy = policy
        self.policy_path = None if policy_path is None else Path(policy_path)
        self.options = options or RuntimeOptions()
        self.fixed_channel = channel
        self.n = int(scenario.world.num_uavs)
        self.method = policy.method
        self.dtype = scenario.message.dtype
        self.ablation = scenario.message.ablation
        self.params = scenario.world
        why = policy.mismatch(self.n, self.params.obs_dim)
        if why:
            raise ValueError(why)
        self.run_id = run_id or f"r{uuid.uuid4().hex[:10]}"
        self.keys = Keys(self.run_id)
        agents = policy.agents
        self.embed_dim = agents.embed_dim
        self.msg_shape = msg_shape_for(self.method, self.n, agents.msg_dim, agents.embed_dim)
        # a message of size 0 (``none``): no helper, no radio -- the agents act on their own
        self.radio = agents.msg_dim > 0
        self.has_scores = self.radio and not self.method.strip().lower().startswith("vanilla")
        self.bus: _DirectBus | _ZenohBus | None = None
        self.threads: list[threading.Thread] = []
        self.runners: list[NodeRunner] = []
        self.processes: dict[str, subprocess.Popen] = {}
        self._tmpdirs: list[tempfile.TemporaryDirectory] = []
        self._torch_threads_before: int | None = None
        self._node_names = [f"uav{n}" for n in range(self.n)] + (["helper"] if self.radio
                                                                 else [])
        self._inbox_routes: dict[str, tuple[str, Any]] = {}
        for n in range(self.n):
            self._inbox_routes[self.keys.ul_tx(n)] = ("ul", n)
            self._inbox_routes[self.keys.dl_tx(n)] = ("dl", n)
            self._inbox_routes[self.keys.act_tx(n)] = ("act", n)
        self._inbox_routes[self.keys.att_tx] = ("att", None)
        for name in self._node_names:
            self._inbox_routes[self.keys.drop_tx(name)] = ("drop", name)
        # what the emulator accepts per inbox category: kind, shape, sender, receiver
        # (None: the UAV of the key)
        self._expect = {
            "ul": (wire.Kind.UPLINK, (self.embed_dim,), None, wire.HELPER),
            "dl": (wire.Kind.DOWNLINK, self.msg_shape, wire.HELPER, None),
            "act": (wire.Kind.ACTION, (2,), None, wire.EMULATOR),
            "att": (wire.Kind.ATTENTION, None, wire.HELPER, wire.EMULATOR),
        }
        self._started = False

    # ------------------------------------------------------------------ lifecycle
    @property
    def endpoint(self) -> str | None:
        """The hub's loopback endpoint (zenoh transport), for nodes and observers."""
        return getattr(self.bus, "endpoint", None)

    @property
    def locators(self) -> list[str]:
        return list(self.bus.hub.locators) if isinstance(self.bus, _ZenohBus) else []

    def __enter__(self) -> Runtime:
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def start(self) -> None:
        if self._started:
            return
        self._started = True
        opt = self.options
        if opt.torch_threads is not None:
            self._torch_threads_before = torch.get_num_threads()
            torch.set_num_threads(opt.torch_threads)
        try:
            if opt.transport == "direct":
                self._start_direct()
            else:
                self._start_zenoh()
        except BaseException:
            self.close()
            raise

    def _send_attention(self) -> bool:
        """Can the helper publish attention scores (then per episode: only when tracing)."""
        return self.options.trace_attention and self.has_scores

    def _start_direct(self) -> None:
        bus = self.bus = _DirectBus()
        for n in range(self.n):
            subs, pubs, _ = agent_wiring(self.keys, n)
            node = make_agent_node(self.policy, n, bus.publisher(pubs), dtype=self.dtype,
                                   deterministic=self.options.deterministic,
                                   seed=self._node_seed(n), ablation=self.ablation)
            bus.add(node, subs, pubs)
        if not self.radio:
            return
        subs, pubs, _ = helper_wiring(self.keys, self.n)
        # the helper subscribes to ul/rx/* on zenoh: route every concrete key to it
        subs = {**{self.keys.ul_rx(n): "ul" for n in range(self.n)},
                self.keys.helper_ctl: "ctl"}
        node = make_helper_node(self.policy, bus.publisher(pubs), dtype=self.dtype,
                                send_attention=self._send_attention())
        bus.add(node, subs, pubs)

    def _node_seed(self, n: int) -> int:
        return int(self.scenario.seed) * 100003 + n

    def _start_zenoh(self) -> None:
        opt = self.options
        bus = self.bus = _ZenohBus(self.keys, opt.listen)
        out_keys = [self.keys.helper_ctl] if self.radio else []
        for n in range(self.n):
            out_keys.append(self.keys.agent_ctl(n))
            if self.radio:
                out_keys += [self.keys.ul_rx(n), self.keys.dl_rx(n)]
        bus.declare(out_keys)
        if opt.processes:
            self._spawn_processes()
        else:
            self._spawn_threads()
        self._wait_for_nodes()
        for key in out_keys:
            if not wait_matching(bus.pubs[key], opt.startup_timeout_s):
                raise RuntimeError(f"no node subscribed to {key}")

    def _spawn_threads(self) -> None:
        ep = self.bus.endpoint
        shared = self.options.node_threads == "shared"
        inbox = queue.SimpleQueue() if shared else None
        specs = []
        for n in range(self.n):
            subs, pubs, rep = agent_wiring(self.keys, n)
            r = NodeRunner(ep, self.keys, f"uav{n}", subs, pubs, rep,
                           lease_ms=self.options.node_lease_ms, inbox=inbox)
            r.node = make_agent_node(self.policy, n, r.publish, dtype=self.dtype,
                                     deterministic=self.options.deterministic,
                                     seed=self._node_seed(n), ablation=self.ablation)
            specs.append(r)
        if self.radio:
            subs, pubs, rep = helper_wiring(self.keys, self.n)
            r = NodeRunner(ep, self.keys, "helper", subs, pubs, rep,
                           lease_ms=self.options.node_lease_ms, inbox=inbox)
            r.node = make_helper_node(self.policy, r.publish, dtype=self.dtype,
                                      send_attention=self._send_attention())
            specs.append(r)
        self.runners = specs
        for r in specs:
            r.start(self.options.startup_timeout_s)
        if shared:
            self._shared_stop = threading.Event()
            t = threading.Thread(target=serve_many, args=(specs, inbox, self._shared_stop),
                                 name="nodes", daemon=True)
            t.start()
            self.threads.append(t)
        else:
            for r in specs:
                t = threading.Thread(target=r.serve, name=f"node-{r.name}", daemon=True)
                t.start()
                self.threads.append(t)

    def _spawn_processes(self) -> None:
        opt = self.options
        path = self.policy_path
        if path is None:
            tmp = tempfile.TemporaryDirectory(prefix="uavcosim-policy-")
            self._tmpdirs.append(tmp)
            path = Path(tmp.name) / "policy.pt"
            self.policy.save(path)
        if opt.log_dir is None:
            tmp = tempfile.TemporaryDirectory(prefix="uavcosim-nodes-")
            self._tmpdirs.append(tmp)
            self.log_dir = Path(tmp.name)
        else:
            self.log_dir = Path(opt.log_dir)
            self.log_dir.mkdir(parents=True, exist_ok=True)
        base = [sys.executable, "-m", "cosim.net", "--connect", self.bus.endpoint,
                "--run-id", self.run_id, "--policy", str(path), "--dtype", self.dtype,
                "--lease-ms", str(opt.node_lease_ms), "--seed", str(self.scenario.seed),
                "--ablation", self.ablation]
        if not opt.deterministic:
            base.append("--stochastic")
        groups = [list(range(i, min(i + opt.agents_per_process, self.n)))
                  for i in range(0, self.n, opt.agents_per_process)]
        jobs = [("helper", ["--node", "helper"] + (["--attention"]
                                                   if self._send_attention() else []))]
        if not self.radio:
            jobs = []  # no helper
        for g in groups:
            label = f"uav{g[0]}" if len(g) == 1 else f"uav{g[0]}-{g[-1]}"
            jobs.append((label, ["--node", "agent", "--uavs", ",".join(map(str, g))]))
        env = dict(os.environ)
        env.setdefault("PYTHONUNBUFFERED", "1")
        repo = str(Path(__file__).resolve().parents[1])
        env["PYTHONPATH"] = repo + os.pathsep + env.get("PYTHONPATH", "")
        for label, extra in jobs:
            log = open(self.log_dir / f"{label}.log", "wb")
            try:
                self.processes[label] = subprocess.Popen(
                    base + extra, stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT,
                    env=env, start_new_session=True)  # Ctrl-C reaches the orchestrator only
            finally:
                log.close()
        agent_jobs = jobs[1:] if self.radio else jobs
        self._groups = {label: g for (label, _), g in zip(agent_jobs, groups, strict=True)}

    def node(self, name: str):
        """The node object ``name`` (``uav3``, ``helper``) of an in-process run, else None."""
        if isinstance(self.bus, _DirectBus):
            return self.bus.nodes.get(name)
        for r in self.runners:
            if r.name == name:
                return r.node
        return None

    def node_pid(self, name: str) -> int | None:
        """OS pid of the process hosting node ``name`` (``uav3``, ``helper``) or None."""
        if name in self.processes:
            return self.processes[name].pid
        for label, g in getattr(self, "_groups", {}).items():
            if name.startswith("uav") and int(name[3:]) in g:
                return self.processes[label].pid
        return None

    def _wait_for_nodes(self) -> None:
        end = time.perf_counter() + self.options.startup_timeout_s
        want = set(self._node_names)
        live = self.bus.live
        while True:
            if live.wait_for(want, 0.1):
                return
            for label, p in self.processes.items():
                if p.poll() is not None:
                    raise RuntimeError(f"node process {label} exited with {p.returncode} during "
                                       f"startup:\n{self._log_tail(label)}")
            if time.perf_counter() > end:
                missing = sorted(want - live.alive())
                raise RuntimeError(f"nodes not up after {self.options.startup_timeout_s} s: "
                                   f"{missing}")

    def _log_tail(self, label: str, n: int = 2000) -> str:
        try:
            return (self.log_dir / f"{label}.log").read_text(errors="replace")[-n:]
        except OSError:
            return "(no log)"

    def close(self) -> None:
        bus = self.bus
        if bus is not None and not bus.direct:
            shutdown = {}
            for n in range(self.n):
                shutdown[self.keys.agent_ctl(n)] = wire.encode(
                    np.zeros(0, np.float32), kind=wire.Kind.SHUTDOWN, sender=wire.EMULATOR,
                    receiver=n, round=0, t_sim_s=0.0)
            if self.radio:
                shutdown[self.keys.helper_ctl] = wire.encode(
                    np.zeros(0, np.float32), kind=wire.Kind.SHUTDOWN, sender=wire.EMULATOR,
                    receiver=wire.HELPER, round=0, t_sim_s=0.0)
            for key, data in shutdown.items():
                with contextlib.suppress(Exception):
                    bus.send(key, data)
        for r in self.runners:
            r.stop_event.set()
        if getattr(self, "_shared_stop", None) is not None:
            self._shared_stop.set()
        for t in self.threads:
            t.join(2.0)
        for r in self.runners:
            r.close()
        self.runners, self.threads = [], []
        for p in self.processes.values():
            try:
                p.wait(3.0)
            except subprocess.TimeoutExpired:
                p.kill()
                with contextlib.suppress(Exception):
                    p.wait(2.0)
        self.processes = {}
        if bus is not None:
            bus.close()
        self.bus = None
        for tmp in self._tmpdirs:
            with contextlib.suppress(Exception):
                tmp.cleanup()
        self._tmpdirs = []
        if self._torch_threads_before is not None:
            torch.set_num_threads(self._torch_threads_before)
            self._torch_threads_before = None
        self._started = False

    # ------------------------------------------------------------------ inbox
    def _drop(self, key: str, reason: str, nbytes: int, node: str = "emulator") -> None:
        ep = self._ep
        ep.drops[reason] = ep.drops.get(reason, 0) + 1
        rec = {"t_s": ep.emu.now, "key": key, "reason": reason, "bytes": int(nbytes),
               "node": node}
        ep.drop_log.append(rec)
        if ep.trace is not None:
            ep.trace.drop(rec)

    def _dispatch(self, item: Sample) -> None:
        """Validate one message sent to the orchestrator and file it in this round's buffers."""
        route = self._inbox_routes.get(item.key)
        if route is None:
            self._drop(item.key, "key", len(item.payload))
            return
        cat, who = route
        ep = self._ep
        if cat == "drop":
            try:
                rep = json.loads(item.payload)
                reason = str(rep["reason"])
                nbytes = int(rep.get("bytes", 0))
                key = str(rep.get("key", ""))
            except Exception:  # noqa: BLE001
                self._drop(item.key, "report", len(item.payload))
                return
            self._drop(key, reason, nbytes, node=who)
            return
        kind, shape, sender, receiver = self._expect[cat]
        if sender is None:
            sender = who
        if receiver is None:
            receiver = who
        try:
            msg = wire.decode(item.payload, expect_kind=kind, expect_shape=shape)
        except wire.WireError as exc:
            self._drop(item.key, exc.reason, len(item.payload))
            return
        if msg.sender != sender or msg.receiver != receiver:
            self._drop(item.key, "address", len(item.payload))
            return
        if cat == "att" and (msg.array.ndim != 3 or msg.array.shape[0] != self.n
                             or msg.array.shape[2] != self.n):
            self._drop(item.key, "shape", len(item.payload))
            return
        if msg.round != ep.round:
            self._drop(item.key, "late", len(item.payload))
            return
        buf = ep.buffers[cat]
        slot = "att" if who is None else who
        if slot in buf:
            self._drop(item.key, "duplicate", len(item.payload))
            return
        hop, rep = _NAN, _NAN
        stamped = read_stamp(item.attachment)
        if stamped is not None:
            t_put, rep = stamped
            hop = item.t_wall - t_put
            if math.isfinite(hop):
                ep.transit.append(hop)
            if math.isfinite(rep):
                ep.transit.append(rep)
        buf[slot] = (msg, item.payload, hop, rep)

    def _drain(self) -> None:
        while True:
            item = self.bus.recv(0)
            if item is None:
                return
            self._dispatch(item)

    def _await(self, cat: str, want: set, owner: Callable[[Any], str]) -> None:
        """Wait until every slot in ``want`` of buffer ``cat`` is filled, a node is dead, or
        its deadline passed. ``owner(slot)`` names the node responsible for a slot."""
        bus, ep = self.bus, self._ep
        buf = ep.buffers[cat]
        self._drain()
        missing = {s for s in want if s not in buf}
        if not missing or bus.direct:
            return
        alive = bus.alive()
        missing = {s for s in missing if owner(s) in alive}
        opt = self.options
        slow = all(ep.misses.get(owner(s), 0) >= _MISSES_BEFORE_UNRESPONSIVE for s in missing)
        end = time.perf_counter() + (opt.unresponsive_timeout_s if slow else opt.node_timeout_s)
        while missing:
            remaining = end - time.perf_counter()
            if remaining <= 0:
                break
            item = bus.recv(min(remaining, 0.05))
            if item is None:
                alive = bus.alive()
                missing = {s for s in missing if owner(s) in alive and s not in buf}
                continue
            self._dispatch(item)
            missing = {s for s in missing if s not in buf}
        for s in want:
            name = owner(s)
            if s in buf:
                ep.misses[name] = 0
            elif s in missing:  # alive but did not answer in time
                ep.misses[name] = ep.misses.get(name, 0) + 1

    # ------------------------------------------------------------------ episode
    def _channel(self, seed: int):
        if self.fixed_channel is not None:
            return self.fixed_channel
        rng = np.random.default_rng(np.random.SeedSequence([seed, 1]))
        return RadioChannel(self.scenario.radio, self.params.altitude_m, rng)

    def _frame(self, array, kind, receiver, rnd, t_s) -> bytes:
        return wire.encode(array, kind=kind, sender=wire.EMULATOR, receiver=receiver,
                           round=rnd, t_sim_s=t_s)

    def run_episode(self, index: int = 0, seed: int | None = None, *,
                    trace_path: str | os.PathLike | None = None,
                    trace_metadata: dict | None = None,
                    on_round: Callable[[RoundInfo], None] | None = None,
                    max_rounds: int | None = None) -> EpisodeResult:
        """Fly one episode; returns its metrics, /link records, energy and drops.

        ``seed`` defaults to :func:`episode_seed` of the scenario seed. With ``trace_path``
        an MCAP trace is written (finished also on Ctrl-C). ``max_rounds`` stops early (tests,
        benchmarks); the episode otherwise ends when every UAV arrived or at the horizon."""
        if not self._started:
            self.start()
        seed = episode_seed(self.scenario.seed, index) if seed is None else int(seed)
        if trace_path is None:
            return self._run(index, seed, None, on_round, max_rounds)
        md = {"scenario": self.scenario.name, "method": self.method, "episode": index,
              "seed": seed, "dtype": self.dtype, "transport": self._mode_name(),
              "num_uavs": self.n, **(trace_metadata or {})}
        area = max(self.params.area_m)
        with TraceWriter(trace_path, metadata=md, marker_size_m=max(1.0, area / 50.0),
                         arrival_radius_m=self.params.arrival_radius_m) as tw:
            return self._run(index, seed, tw, on_round, max_rounds)

    def _mode_name(self) -> str:
        if self.options.transport == "direct":
            return "direct"
        return "zenoh-processes" if self.options.processes else "zenoh-threads"

    def _run(self, index, seed, tw, on_round, max_rounds) -> EpisodeResult:
        ep = self._begin_episode(seed, tw)
        k = 0
        interrupted = True
        try:
            while not bool(ep.world.done[0]) and (max_rounds is None or k < max_rounds):
                info = self._round(ep, index, k)
                k += 1
                if on_round is not None:
                    on_round(info)
            self._drain()  # late drop reports
            if tw is not None:
                self._trace_poses(ep, ep.emu.now)
            interrupted = False
        finally:
            if tw is not None:
                tw.set_metadata(rounds=k, interrupted_at_round=k if interrupted else -1)
        return self._result(ep, index, seed, k)

    # ------------------------------------------------------------------ episode stages
    def _begin_episode(self, seed: int, tw) -> _Episode:
        """A fresh world, channel and emulator; the nodes are told to forget the last episode."""
        self._ep = _Episode(LinkEmulator(), None)
        self._drain()  # stragglers of an earlier episode: discarded, not counted
        world = World(self.params, n_envs=1)
        world.reset(torch.Generator().manual_seed(seed))
        ep = self._ep = _Episode(
            LinkEmulator(), tw, world=world, channel=self._channel(seed),
            ul_held=HeldCopies(self.n), dl_held=HeldCopies(self.n),
            action=np.zeros((self.n, 2), dtype=np.float32), energy=np.zeros((self.n, 2)),
            want_att=tw is not None and self._send_attention(),
            # the shuffled ablation's own stream: starts, wind and channel stay the perfect run's
            shuffle_rng=np.random.default_rng(np.random.SeedSequence([seed, 3])),
            t0_wall=time.perf_counter())
        empty = np.zeros(0, np.float32)
        for m in range(self.n):
            self.bus.send(self.keys.agent_ctl(m), self._frame(empty, wire.Kind.RESET, m, 0, 0.0))
        if self.radio:
            flag = np.array([1.0 if ep.want_att else 0.0], np.float32)
            self.bus.send(self.keys.helper_ctl,
                          self._frame(flag, wire.Kind.RESET, wire.HELPER, 0, 0.0))
        return ep

    def _round(self, ep: _Episode, index: int, k: int) -> RoundInfo:
        """One control round (module docstring), stage by stage, each timed on the wall."""
        t_wall = time.perf_counter()
        r = self._start_round(ep, k)
        stages = (("obs+ul", self._observe), ("ul_phase", self._uplink),
                  ("helper", self._helper), ("dl_phase", self._downlink),
                  ("act", self._actions), ("plant", self._plant))
        st = ep.stage_wall_s
        st["bookkeeping+trace"] += time.perf_counter() - t_wall
        for name, stage in stages:
            s = time.perf_counter()
            stage(ep, r)
            st[name] += time.perf_counter() - s
        s = time.perf_counter()
        wall_round = self._bookkeep(ep, r, t_wall)
        st["bookkeeping+trace"] += time.perf_counter() - s
        return RoundInfo(index, k, r.t_k, r.interval, r.t_ul - r.t_k, r.t_dl - r.t_ul,
                         bool(ep.world.done[0]), wall_round)

    def _start_round(self, ep: _Episode, k: int) -> _Round:
        ep.new_round(k)
        world = ep.world
        r = _Round(k=k, t_k=ep.emu.now, pos=world.position[0].double().numpy(),
                   flying=np.flatnonzero(~world.arrived[0].numpy()).tolist())
        r.t_ul = r.t_dl = r.t_k
        r.delivered = np.zeros(self.n, np.float32)
        if ep.trace is not None:
            self._trace_poses(ep, r.t_k)
        return r

    def _observe(self, ep: _Episode, r: _Round) -> None:
        """1. Observations to the flying agents (landed ones are silent); with a radio, their
        uplinks come back."""
        obs = ep.world.observe()[0].numpy()
        alive = self.bus.alive()
        r.asked = {m for m in r.flying if _uav_name(m) in alive}
        for m in sorted(r.asked):
            self.bus.send(self.keys.agent_ctl(m),
                          self._frame(obs[m], wire.Kind.OBSERVATION, m, r.k, r.t_k))
        if self.radio:
            self._await("ul", r.asked, _uav_name)

    def _uplink(self, ep: _Episode, r: _Round) -> None:
        """2. The uplink phase, timed from the bytes received from flying UAVs."""
        if not self.radio:
            return
        radio = self.scenario.radio
        buf = _only(ep.buffers["ul"], r.flying)
        r.ul_tr = self._phase(ep, r, "ul", buf, {m: buf[m][1] for m in buf},
                              float(radio.uplink.power_dbm), float(radio.uplink.max_delay_s),
                              self.keys.ul_rx, ep.ul_held, r.t_k)
        r.t_ul = ep.emu.now
        for t in r.ul_tr:
            r.delivered[t.uav] = 1.0 if t.delivered else 0.0
        ep.stale_ul += len(r.flying) - int(r.delivered.sum())

    def _helper(self, ep: _Episode, r: _Round) -> None:
        """3. UL_END (delivered and flying masks): the helper computes from what it holds."""
        if not self.radio:
            return
        masks = np.zeros((2, self.n), np.float32)
        masks[0] = r.delivered
        masks[1, r.flying] = 1.0
        self.bus.send(self.keys.helper_ctl,
                      self._frame(masks, wire.Kind.UL_END, wire.HELPER, r.k, r.t_ul))
        self._await("dl", set(r.flying), _helper_name)
        if ep.want_att:
            self._await("att", {"att"}, _helper_name)

    def _downlink(self, ep: _Episode, r: _Round) -> None:
        """4. The downlink phase; an agent acts as soon as its downlink is delivered."""
        if not self.radio:
            return
        radio = self.scenario.radio
        buf = _only(ep.buffers["dl"], r.flying)
        r.dl_tr = self._phase(ep, r, "dl", buf, self._dl_payloads(ep, buf),
                              float(radio.downlink.power_dbm),
                              float(radio.downlink.max_delay_s), self.keys.dl_rx, ep.dl_held,
                              r.t_ul)
        r.t_dl = ep.emu.now
        r.got_dl = {t.uav for t in r.dl_tr if t.delivered}
        ep.stale_dl += len(r.flying) - len(r.got_dl)

    def _dl_payloads(self, ep: _Episode, buf: dict) -> dict[int, bytes]:
        """The bytes each downlink carries: its own m^n, or (``shuffled`` ablation) the frame
        the helper made for another UAV of this round, readdressed -- a cyclic shift of the
        receivers by a random non-zero offset. Only the emulator sees every m^n of a round, so
        this ablation is applied here; ``zero`` and ``frozen`` are applied by the agents."""
        uavs = sorted(buf)
        if self.ablation != "shuffled" or len(uavs) < 2:
            return {m: buf[m][1] for m in uavs}
        shift = int(ep.shuffle_rng.integers(1, len(uavs)))
        return {m: wire.readdress(buf[uavs[(i + shift) % len(uavs)]][1], m)
                for i, m in enumerate(uavs)}

    def _phase(self, ep, r, direction, buf, payloads, power, cap, rx_key, held, t_gen):
        """Time one direction's transfers from the bytes received; forward each delivered
        one at its simulated delivery time, where its receiver now holds it."""
        uavs = sorted(buf)
        transfers = make_transfers(
            direction, r.k, ep.channel.state(r.pos, power),
            [buf[m][0].payload_bits for m in uavs], [buf[m][0].header_bits for m in uavs],
            power, cap, self.scenario.radio.timed_bits, uavs=uavs,
            payloads=[payloads[m] for m in uavs])

        def deliver(t: Transfer):
            self.bus.send(rx_key(t.uav), t.payload)
            held.deliver(t.uav, b"", t_gen, t.t_deliver_s)

        ep.emu.run_phase(transfers, deliver)
        return transfers

    def _actions(self, ep: _Episode, r: _Round) -> None:
        """5. DL_END to the agents whose downlink will not come; collect every action."""
        if self.radio:
            r.answered = set(_only(ep.buffers["ul"], r.flying))
            empty = np.zeros(0, np.float32)
            for m in sorted(r.answered - r.got_dl):
                self.bus.send(self.keys.agent_ctl(m),
                              self._frame(empty, wire.Kind.DL_END, m, r.k, r.t_dl))
        else:
            r.answered = set(r.asked)
        self._await("act", r.answered, _uav_name)
        for m, (msg, *_rest) in _only(ep.buffers["act"], r.answered).items():
            ep.action[m] = msg.array

    def _plant(self, ep: _Episode, r: _Round) -> None:
        """6. Integrate Delta_k = max(T_min, UL + DL phase); each new action takes effect when
        its agent has it (DESIGN.md timing model, step 4), the previous one held until then."""
        r.interval = max(float(self.scenario.control.min_interval_s), r.t_dl - r.t_k)
        r.switch = self._switch_offsets(r)
        ep.emu.advance_to(r.t_k + r.interval)
        ep.world.step(torch.from_numpy(ep.action).unsqueeze(0), r.interval,
                      switch_s=torch.from_numpy(r.switch).unsqueeze(0))
        ep.intervals.append(r.interval)

    def _switch_offsets(self, r: _Round) -> np.ndarray:
        """Per UAV, seconds after t_k at which its new action takes effect: UL phase + its DL
        delay when delivered, the DL phase end otherwise (0 without a radio). Recorded on the
        DL transfers (``switch_s``)."""
        switch = np.full(self.n, r.t_dl - r.t_k)
        for t in r.dl_tr:
            if t.delivered:
                switch[t.uav] = t.t_deliver_s - r.t_k
            t.switch_s = float(switch[t.uav])
        return switch

    # ------------------------------------------------------------------ bookkeeping
    def _bookkeep(self, ep: _Episode, r: _Round, t_wall: float) -> float:
        """Ages, transit, energy, losses, records and the trace of round ``r``; returns the
        round's wall time."""
        self._account_transfers(ep, r)
        buffers = ep.buffers
        lost = {"ul": len(r.flying) - len(_only(buffers["ul"], r.flying)) if self.radio else 0,
                "dl": len(r.flying) - len(_only(buffers["dl"], r.flying)) if self.radio else 0,
                "act": len(r.answered - set(buffers["act"]))}
        for key, v in lost.items():
            ep.lost[key] += v
        if ep.want_att and "att" not in buffers["att"]:
            ep.lost["att"] += 1
        ep.flying_rounds += len(r.flying)
        wall_round = time.perf_counter() - t_wall
        rnd = {"round": r.k, "t_s": r.t_k, "ul_phase_s": r.t_ul - r.t_k,
               "dl_phase_s": r.t_dl - r.t_ul, "interval_s": r.interval,
               "flying": len(r.flying), "ul_delivered": int(r.delivered.sum()),
               "dl_delivered": len(r.got_dl), "ul_lost": lost["ul"], "dl_lost": lost["dl"],
               "act_lost": lost["act"], "wall_s": wall_round}
        ep.rounds_log.append(rnd)
        recs = [t.record() for t in r.ul_tr] + [t.record() for t in r.dl_tr]
        ep.records.extend(recs)
        if ep.trace is not None:
            for rec in recs:
                ep.trace.link(rec)
            ep.trace.round(rnd)
            att = buffers["att"].get("att")
            if att is not None:
                ep.trace.attention(r.k, r.t_ul, self.method, att[0].array)
        return wall_round

    def _account_transfers(self, ep: _Episode, r: _Round) -> None:
        """Age of the information each receiver uses, measured transit and energy."""
        ul_buf, dl_buf, act_buf = (ep.buffers[c] for c in ("ul", "dl", "act"))
        ul_age, dl_age = ep.ul_held.age_s(r.t_ul), ep.dl_held.age_s(r.t_dl)
        for t in r.ul_tr:
            t.age_s = _age(ul_age[t.uav])
            # agent -> hub, measured here; hub -> helper, reported on the helper's downlink
            hop2 = (dl_buf[t.uav][3] if t.uav in dl_buf else _NAN) if t.delivered else 0.0
            t.wall_transport_s = _sum_or_none(ul_buf[t.uav][2], hop2)
            ep.energy[t.uav, 0] += t.energy_j
        for t in r.dl_tr:
            t.age_s = _age(dl_age[t.uav])
            # helper -> hub; hub -> agent, reported by the agent on its action
            hop2 = (act_buf[t.uav][3] if t.uav in act_buf else _NAN) if t.delivered else 0.0
            t.wall_transport_s = _sum_or_none(dl_buf[t.uav][2], hop2)
            ep.energy[t.uav, 1] += t.energy_j

    def _trace_poses(self, ep: _Episode, t_s: float) -> None:
        world, n = ep.world, self.n
        pos = world.position[0].double().numpy()
        pos3 = np.concatenate((pos, np.full((n, 1), self.params.altitude_m)), axis=1)
        dest = world.destination[0].double().numpy()
        if (dest == dest[0]).all():  # the common destination: one marker
            dest = dest[0]
        ep.trace.poses(t_s, pos3, world.velocity[0].numpy(), world.arrived[0].numpy(),
                       tuple(self.scenario.radio.bs_position_m), dest)

    def _result(self, ep: _Episode, index: int, seed: int, k: int) -> EpisodeResult:
        world, per = ep.world, max(ep.flying_rounds, 1)  # stale: of flying (UAV, round) pairs
        return EpisodeResult(
            index=index, seed=seed, summary=world.summary(), rounds=k,
            sim_time_s=float(world.time_s[0]), wall_s=time.perf_counter() - ep.t0_wall,
            mean_interval_s=float(np.mean(ep.intervals)) if ep.intervals else _NAN,
            stale_ul_fraction=ep.stale_ul / per, stale_dl_fraction=ep.stale_dl / per,
            energy_j=ep.energy, records=ep.records, rounds_log=ep.rounds_log,
            lost=dict(ep.lost), drops=dict(ep.drops), drop_log=list(ep.drop_log),
            transit_s=list(ep.transit), stage_wall_s=dict(ep.stage_wall_s),
        )


def _only(buf: dict, uavs) -> dict:
    """The entries of ``buf`` for ``uavs`` (a landed UAV's frame, if any came, is ignored)."""
    keep = set(uavs)
    return {m: v for m, v in buf.items() if m in keep}


def _uav_name(slot) -> str:
    return f"uav{slot}"


def _helper_name(slot) -> str:
    return "helper"


def _age(a: float) -> float:
    return float(a) if math.isfinite(a) else math.inf


def _sum_or_none(hop1: float, hop2: float) -> float | None:
    total = hop1 + hop2
    return float(total) if math.isfinite(total) else None


@dataclass
class _Episode:
    emu: LinkEmulator
    trace: TraceWriter | None
    round: int = -1
    buffers: dict = field(default_factory=lambda: {"ul": {}, "dl": {}, "act": {}, "att": {}})
    misses: dict = field(default_factory=dict)
    drops: dict = field(default_factory=dict)
    drop_log: list = field(default_factory=list)
    lost: dict = field(default_factory=lambda: {"ul": 0, "dl": 0, "act": 0, "att": 0})
    records: list = field(default_factory=list)
    rounds_log: list = field(default_factory=list)
    transit: list = field(default_factory=list)
    stage_wall_s: dict = field(default_factory=lambda: dict.fromkeys(
        ("obs+ul", "ul_phase", "helper", "dl_phase", "act", "plant", "bookkeeping+trace"), 0.0))
    world: World | None = None
    channel: Any = None
    ul_held: HeldCopies | None = None  # what the helper holds per UAV
    dl_held: HeldCopies | None = None  # what each agent holds
    action: np.ndarray | None = None  # (N, 2): the latest action of each UAV (held)
    energy: np.ndarray | None = None  # (N, 2): joules, UL and DL
    want_att: bool = False
    shuffle_rng: np.random.Generator | None = None
    t0_wall: float = 0.0
    stale_ul: int = 0
    stale_dl: int = 0
    flying_rounds: int = 0  # (flying UAV, round) pairs: what the stale fractions count
    intervals: list = field(default_factory=list)

    def new_round(self, k: int) -> None:
        self.round = k
        for b in self.buffers.values():
            b.clear()


@dataclass
class _Round:
    """What the stages of one round pass on to each other."""

    k: int
    t_k: float
    pos: np.ndarray  # (N, 2) at t_k
    flying: list[int]  # not arrived at t_k: the only UAVs that take part
    t_ul: float = 0.0  # end of the uplink phase (t_k without a radio)
    t_dl: float = 0.0  # end of the downlink phase
    asked: set = field(default_factory=set)  # got an observation
    answered: set = field(default_factory=set)  # whose action is awaited
    delivered: np.ndarray | None = None  # (N,) 1.0 where the uplink was delivered
    got_dl: set = field(default_factory=set)
    ul_tr: list = field(default_factory=list)
    dl_tr: list = field(default_factory=list)
    interval: float = 0.0
    switch: np.ndarray | None = None  # (N,) action switch offsets after t_k
