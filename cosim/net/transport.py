"""zenoh sessions, key expressions, mailboxes and liveliness for the co-simulation.

Topology (star). One *hub* session listens on an explicit loopback endpoint; every other node
(agents, helper, tools) opens a *client* session that connects to it. The link emulator owns
the hub session, so a message crosses zenoh exactly twice, sender -> emulator -> receiver:

    agent n (client) --ul/tx/n--> hub = emulator --ul/rx/n--> helper (client)
    helper (client)  --dl/tx/n--> hub = emulator --dl/rx/n--> agent n (client)

Why clients: with gossip scouting off, zenoh 1.x *peers* connected to the same hub (peer or
router mode) do not receive each other's publications -- a hub only forwards for clients. A
peer-mode hub opens instantly (router mode waits ~0.5 s) and brokers its clients.

Endpoints: the hub listens on ``tcp/127.0.0.1:0`` by default (an ephemeral port chosen by the
OS, no race); :func:`session_locators` reads the actual locator back from the hub's admin space.
Nodes in other OS processes connect to that locator. Multicast and gossip scouting are off, so
nothing is discovered implicitly, and non-loopback endpoints are refused unless
``allow_remote=True``.

zenoh callbacks run on zenoh's threads: the callbacks here only append to a
:class:`queue.Queue` (never block, never call zenoh). Close everything in ``finally`` or with
``with``: a callback subscriber left open keeps the process from exiting.
"""

from __future__ import annotations

import ipaddress
import json
import queue
import re
import socket
import statistics
import threading
import time
from collections import deque
from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import NamedTuple

import zenoh

__all__ = [
    "PREFIX",
    "DEFAULT_LISTEN",
    "Keys",
    "session_config",
    "open_session",
    "open_hub",
    "open_client",
    "Hub",
    "session_locators",
    "free_tcp_endpoint",
    "declare_publisher",
    "wait_matching",
    "Received",
    "Mailbox",
    "AliveEvent",
    "Liveliness",
    "measure_roundtrip",
    "summarize",
]

PREFIX = "uavcosim"
DEFAULT_LISTEN = "tcp/127.0.0.1:0"
_CHUNK = re.compile(r"^[A-Za-z0-9_.\-]+$")  # one key chunk, no wildcards or '/'
_LOOPBACK_NAMES = {"localhost", "localhost.localdomain"}


# --------------------------------------------------------------------------- key expressions


def _chunk(name, what: str) -> str:
    s = str(name)
    if not _CHUNK.match(s):
        raise ValueError(f"{what} {name!r} must be one key chunk of [A-Za-z0-9_.-]")
    return s


def _uav(uav) -> str:
    if uav == "*":
        return "*"
    if isinstance(uav, bool) or not isinstance(uav, int) or uav < 0:
        raise ValueError(f"uav index must be an int >= 0 or '*', got {uav!r}")
    return str(uav)


@dataclass(frozen=True)
class Keys:
    """Key expressions of one run, all under ``uavcosim/<run_id>/``.

    Data (``uav`` is an index or ``"*"`` for a wildcard subscription):
    ``ul_tx(n)`` agent -> emulator, ``ul_rx(n)`` emulator -> helper,
    ``dl_tx(n)`` helper -> emulator, ``dl_rx(n)`` emulator -> agent.
    Control: ``ctl(name)`` (e.g. ``round``, ``shutdown``). Liveliness: ``alive(node)``.
    """

    run_id: str
    prefix: str = PREFIX

    def __post_init__(self):
        _chunk(self.run_id, "run_id")
        _chunk(self.prefix, "prefix")

    @property
    def root(self) -> str:
        return f"{self.prefix}/{self.run_id}"

    def ul_tx(self, uav) -> str:
        return f"{self.root}/ul/tx/{_uav(uav)}"

    def ul_rx(self, uav) -> str:
        return f"{self.root}/ul/rx/{_uav(uav)}"

    def dl_tx(self, uav) -> str:
        return f"{self.root}/dl/tx/{_uav(uav)}"

    def dl_rx(self, uav) -> str:
        return f"{self.root}/dl/rx/{_uav(uav)}"

    def ctl(self, name: str = "*") -> str:
        return f"{self.root}/ctl/{name if name in ('*', '**') else _chunk(name, 'ctl name')}"

    def alive(self, node: str = "*") -> str:
        return f"{self.root}/alive/{node if node == '*' else _chunk(node, 'node')}"

    def all(self) -> str:
        return f"{self.root}/**"

    def parse(self, key: str) -> tuple[str, ...]:
        """Split a key of this run into its parts after the root.

        ``"uavcosim/r/ul/rx/3"`` -> ``("ul", "rx", "3")``; raises ValueError for other runs.
        """
        key = str(key)
        if not key.startswith(self.root + "/"):
            raise ValueError(f"{key!r} is not under {self.root!r}")
        return tuple(key[len(self.root) + 1 :].split("/"))

    def uav_of(self, key: str) -> int:
        """The UAV index of a ``ul/*/n`` or ``dl/*/n`` key."""
        parts = self.parse(key)
        if len(parts) != 3 or parts[0] not in ("ul", "dl") or parts[1] not in ("tx", "rx"):
            raise ValueError(f"{key!r} is not a data key")
        return int(parts[2])

    def node_of(self, key: str) -> str:
        """The node name of an ``alive/<node>`` key."""
        parts = self.parse(key)
        if len(parts) != 2 or parts[0] != "alive":
            raise ValueError(f"{key!r} is not a liveliness key")
        return parts[1]


# --------------------------------------------------------------------------- sessions


def _endpoint_host(endpoint: str) -> str:
    # "tcp/127.0.0.1:7447", "tcp/[::1]:0", "tcp/localhost:7447#iface=lo" ...
    addr = endpoint.split("/", 1)[1] if "/" in endpoint else endpoint
    addr = addr.split("?", 1)[0].split("#", 1)[0]
    if addr.startswith("["):
        return addr[1 : addr.index("]")]
    return addr.rsplit(":", 1)[0]


def _is_loopback(endpoint: str) -> bool:
    host = _endpoint_host(endpoint)
    if host.lower() in _LOOPBACK_NAMES:
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def _as_list(endpoints) -> list[str]:
    if endpoints is None:
        return []
    if isinstance(endpoints, str):
        return [endpoints]
    return [str(e) for e in endpoints]


def session_config(
    mode: str = "peer",
    listen=None,
    connect=None,
    *,
    lease_ms: int | None = None,
    timestamping: bool = False,
    shared_memory: bool = False,
    adminspace: bool | None = None,
    allow_remote: bool = False,
) -> zenoh.Config:
    """A zenoh config with nothing implicit: no multicast scouting, no gossip, explicit endpoints.

    ``mode``: ``"peer"`` (hub), ``"client"`` (node) or ``"router"``. ``listen`` / ``connect``:
    one endpoint or a list. A peer/router that is given neither listens on
    ``tcp/127.0.0.1:0`` (ephemeral port); otherwise only the given endpoints are used (the
    zenoh default of listening on all interfaces is always overridden).
    ``lease_ms``: how long the other side waits before declaring this session dead after it
    goes silent (zenoh default 10 s); shorten it to detect a crashed node sooner.
    ``timestamping``: stamp every sample with the session's HLC (``sample.timestamp``).
    ``shared_memory``: zenoh's SHM transport optimisation (off: every byte goes over TCP).
    ``adminspace``: read-only admin space, needed by :func:`session_locators`; default on for
    sessions that listen. ``allow_remote``: accept non-loopback endpoints.
    """
    if mode not in ("peer", "client", "router"):
        raise ValueError(f"mode must be peer, client or router, got {mode!r}")
    listen_l = _as_list(listen)
    connect_l = _as_list(connect)
    if mode == "client":
        if listen_l:
            raise ValueError("a client session does not listen")
        if not connect_l:
            raise ValueError("a client session needs at least one connect endpoint")
    elif listen is None and not connect_l:
        listen_l = [DEFAULT_LISTEN]
    if not allow_remote:
        bad = [e for e in listen_l + connect_l if not _is_loopback(e)]
        if bad:
            raise ValueError(f"non-loopback endpoints {bad} (pass allow_remote=True)")
    if adminspace is None:
        adminspace = bool(listen_l)

    conf = zenoh.Config()

    def put(key, value):
        conf.insert_json5(key, json.dumps(value))

    put("mode", mode)
    put("listen/endpoints", listen_l)
    put("connect/endpoints", connect_l)
    put("scouting/multicast/enabled", False)
    put("scouting/gossip/enabled", False)
    put("timestamping/enabled", bool(timestamping))
    put("transport/shared_memory/enabled", bool(shared_memory))
    put("adminspace/enabled", bool(adminspace))
    put("adminspace/permissions", {"read": True, "write": False})
    if lease_ms is not None:
        lease_ms = int(lease_ms)
        if lease_ms < 100:
            raise ValueError("lease_ms must be >= 100")
        put("transport/link/tx/lease", lease_ms)
        put("transport/link/tx/keep_alive", 4)  # keep-alive every lease/4
    return conf


def open_session(mode: str = "peer", listen=None, connect=None, **kwargs) -> zenoh.Session:
    """``zenoh.open(session_config(...))``. Use as ``with open_session(...) as s:``."""
    return zenoh.open(session_config(mode, listen, connect, **kwargs))


def session_locators(session: zenoh.Session, timeout_s: float = 2.0) -> list[str]:
    """The locators a session actually listens on (ephemeral ports resolved).

    Read from the session's own admin space (``@/<zid>/<mode>``), which
    :func:`session_config` enables for listening sessions.
    """
    zid = str(session.zid())
    for reply in session.get(f"@/{zid}/*", timeout=timeout_s):
        if reply.ok is None:
            continue
        try:
            info = json.loads(reply.ok.payload.to_string())
        except (ValueError, UnicodeDecodeError):
            continue
        if isinstance(info, dict) and "locators" in info:
            return [str(loc) for loc in info["locators"]]
    raise RuntimeError(
        "could not read the session's locators from its admin space "
        "(open it with session_config(..., adminspace=True))"
    )


def free_tcp_endpoint(host: str = "127.0.0.1") -> str:
    """``tcp/<host>:<port>`` with a port that was free a moment ago (racy; prefer port 0)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return f"tcp/{host}:{s.getsockname()[1]}"


@dataclass
class Hub:
    """The listening session (owned by the emulator) and the locators nodes connect to."""

    session: zenoh.Session
    locators: list[str]

    @property
    def endpoint(self) -> str:
        return self.locators[0]

    def close(self) -> None:
        if not self.session.is_closed():
            self.session.close()

    def __enter__(self) -> Hub:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def open_hub(listen=DEFAULT_LISTEN, *, mode: str = "peer", **kwargs) -> Hub:
    """Open the hub session listening on ``listen`` and resolve its locators."""
    session = open_session(mode, listen=listen, **kwargs)
    try:
        return Hub(session, session_locators(session))
    except BaseException:
        session.close()
        raise


def open_client(connect, **kwargs) -> zenoh.Session:
    """Open a node session (client mode) connected to the hub at ``connect``.

    Raises ``zenoh.ZError`` when the hub cannot be reached.
    """
    if isinstance(connect, Hub):
        connect = connect.locators
    return open_session("client", connect=connect, **kwargs)


def declare_publisher(
    session: zenoh.Session, key_expr: str, *, express: bool = True, block: bool = True
) -> zenoh.Publisher:
    """A reliable publisher. ``express``: send at once, no batching (lower latency).
    ``block``: congestion control BLOCK, so a message is never silently dropped under load
    (zenoh's default for puts is DROP)."""
    return session.declare_publisher(
        key_expr,
        express=express,
        reliability=zenoh.Reliability.RELIABLE,
        congestion_control=zenoh.CongestionControl.BLOCK if block else zenoh.CongestionControl.DROP,
    )


def wait_matching(publisher: zenoh.Publisher, timeout_s: float = 2.0) -> bool:
    """Wait until ``publisher`` has at least one matching subscriber (declarations propagate
    asynchronously: a put sent before that may reach nobody). True when matched in time."""
    deadline = time.perf_counter() + timeout_s
    while True:
        if publisher.matching_status.matching:
            return True
        if time.perf_counter() >= deadline:
            return False
        time.sleep(0.001)


# --------------------------------------------------------------------------- mailbox


class Received(NamedTuple):
    """One sample: its key, its payload bytes, and ``time.perf_counter()`` at receipt
    (a monotonic clock, comparable across processes on the same host on Linux)."""

    key: str
    payload: bytes
    t_wall: float


class Mailbox:
    """A callback subscriber that queues every sample as a :class:`Received`.

    The callback only converts the sample to ``(key, bytes, t)`` and puts it into an unbounded
    :class:`queue.Queue` (never blocks, never calls zenoh). Meant for one consumer thread.
    Payloads are not decoded here: garbage is delivered as bytes for the consumer to reject.
    """

    def __init__(self, session: zenoh.Session, key_expr: str):
        self.key_expr = str(key_expr)
        self._q: queue.Queue[Received] = queue.Queue()
        self._stash: deque[Received] = deque()  # taken from the queue by collect(), kept
        self.received = 0
        self.errors = 0
        self._sub = session.declare_subscriber(self.key_expr, self._on_sample)

    def _on_sample(self, sample) -> None:  # runs on a zenoh thread
        try:
            self._q.put_nowait(
                Received(str(sample.key_expr), sample.payload.to_bytes(), time.perf_counter())
            )
            self.received += 1
        except Exception:  # noqa: BLE001 - never let an exception into zenoh's thread
            self.errors += 1

    def get(self, timeout_s: float | None = None) -> Received | None:
        """The next item, or None once ``timeout_s`` (wall clock) has passed; ``None`` waits
        forever, ``0`` does not wait."""
        if self._stash:
            return self._stash.popleft()
        try:
            if timeout_s is not None and timeout_s <= 0:
                return self._q.get_nowait()
            return self._q.get(timeout=timeout_s)
        except queue.Empty:
            return None

    def drain(self) -> list[Received]:
        """Everything queued now, oldest first, without waiting."""
        out = list(self._stash)
        self._stash.clear()
        while True:
            try:
                out.append(self._q.get_nowait())
            except queue.Empty:
                return out

    def collect(self, expected_keys: Iterable[str], deadline_s: float) -> dict[str, Received]:
        """Wait for one item from each of ``expected_keys``, with one overall budget of
        ``deadline_s`` seconds from now. Returns ``{key: first item}``; keys that did not arrive
        in time are absent. Items for other keys, and repeats, stay queued for later calls."""
        want = {str(k) for k in expected_keys}
        got: dict[str, Received] = {}
        kept: list[Received] = []
        end = time.perf_counter() + deadline_s
        pending, self._stash = self._stash, deque()
        while want - got.keys():
            if pending:
                item = pending.popleft()
            else:
                remaining = end - time.perf_counter()
                if remaining <= 0:
                    break
                try:
                    item = self._q.get(timeout=remaining)
                except queue.Empty:
                    break
            if item.key in want and item.key not in got:
                got[item.key] = item
            else:
                kept.append(item)
        self._stash = deque(kept)
        self._stash.extend(pending)
        return got

    def qsize(self) -> int:
        return len(self._stash) + self._q.qsize()

    def close(self) -> None:
        sub, self._sub = self._sub, None
        if sub is not None:
            try:
                sub.undeclare()
            except zenoh.ZError:
                pass  # session already closed

    def __enter__(self) -> Mailbox:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


# --------------------------------------------------------------------------- liveliness


class AliveEvent(NamedTuple):
    node: str
    alive: bool
    t_wall: float


@dataclass
class Liveliness:
    """Declare this node's liveliness token and watch every node's token of the run.

    A token disappears when its session closes or, if the process dies, when the hub's lease
    for it expires (``session_config(lease_ms=...)`` on the node): a dead node vanishes from
    :meth:`alive`, a slow one stays. The watcher callback only queues :class:`AliveEvent` s;
    the consumer applies them when it calls :meth:`alive` / :meth:`wait_for` / :meth:`events`.
    """

    session: zenoh.Session
    keys: Keys
    watch: bool = True
    _tokens: dict = field(default_factory=dict, init=False, repr=False)
    _q: queue.Queue = field(default_factory=queue.Queue, init=False, repr=False)
    _alive: set = field(default_factory=set, init=False, repr=False)
    _log: list = field(default_factory=list, init=False, repr=False)
    _sub: object = field(default=None, init=False, repr=False)

    def __post_init__(self):
        if self.watch:
            self._sub = self.session.liveliness().declare_subscriber(
                self.keys.alive("*"), self._on_sample, history=True
            )

    def _on_sample(self, sample) -> None:  # zenoh thread: queue only
        try:
            key = str(sample.key_expr)
            node = key.rsplit("/", 1)[-1]
            self._q.put_nowait(
                AliveEvent(node, sample.kind == zenoh.SampleKind.PUT, time.perf_counter())
            )
        except Exception:  # noqa: BLE001
            pass

    def declare(self, node: str) -> None:
        """Declare ``alive/<node>`` for this session (idempotent)."""
        if node not in self._tokens:
            self._tokens[node] = self.session.liveliness().declare_token(self.keys.alive(node))

    def undeclare(self, node: str) -> None:
        token = self._tokens.pop(node, None)
        if token is not None:
            token.undeclare()

    def _apply(self, ev: AliveEvent) -> None:
        (self._alive.add if ev.alive else self._alive.discard)(ev.node)
        self._log.append(ev)

    def _pump(self, timeout_s: float | None = None) -> bool:
        """Apply queued events; if none are queued, wait up to ``timeout_s`` for one."""
        applied = False
        while True:
            try:
                ev = (
                    self._q.get_nowait()
                    if applied or not timeout_s
                    else self._q.get(timeout=timeout_s)
                )
            except queue.Empty:
                return applied
            self._apply(ev)
            applied = True

    def alive(self) -> set[str]:
        """The nodes whose tokens are alive now (as far as the events received tell)."""
        if self._sub is None:
            raise RuntimeError("Liveliness(watch=False) does not watch tokens")
        self._pump()
        return set(self._alive)

    def events(self) -> list[AliveEvent]:
        """Every event applied so far (appear/vanish, with receipt times)."""
        self._pump()
        return list(self._log)

    def _wait(self, pred, timeout_s: float) -> bool:
        end = time.perf_counter() + timeout_s
        self._pump()
        while not pred(self._alive):
            remaining = end - time.perf_counter()
            if remaining <= 0:
                return False
            self._pump(remaining)
        return True

    def wait_for(self, nodes: Iterable[str], timeout_s: float) -> bool:
        """Wait until every node in ``nodes`` (a name or an iterable of names) is alive."""
        want = {nodes} if isinstance(nodes, str) else set(nodes)
        return self._wait(lambda a: want <= a, timeout_s)

    def wait_gone(self, nodes: Iterable[str], timeout_s: float) -> bool:
        """Wait until no node in ``nodes`` (a name or an iterable of names) is alive."""
        want = {nodes} if isinstance(nodes, str) else set(nodes)
        return self._wait(lambda a: not (want & a), timeout_s)

    def close(self) -> None:
        for node in list(self._tokens):
            try:
                self.undeclare(node)
            except zenoh.ZError:
                pass
        sub, self._sub = self._sub, None
        if sub is not None:
            try:
                sub.undeclare()
            except zenoh.ZError:
                pass

    def __enter__(self) -> Liveliness:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


# --------------------------------------------------------------------------- measurement


def summarize(samples_s) -> dict[str, float]:
    """n, median, p90, p99, max (seconds) of a list of durations."""
    xs = sorted(samples_s)
    if not xs:
        return {
            "n": 0,
            "median": float("nan"),
            "p90": float("nan"),
            "p99": float("nan"),
            "max": float("nan"),
        }

    def pct(p):
        return xs[min(len(xs) - 1, max(0, round(p / 100 * (len(xs) - 1))))]

    return {
        "n": len(xs),
        "median": statistics.median(xs),
        "p90": pct(90),
        "p99": pct(99),
        "max": xs[-1],
    }


def measure_roundtrip(
    n: int = 1000,
    express: bool = True,
    *,
    n_floats: int = 63,
    warmup: int = 50,
    timeout_s: float = 2.0,
) -> dict[str, list[float]]:
    """Transit times over real in-process zenoh sessions on loopback, one message in flight.

    A hub session (the emulator) relays ``ul/tx/0 -> ul/rx/0`` and ``dl/tx/0 -> dl/rx/0`` from
    a relay thread, like the emulator does; an "agent" client sends a wire-encoded x^n of
    ``n_floats`` float32 and the "helper" client echoes it back as m^n. Returns per-message
    durations in seconds: ``one_way`` (agent put -> helper mailbox, through the relay) and
    ``round_trip`` (agent put -> agent mailbox, four zenoh hops), ``n`` of each.
    """
    import numpy as np

    from cosim.net import wire

    keys = Keys(f"bench{threading.get_ident() % 100000}")
    x = np.linspace(-1.0, 1.0, n_floats, dtype=np.float32)
    one_way: list[float] = []
    round_trip: list[float] = []
    stop = threading.Event()
    hub = open_hub()
    closers = [hub.close]
    try:
        agent = open_client(hub)
        closers.append(agent.close)
        helper = open_client(hub)
        closers.append(helper.close)

        relay_in = Mailbox(hub.session, f"{keys.root}/*/tx/*")
        closers.append(relay_in.close)
        relay_out = {
            k: declare_publisher(hub.session, k, express=express)
            for k in (keys.ul_rx(0), keys.dl_rx(0))
        }

        def relay():
            while not stop.is_set():
                item = relay_in.get(0.05)
                if item is not None:
                    direction = keys.parse(item.key)[0]
                    out = keys.ul_rx(0) if direction == "ul" else keys.dl_rx(0)
                    relay_out[out].put(item.payload)

        helper_in = Mailbox(helper, keys.ul_rx(0))
        closers.append(helper_in.close)
        agent_in = Mailbox(agent, keys.dl_rx(0))
        closers.append(agent_in.close)
        up = declare_publisher(agent, keys.ul_tx(0), express=express)
        down = declare_publisher(helper, keys.dl_tx(0), express=express)
        thread = threading.Thread(target=relay, name="relay", daemon=True)
        thread.start()
        closers.append(lambda: (stop.set(), thread.join(2.0)))  # runs first
        for pub in (*relay_out.values(), up, down):
            if not wait_matching(pub, timeout_s):
                raise RuntimeError(f"no subscriber matched {pub.key_expr}")

        for i in range(warmup + n):
            msg = wire.encode(
                x, kind=wire.Kind.UPLINK, sender=0, receiver=wire.HELPER, round=i, t_sim_s=0.0
            )
            t0 = time.perf_counter()
            up.put(msg)
            got = helper_in.get(timeout_s)
            if got is None:
                raise RuntimeError(f"message {i} lost on the uplink")
            m = wire.decode(got.payload)
            down.put(
                wire.encode(
                    m.array,
                    kind=wire.Kind.DOWNLINK,
                    sender=wire.HELPER,
                    receiver=0,
                    round=i,
                    t_sim_s=0.0,
                )
            )
            back = agent_in.get(timeout_s)
            if back is None:
                raise RuntimeError(f"message {i} lost on the downlink")
            if i >= warmup:
                one_way.append(got.t_wall - t0)
                round_trip.append(back.t_wall - t0)
    finally:
        for close in reversed(closers):
            try:
                close()
            except Exception:  # noqa: BLE001 - close the rest regardless
                pass
    return {"one_way": one_way, "round_trip": round_trip}
