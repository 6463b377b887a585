"""The live view: the running co-simulation served to the Foxglove app over its WebSocket
protocol (subprotocol ``foxglove.sdk.v1``, the new name of ``foxglove.websocket.v1``), with the
server of the ``foxglove-sdk`` package.

The channels are the trace's own: :func:`cosim.trace.writer.channel_definitions` gives the
topics, schema names, schemas and encodings that every MCAP trace declares, and every message
a :class:`~cosim.trace.writer.TraceWriter` writes while the view is open (:meth:`LiveView.tap`)
is handed to the server as the same JSON bytes at the same log time (simulation time; each
episode starts again at 0 s). The server also advertises the ``time`` capability and
broadcasts the simulation time of every ``/round``. It binds 127.0.0.1 unless told otherwise.
A client that connects late sees the rounds from then on (nothing is buffered for it);
:meth:`wait_for_subscriber` holds the run until one has subscribed.

``foxglove-sdk`` is an optional dependency (``pip install "uav-cosim[live]"``).
"""

from __future__ import annotations

import contextlib
import ipaddress
import threading

from cosim.errors import UserError
from cosim.trace.schemas import TOPIC_ROUND
from cosim.trace.writer import channel_definitions, tapped

__all__ = ["LiveView", "DEFAULT_PORT", "DEFAULT_HOST", "is_loopback"]

DEFAULT_PORT = 8765  # the Foxglove app's default for a WebSocket connection
DEFAULT_HOST = "127.0.0.1"


def is_loopback(host: str) -> bool:
    """Whether ``host`` binds the loopback interface only (``localhost``, 127.x, ::1)."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def _listener(event: threading.Event):
    """The server's listener: sets ``event`` once a client subscribed to a channel (the SDK's
    protocol class gives every other callback its default)."""
    from foxglove.websocket import ServerListener

    class Subscribed(ServerListener):
        def on_subscribe(self, client, channel) -> None:  # the server's thread: never block
            event.set()

    return Subscribed()


class LiveView:
    """A Foxglove WebSocket server on ``host:port`` publishing the trace's channels.

    Use it as a context manager (the server stops when the block ends) and wrap the episodes
    in :meth:`tap`. ``port`` 0 picks a free port (:attr:`port` says which). A port that cannot
    be bound is a :class:`UserError` naming ``--live``."""

    def __init__(self, port: int = DEFAULT_PORT, host: str = DEFAULT_HOST, *,
                 wait_s: float = 0.0, name: str = "uav-cosim") -> None:
        try:
            import foxglove
        except ImportError:
            raise UserError("--live", "needs the foxglove-sdk package: pip install "
                                      "'uav-cosim[live]' (or pip install foxglove-sdk)") from None
        self.host = host
        self.wait_s = float(wait_s)
        self._subscribed = threading.Event()
        self._context = foxglove.Context()  # ours alone: nothing else logs to this server
        try:
            self._server = foxglove.start_server(
                name=name, host=host, port=int(port), context=self._context,
                capabilities=[foxglove.Capability.Time],
                server_listener=_listener(self._subscribed))
        except Exception as exc:  # noqa: BLE001 - the SDK raises its own error types
            raise UserError("--live", f"cannot serve on {host}:{port}: {exc}", port) from None
        self.port = int(self._server.port)
        self._channels = {}
        for topic, schema_name, schema_encoding, schema, message_encoding in \
                channel_definitions():
            self._channels[topic] = foxglove.Channel(
                topic, schema=foxglove.Schema(name=schema_name, encoding=schema_encoding,
                                              data=schema),
                message_encoding=message_encoding, context=self._context)
        self.messages = 0

    @property
    def url(self) -> str:
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"ws://{host}:{self.port}"

    def __enter__(self) -> LiveView:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def publish(self, topic: str, data: bytes, log_ns: int) -> None:
        """One trace message (its JSON bytes, its log time in ns of simulation time)."""
        channel = self._channels.get(topic)
        if channel is None:
            return
        channel.log(data, log_time=log_ns)
        self.messages += 1
        if topic == TOPIC_ROUND:
            self._server.broadcast_time(log_ns)

    def tap(self):
        """A context in which every trace this process writes is also published here."""
        return tapped(self.publish)

    def wait_for_subscriber(self, timeout_s: float | None = None) -> bool:
        """Wait until a client has subscribed to a channel (at most ``timeout_s``, by default
        :attr:`wait_s`); whether one has."""
        return self._subscribed.wait(self.wait_s if timeout_s is None else timeout_s)

    def close(self) -> None:
        for channel in self._channels.values():
            with contextlib.suppress(Exception):
                channel.close()
        self._channels = {}
        with contextlib.suppress(Exception):
            self._server.stop()
