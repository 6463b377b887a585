"""The agent and helper nodes as state machines: typed events in, what to send out (no bytes,
no transport); then the node host that turns frames into events and back, without zenoh."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from agents.node import ActorWeights, AgentNode
from agents.node import Drop as AgentDrop
from agents.node import Event as AgentEvent
from agents.node import Send as AgentSend
from helper.node import Drop, Event, HelperNode, Send

OBS, EMBED, MSG = 4, 8, 3


def _actor(msg_dim: int = MSG, seed: int = 0) -> ActorWeights:
    rng = np.random.default_rng(seed)

    def layer(i, o):
        return (rng.normal(size=(i, o)).astype(np.float32) / np.sqrt(i),
                rng.normal(size=o).astype(np.float32) * 0.1)
    return ActorWeights(encoder=[layer(OBS, EMBED), layer(EMBED, EMBED)],
                        head=[layer(EMBED + msg_dim, 16), layer(16, 4)],
                        log_std_bounds=(-5.0, 2.0), msg_dim=msg_dim)


def _agent(ablation="perfect", msg_dim=MSG, **kw) -> AgentNode:
    return AgentNode(1, _actor(msg_dim), (msg_dim,), ablation=ablation, **kw)


def ev(kind, rnd, array=(), t=0.0, sender=0):
    return AgentEvent(kind, rnd, t, np.asarray(array, np.float32), sender)


def _obs(k):
    return np.linspace(-1, 1, OBS).astype(np.float32) * (k + 1)


def _m(k):
    return np.array([0.5, -1.0, 2.0], np.float32) * (k + 1)


# ---------------------------------------------------------------------------- agent


def test_agent_round_observation_uplink_downlink_action():
    node = _agent()
    out = node.handle(ev("observation", 0, _obs(0), t=0.5))
    assert len(out) == 1 and isinstance(out[0], AgentSend)
    ul = out[0]
    assert (ul.channel, ul.uav, ul.round, ul.t_sim_s) == ("ul", 1, 0, 0.5)
    np.testing.assert_array_equal(ul.array, node.actor.embed(_obs(0)))
    assert node.m_is_zero
    (act,) = node.handle(ev("downlink", 0, _m(0), t=0.7))
    assert (act.channel, act.round, act.t_sim_s) == ("act", 0, 0.7)
    np.testing.assert_array_equal(act.array, node.actor.act(ul.array, _m(0)))
    assert not node.m_is_zero
    # the same downlink again, or a DL_END after acting: nothing more to do
    assert node.handle(ev("downlink", 0, _m(0))) == [AgentDrop("late")]
    assert node.handle(ev("dl_end", 0)) == []


def test_agent_acts_on_dl_end_with_the_message_it_holds():
    node = _agent()
    node.handle(ev("observation", 0, _obs(0)))
    node.handle(ev("downlink", 0, _m(0)))
    (ul,) = node.handle(ev("observation", 1, _obs(1)))
    assert node.handle(ev("dl_end", 0)) == [AgentDrop("late")]  # not the round in progress
    (act,) = node.handle(ev("dl_end", 1, t=1.5))
    np.testing.assert_array_equal(act.array, node.actor.act(ul.array, _m(0)))
    assert act.t_sim_s == 1.5


def test_agent_refuses_malformed_and_late_events():
    node = _agent()
    assert node.handle(ev("observation", 0, np.zeros(OBS + 1))) == [AgentDrop("shape")]
    assert node.handle(ev("uplink", 0, np.zeros(EMBED))) == [AgentDrop("kind")]
    assert node.handle(ev("dl_end", 0, np.zeros(1))) == [AgentDrop("shape")]
    node.handle(ev("observation", 3, _obs(0)))
    assert node.handle(ev("observation", 3, _obs(0))) == [AgentDrop("late")]
    assert node.handle(ev("downlink", 2, _m(0))) == [AgentDrop("late")]
    assert node.handle(ev("downlink", 3, np.zeros(MSG + 1))) == [AgentDrop("shape")]
    assert node.round == 3 and node.m_is_zero


def test_a_forged_observation_costs_the_agent_one_round_not_the_episode():
    """The orchestrator's latest observation starts the round: a forged far-future one is
    answered (the orchestrator drops that uplink: not the round in progress), and the next
    real observation brings the agent back in step."""
    node = _agent()
    node.handle(ev("observation", 3, _obs(0)))
    forged = node.handle(ev("observation", 10**6, _obs(1)))
    assert [s.round for s in forged] == [10**6]
    assert node.handle(ev("downlink", 3, _m(0))) == [AgentDrop("late")]  # that round is lost
    out = node.handle(ev("observation", 4, _obs(0)))
    assert node.round == 4 and [(s.channel, s.round) for s in out] == [("ul", 4)]
    act = node.handle(ev("downlink", 4, _m(0)))
    assert [(s.channel, s.round) for s in act] == [("act", 4)]


def test_agent_ablations_change_what_the_head_reads():
    reads = {}
    for ablation in ("perfect", "zero", "frozen", "shuffled"):
        node = _agent(ablation)
        acts = []
        for k in range(3):
            (ul,) = node.handle(ev("observation", k, _obs(k)))
            (act,) = node.handle(ev("downlink", k, _m(k)))
            acts.append((ul.array, act.array, node.head_message().copy()))
        reads[ablation] = acts
    for k in range(3):
        x, _, _ = reads["perfect"][k]
        want = {"perfect": _m(k), "shuffled": _m(k), "zero": np.zeros(MSG), "frozen": _m(0)}
        for ablation, m in want.items():
            _, action, read = reads[ablation][k]
            np.testing.assert_array_equal(read, m)
            np.testing.assert_array_equal(action, _actor().act(x, m))


def test_agent_without_a_radio_acts_on_its_observation():
    node = _agent(msg_dim=0)
    (act,) = node.handle(ev("observation", 0, _obs(0)))
    assert act.channel == "act"
    assert node.handle(ev("downlink", 0, np.zeros(0))) == [AgentDrop("late")]


def test_agent_reset_and_shutdown():
    node = _agent()
    node.handle(ev("observation", 4, _obs(0)))
    node.handle(ev("downlink", 4, _m(0)))
    assert node.handle(ev("reset", 0)) == [] and node.round == -1 and node.m_is_zero
    assert node.handle(ev("observation", 0, _obs(0)))[0].channel == "ul"
    assert not node.stopped and node.handle(ev("shutdown", 0)) == [] and node.stopped


def test_shared_parameters_give_every_agent_one_read_only_copy_never_a_stale_one():
    import copy

    from cosim.policy import Policy

    policy = Policy.fresh("isha1", 6, seed=0, share_parameters=True)
    a, b = (ActorWeights.from_agents(policy.agents, n) for n in (0, 5))
    pairs = zip(a.head + a.encoder, b.head + b.encoder, strict=True)
    assert all(wa is wb and ba is bb for (wa, ba), (wb, bb) in pairs)
    assert not a.head[0][0].flags.writeable  # shared between nodes: nobody may write it
    obs, m = np.ones(a.obs_dim, np.float32), np.ones(a.msg_dim, np.float32)
    before = a.act(a.embed(obs), m)
    layer = policy.agents.policy.head.layers[0]
    with torch.no_grad():
        layer.weight.mul_(3.0)  # trained on in place
    c = ActorWeights.from_agents(policy.agents, 0)
    np.testing.assert_array_equal(c.head[0][0], 3.0 * a.head[0][0])
    assert not np.array_equal(c.act(c.embed(obs), m), before)
    twin = copy.deepcopy(policy.agents)  # a copy's tensors start their version count anew
    with torch.no_grad():
        twin.policy.head.layers[0].weight.copy_(twin.policy.head.layers[0].weight * 2.0)
    np.testing.assert_array_equal(ActorWeights.from_agents(twin, 0).head[0][0],
                                  2.0 * c.head[0][0])
    # per-agent parameters stay each agent's own
    own = Policy.fresh("isha1", 3, seed=0)
    x, y = (ActorWeights.from_agents(own.agents, n) for n in (0, 1))
    assert not np.array_equal(x.head[0][0], y.head[0][0])


def test_stochastic_agents_draw_from_their_own_seed():
    a, b = _agent(deterministic=False, seed=5), _agent(deterministic=False, seed=5)
    for node in (a, b):
        node.handle(ev("observation", 0, _obs(0)))
    (ua,), (ub,) = a.handle(ev("downlink", 0, _m(0))), b.handle(ev("downlink", 0, _m(0)))
    np.testing.assert_array_equal(ua.array, ub.array)


# ---------------------------------------------------------------------------- helper


def _first_k(x, flying):
    """A message function: m^n = the first MSG entries of x^n, scores (N, 1, N) uniform."""
    n = x.shape[0]
    return x[:, :MSG] * flying[:, None], torch.full((n, 1, n), 1.0 / n)


class Clock:
    t = 0.0

    def __call__(self):
        return self.t


def _helper(**kw) -> HelperNode:
    return HelperNode(3, _first_k, (MSG,), embed_dim=EMBED, **kw)


def hev(kind, rnd, array=(), t=0.0, sender=0):
    return Event(kind, rnd, t, np.asarray(array, np.float32), sender)


def _x(n):
    return np.arange(EMBED, dtype=np.float32) + 10 * n


def test_helper_computes_every_flying_message_once_the_uplink_phase_ends():
    node = _helper(send_attention=True)
    for n in range(3):
        assert node.handle(hev("uplink", 0, _x(n), sender=n)) == []
    masks = np.array([[1, 1, 0], [1, 1, 0]], np.float32)  # UAV 2 landed
    out = node.handle(hev("ul_end", 0, masks, t=0.4))
    assert [(s.channel, s.uav, s.round, s.t_sim_s) for s in out] == [
        ("dl", 0, 0, 0.4), ("dl", 1, 0, 0.4), ("att", None, 0, 0.4)]
    np.testing.assert_array_equal(out[1].array, _x(1)[:MSG])
    assert out[2].array.shape == (3, 1, 3)
    assert node.handle(hev("reset", 0, [0.0])) == [] and not node.send_attention


def test_helper_waits_for_announced_uplinks_then_for_its_clock():
    clock = Clock()
    node = _helper(clock=clock, wait_s=0.5)
    node.handle(hev("uplink", 0, _x(0), sender=0))
    # UL_END overtook UAV 1's uplink: wait for it
    assert node.handle(hev("ul_end", 0, np.ones(3) * [1, 1, 0])) == [] and node.waiting
    out = node.handle(hev("uplink", 0, _x(1), sender=1))
    assert [s.uav for s in out] == [0, 1, 2] and not node.waiting
    # round 1: UAV 0's announced uplink never comes; poll computes once wait_s passed
    assert node.handle(hev("ul_end", 1, [1, 0, 0])) == []
    clock.t = 0.4
    assert node.poll() == []
    clock.t = 0.6
    out = node.poll()
    assert [s.uav for s in out] == [0, 1, 2] and node.missing == 1
    np.testing.assert_array_equal(out[0].array, _x(0)[:MSG])  # the stale copy it holds


def test_helper_refuses_malformed_and_late_events():
    node = _helper()
    assert node.handle(hev("uplink", 0, np.zeros(EMBED + 1))) == [Drop("shape")]
    assert node.handle(hev("downlink", 0, np.zeros(MSG))) == [Drop("kind")]
    assert node.handle(hev("ul_end", 0, np.zeros(4))) == [Drop("shape")]
    node.handle(hev("uplink", 0, _x(0), sender=0))
    assert isinstance(node.handle(hev("ul_end", 0, [1, 0, 0]))[0], Send)
    assert node.handle(hev("uplink", 0, _x(1), sender=1)) == [Drop("late")]
    assert node.handle(hev("ul_end", 0, [1, 0, 0])) == [Drop("late")]
    assert isinstance(node.handle(hev("ul_end", 1, [0, 0, 0]))[0], Send)


def test_a_forged_uplink_or_ul_end_costs_the_helper_at_most_one_round():
    node = _helper()
    # a far-future uplink is early: it must not hold UAV 0's slot against its real ones
    assert node.handle(hev("uplink", 10**6, _x(1), sender=0)) == [Drop("early")]
    node.handle(hev("uplink", 0, _x(0), sender=0))
    node.handle(hev("ul_end", 0, [1, 0, 0]))
    np.testing.assert_array_equal(node.x[0], _x(0))
    # a forged far-future UL_END is computed (the orchestrator drops those downlinks) ...
    assert {s.round for s in node.handle(hev("ul_end", 10**6, [0, 0, 0]))} == {10**6}
    assert node.handle(hev("uplink", 1, _x(2), sender=0)) == [Drop("late")]  # round 1 lost
    # ... and the next real one brings the helper back: round 2 is taken as usual
    assert {s.round for s in node.handle(hev("ul_end", 1, [0, 0, 0]))} == {1}
    assert node.handle(hev("uplink", 2, _x(2), sender=0)) == []
    assert {s.round for s in node.handle(hev("ul_end", 2, [1, 0, 0]))} == {2}
    np.testing.assert_array_equal(node.x[0], _x(2))


# ---------------------------------------------------------------------------- the node host


def _hosted_agent(dtype="float32"):
    from cosim.net.host import NodeHost, agent_wiring
    from cosim.net.keys import Keys

    sent = []
    keys = Keys("nodes")
    host = NodeHost(_agent(), agent_wiring(keys, 1, 3),
                    lambda ch, data, uav=None: sent.append((ch, uav, data)), dtype=dtype)
    return host, keys, sent


def test_node_host_decodes_once_and_encodes_what_the_node_returns():
    from cosim.net import wire

    host, keys, sent = _hosted_agent("float16")
    frame = wire.encode(_obs(0), kind=wire.Kind.OBSERVATION, sender=wire.EMULATOR, receiver=1,
                        round=0, t_sim_s=0.25)
    host.receive("ctl", keys.agent_ctl(1), frame)
    ((ch, uav, data),) = sent
    msg = wire.decode(data, expect_kind=wire.Kind.UPLINK, expect_shape=(EMBED,))
    assert (ch, uav, msg.sender, msg.receiver, msg.round, msg.t_sim_s, msg.dtype) == (
        "ul", 1, 1, wire.HELPER, 0, 0.25, "float16")
    sent.clear()
    dl = wire.encode(_m(0), kind=wire.Kind.DOWNLINK, sender=wire.HELPER, receiver=1, round=0,
                     t_sim_s=0.5, dtype="int8")
    host.receive("dl", keys.dl_rx(1), dl)
    ((ch, uav, data),) = sent
    msg = wire.decode(data, expect_kind=wire.Kind.ACTION, expect_shape=(2,))
    assert (ch, msg.receiver, msg.dtype) == ("act", wire.EMULATOR, "float32")


@pytest.mark.parametrize("case, reason", [
    ("garbage", "magic"), ("crc", "crc"), ("kind", "kind"), ("address", "address"),
    ("channel", "channel"), ("shape", "shape"), ("late", "late")])
def test_node_host_reports_every_refused_frame(case, reason):
    from cosim.net import wire

    host, keys, sent = _hosted_agent()
    K, E = wire.Kind, wire.EMULATOR
    good = wire.encode(_obs(0), kind=K.OBSERVATION, sender=E, receiver=1, round=0, t_sim_s=0.0)
    channel, frame = {
        "garbage": ("ctl", b"\x00garbage"),
        "crc": ("ctl", good[:-1] + bytes([good[-1] ^ 0xFF])),
        "kind": ("ctl", wire.encode(_m(0), kind=K.DOWNLINK, sender=E, receiver=1, round=0,
                                    t_sim_s=0.0)),
        "address": ("ctl", wire.encode(_obs(0), kind=K.OBSERVATION, sender=E, receiver=2,
                                       round=0, t_sim_s=0.0)),
        "channel": ("ul", good),
        "shape": ("ctl", wire.encode(np.zeros(7), kind=K.OBSERVATION, sender=E, receiver=1,
                                     round=0, t_sim_s=0.0)),
        "late": ("dl", wire.encode(_m(0), kind=K.DOWNLINK, sender=wire.HELPER, receiver=1,
                                   round=5, t_sim_s=0.0)),
    }[case]
    host.receive(channel, "some/key", frame)
    ((ch, uav, data),) = sent
    report = json.loads(data)
    assert (ch, uav) == ("drop", 1)
    assert report == {"node": "uav1", "key": "some/key", "reason": reason,
                      "bytes": len(frame), "round": -1}
    assert host.drops == {reason: 1}
