"""`cosim run --live`: a real `cosim run` process serving the smoke scenario over the Foxglove
WebSocket protocol, and a real WebSocket client (the `websockets` package) that reads the
server's advertise, subscribes to every channel and receives the run's messages: the same
channels and bytes as the trace file."""

from __future__ import annotations

import asyncio
import json
import socket
import struct
import subprocess
import sys
import time

import pytest

from cosim import scenario as S
from cosim.cli import main
from cosim.trace.reader import read_trace
from cosim.trace.schemas import LINK_FIELDS, TOPIC_LINK, TOPIC_ROUND
from cosim.trace.writer import channel_definitions

pytest.importorskip("foxglove", reason="the live view needs the live extra (foxglove-sdk)")
websockets = pytest.importorskip("websockets", reason="the live test's client")

SMOKE = str(S.builtin_path("smoke"))
SUBPROTOCOLS = ["foxglove.sdk.v1", "foxglove.websocket.v1"]  # the protocol's new and old names


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


async def _connect(url: str, deadline: float):
    while True:
        try:
            return await websockets.connect(url, subprotocols=SUBPROTOCOLS, max_size=None)
        except OSError:
            if time.monotonic() > deadline:
                raise
            await asyncio.sleep(0.2)


async def _watch(url: str, timeout_s: float = 90.0) -> dict:
    """Connect, subscribe to every advertised channel, collect messages until /link and /round
    have each sent a few (or the server closes)."""
    deadline = time.monotonic() + timeout_s
    ws = await _connect(url, deadline)
    seen = {"subprotocol": ws.subprotocol, "ops": [], "channels": [], "messages": {}}
    by_sub: dict[int, str] = {}
    async with ws:
        while time.monotonic() < deadline:
            try:
                frame = await asyncio.wait_for(ws.recv(), deadline - time.monotonic())
            except websockets.ConnectionClosed:
                break
            if isinstance(frame, str):
                msg = json.loads(frame)
                seen["ops"].append(msg["op"])
                if msg["op"] == "advertise":
                    seen["channels"] += msg["channels"]
                    subs = []
                    for c in msg["channels"]:
                        by_sub[len(by_sub) + 1] = c["topic"]
                        subs.append({"id": len(by_sub), "channelId": c["id"]})
                    await ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
                continue
            if frame[0] != 0x01:  # messageData: opcode, subscription id, log time, payload
                continue
            sub, log_ns = struct.unpack_from("<IQ", frame, 1)
            seen["messages"].setdefault(by_sub[sub], []).append((log_ns, bytes(frame[13:])))
            if all(len(seen["messages"].get(t, [])) >= 3 for t in (TOPIC_LINK, TOPIC_ROUND)):
                break
    return seen


@pytest.mark.processes
@pytest.mark.slow
def test_a_live_run_serves_the_trace_channels_to_a_websocket_client(tmp_path, smoke_policies):
    port = _free_port()
    out = tmp_path / "run"
    proc = subprocess.Popen(
        [sys.executable, "-m", "cosim.cli", "run", SMOKE, "--no-sweep", "--episodes", "1",
         "--quiet", "--out", str(out), "--policy", str(smoke_policies / "isha1.pt"),
         "--live", str(port), "--live-wait", "60"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        seen = asyncio.run(_watch(f"ws://127.0.0.1:{port}"))
        stdout, stderr = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 0, stderr
    assert f"live view on ws://127.0.0.1:{port}" in stderr
    assert seen["subprotocol"] == "foxglove.sdk.v1"
    assert seen["ops"][:2] == ["serverInfo", "advertise"]
    # every channel of the trace, declared as the trace file declares it
    advertised = {c["topic"]: (c["schemaName"], c["schemaEncoding"], c["schema"], c["encoding"])
                  for c in seen["channels"]}
    assert advertised == {topic: (name, enc, schema.decode(), msg_enc)
                          for topic, name, enc, schema, msg_enc in channel_definitions()}
    link = json.loads(seen["messages"][TOPIC_LINK][0][1])
    assert set(link) == set(LINK_FIELDS)
    # the run held its first round for us: the live messages are the trace's, byte for byte
    trace = read_trace(out / "traces" / "episode_000.mcap", [TOPIC_ROUND])[TOPIC_ROUND]
    got = [(log_ns, json.loads(data)) for log_ns, data in seen["messages"][TOPIC_ROUND]]
    assert got == [tuple(m) for m in trace[:len(got)]]  # (log time: simulation time, message)
    assert got[0][0] == 0 and got[0][1]["round"] == 0


@pytest.mark.parametrize("extra, says", [
    (["--live", "0"], "--live: must be a TCP port 1-65535 (got '0')"),
    (["--live", "http"], "--live: must be a TCP port 1-65535 (got 'http')"),
    (["--live-wait", "5"], "--live-wait: applies to --live only"),
    (["--live-host", "127.0.0.1"], "--live-host: applies to --live only"),
    (["--live", "--live-wait", "-1"], "--live-wait: must be a number of seconds >= 0"),
    (["--live", "--no-trace"], "--live: serves the trace's channels as they are written"),
])
def test_bad_live_options_exit_2_in_one_line(tmp_path, capsys, extra, says):
    rc = main(["run", SMOKE, "--no-sweep", "--quiet", "--out", str(tmp_path / "x"), *extra])
    err = capsys.readouterr().err
    assert rc == 2 and says in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "x").exists()


def test_live_refuses_a_sweep_and_a_port_in_use(tmp_path, capsys, smoke_policies):
    assert main(["run", SMOKE, "--quiet", "--out", str(tmp_path / "x"), "--live"]) == 2
    assert "--live: serves a single run, not the cells of a sweep; add --no-sweep" in \
        capsys.readouterr().err
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        rc = main(["run", SMOKE, "--no-sweep", "--quiet", "--out", str(tmp_path / "x"),
                   "--policy", str(smoke_policies / "isha1.pt"), "--live", str(port)])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and err[-1].startswith(f"cosim run: error: --live: cannot serve on "
                                          f"127.0.0.1:{port}")
    assert not (tmp_path / "x").exists()


def test_loopback_hosts():
    from cosim.trace.live import is_loopback

    assert all(map(is_loopback, ("127.0.0.1", "localhost", "::1", "127.0.0.2")))
    assert not any(map(is_loopback, ("0.0.0.0", "192.168.1.4", "::", "example.org")))
