"""Communication that matters: the crossing start, causal (per-UAV) action switching, contacts
on sub-steps, silent landed UAVs in every message function, the `none` baseline, shared
parameters, and the message ablations of `cosim evaluate` with their intervals.

Mechanism tests: each ablates an input and checks that the output moves (or provably cannot).
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from agents.networks import SACAgents
from agents.spaces import ACT_DIM
from agents.stacked import StackedLinear
from cosim import scenario as scn_mod
from cosim.jobs.evaluate import paired_differences, rollout, summary_with_intervals
from cosim.jobs.train import train
from cosim.plant.world import World
from cosim.policy import Policy
from cosim.scenario import RewardConfig, StartConfig, WindConfig, WorldConfig
from helper import HelperBank
from helper.batched import StackedMessages

ROOT = Path(__file__).resolve().parents[1]
CROSSING = ROOT / "scenarios" / "crossing.yaml"
NO_WIND = WindConfig(model="none")


def gen(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def crossing_params(n=8, **kw) -> WorldConfig:
    start = StartConfig(mode="crossing", crossing_center_m=(500.0, 500.0), crossing_radius_m=250,
                        crossing_radius_jitter_m=50, crossing_angle_jitter=0.8)
    kw.setdefault("wind", NO_WIND)
    return WorldConfig(num_uavs=n, start=start, max_speed_mps=50, max_accel_mps2=25,
                       observe_position=True, horizon_s=25, **kw)


# ------------------------------------------------------------------------------ crossing start
def test_crossing_starts_are_antipodal_on_the_jittered_circle_in_random_slots():
    w = World(crossing_params(), n_envs=400)
    obs = w.reset(gen(0))
    c = torch.tensor([500.0, 500.0])
    p, g = w.position, w.destination
    assert torch.allclose(p + g, 2 * c.expand_as(p), atol=1e-3)  # antipodal through the centre
    r = torch.linalg.vector_norm(p - c, dim=-1)
    assert float(r.min()) >= 200 - 1e-3 and float(r.max()) <= 300 + 1e-3
    # the slot a UAV index gets is random: UAV 1's angle relative to UAV 0 is spread over
    # every slot, not fixed at 45 degrees
    rel = torch.atan2(p[:, 1, 1] - 500, p[:, 1, 0] - 500) - torch.atan2(
        p[:, 0, 1] - 500, p[:, 0, 0] - 500)
    slots = torch.round((rel % (2 * math.pi)) / (2 * math.pi / 8)).long() % 8
    counts = torch.bincount(slots, minlength=8)
    assert int((counts > 0).sum()) >= 7 and int(counts.max()) < 0.3 * 400
    # observation: offset to its own destination, velocity, own position (6 entries)
    assert obs.shape == (400, 8, 6)
    assert torch.allclose(obs[..., :2], (p - g) / 1000.0)
    assert torch.allclose(obs[..., 4:], (p - c) / 1000.0)
    # deterministic for a seed
    w2 = World(crossing_params(), n_envs=400)
    w2.reset(gen(0))
    assert torch.equal(w2.position, p) and torch.equal(w2.destination, g)


def test_destination_jitter_turns_the_routes_into_off_centre_chords():
    base = crossing_params()
    jittered = base.model_copy(update={"start": base.start.model_copy(
        update={"crossing_destination_jitter": 0.5})})
    w0, w1 = World(base, n_envs=400), World(jittered, n_envs=400)
    w0.reset(gen(3))
    w1.reset(gen(3))
    c = torch.tensor([500.0, 500.0])
    # the starts are drawn as without the jitter (its uniforms come after theirs); only the
    # configurations redrawn for crowding differ
    same = (w0.position == w1.position).all(-1).all(-1)
    assert float(same.float().mean()) > 0.8
    p, g = w1.position, w1.destination
    # same radius, angle off the antipodal one by at most 45 degrees, and really spread
    assert torch.allclose(torch.linalg.vector_norm(g - c, dim=-1),
                          torch.linalg.vector_norm(p - c, dim=-1), atol=1e-3)
    off = torch.atan2(g[..., 1] - 500, g[..., 0] - 500) - torch.atan2(
        c[1] - p[..., 1], c[0] - p[..., 0])
    off = (off + math.pi) % (2 * math.pi) - math.pi
    assert float(off.abs().max()) <= math.pi / 4 + 1e-4
    assert float(off.abs().mean()) > math.pi / 16
    # the routes no longer all pass through the centre
    chord_gap = torch.abs((g - p)[..., 0] * (p - c)[..., 1] - (g - p)[..., 1] * (p - c)[..., 0]
                          ) / torch.linalg.vector_norm(g - p, dim=-1)
    assert float(chord_gap.median()) > 20.0
    pair = torch.linalg.vector_norm(g[:, :, None] - g[:, None], dim=-1)
    assert float((pair + 1e9 * torch.eye(8)).min()) >= base.start.min_separation_m


def test_each_uav_arrives_at_its_own_destination():
    w = World(crossing_params(n=4), n_envs=3)
    w.reset(gen(1))
    while not bool(w.done.all()):
        d = w.destination - w.position
        w.step(d / torch.linalg.vector_norm(d, dim=-1, keepdim=True), 0.1)
    assert bool(w.arrived.all())
    # frozen on its own arrival circle, not at a common destination
    dist = torch.linalg.vector_norm(w.position - w.destination, dim=-1)
    assert float(dist.max()) <= 20.0 + 1e-3


def test_crossing_circle_outside_the_area_is_refused():
    with pytest.raises(scn_mod.ScenarioError, match="world.start.crossing_center_m"):
        scn_mod.load(CROSSING, ["world.start.crossing_center_m=[100, 500]"])


# ------------------------------------------------------------------------------ causal switching
def test_action_switch_inside_the_interval_equals_holding_the_old_action_until_then():
    """No wind, no speed limit reached: the piecewise-constant acceleration is integrated
    exactly, so one 1 s step switching at 0.35 s equals a 0.35 s step of the old action and a
    0.65 s step of the new one; a UAV switching at 0 takes the new action for the whole step."""
    prm = WorldConfig(num_uavs=2, wind=NO_WIND, max_speed_mps=100.0, max_accel_mps2=5.0,
                      horizon_s=100.0)
    start = torch.tensor([[[100.0, 100.0], [600.0, 600.0]]], dtype=torch.float64)
    old = torch.tensor([[[1.0, 0.0], [0.0, 1.0]]], dtype=torch.float64)
    new = torch.tensor([[[0.0, 1.0], [-1.0, 0.0]]], dtype=torch.float64)
    a = World(prm, dtype=torch.float64)
    a.reset(positions=start)
    a.step(old, 1.0)  # now holding `old`
    a.step(new, 1.0, switch_s=torch.tensor([[0.35, 0.0]]))
    b = World(prm, dtype=torch.float64)
    b.reset(positions=start)
    b.step(old, 1.0)
    b.step(old, 0.35)
    b2 = World(prm, dtype=torch.float64)
    b2.reset(positions=start)
    b2.step(old, 1.0)
    b2.step(new, 1.0)
    b.step(new, 0.65)
    assert torch.allclose(a.position[0, 0], b.position[0, 0], atol=1e-9)
    assert torch.allclose(a.velocity[0, 0], b.velocity[0, 0], atol=1e-9)
    assert torch.allclose(a.position[0, 1], b2.position[0, 1], atol=1e-9)
    # the switch moved the trajectory (mechanism: a late action is a different flight)
    assert float(torch.linalg.vector_norm(a.position[0, 0] - b2.position[0, 0])) > 0.1
    assert torch.equal(a.action, new)


def test_switch_at_zero_is_bit_identical_to_no_switch():
    prm = crossing_params(n=4, wind=WindConfig(model="gaussian", std_mps=1.0))
    a, b = World(prm, n_envs=2), World(prm, n_envs=2)
    a.reset(gen(3))
    b.reset(gen(3))
    act = torch.rand(2, 4, ACT_DIM, generator=gen(4)) * 2 - 1
    for _ in range(5):
        a.step(act, 0.8)
        b.step(act, 0.8, switch_s=torch.zeros(2, 4))
    assert torch.equal(a.position, b.position)


# ------------------------------------------------------------------------------ sub-step contacts
def test_a_contact_inside_a_long_round_is_seen_on_the_sub_steps():
    """Two UAVs pass each other head on at 20 m/s relative speed inside one 2 s round; they are
    20 m apart at both round ends, so an end-of-round sample would see nothing."""
    prm = WorldConfig(num_uavs=2, wind=NO_WIND, max_speed_mps=20.0, max_accel_mps2=1e-6,
                      horizon_s=100.0, collision_radius_m=5.0, destination_m=(0.0, 0.0))
    w = World(prm, dtype=torch.float64)
    w.reset(positions=torch.tensor([[[490.0, 500.0], [510.0, 500.0]]]),
            velocities=torch.tensor([[[10.0, 0.0], [-10.0, 0.0]]]))
    _, _, info = w.step(torch.zeros(1, 2, 2), 2.0)
    m = w.metrics()
    assert int(info["collision_onsets"][0]) == 1 and int(m["collision_events"][0]) == 1
    # distance |20 - 20 t| < 5 for 0.75 < t < 1.25: sub-step ends 0.8 ... 1.2 (5 of 20)
    assert m["risk_hits"].tolist() == [[5, 5]] and m["risk_samples"].tolist() == [[20, 20]]


def test_collision_penalty_ramps_inside_the_safety_radius():
    rw = RewardConfig(collision_weight=0.0, collision_penalty=10.0, safety_radius_m=30.0,
                      distance_unit_m=20.0)
    prm = WorldConfig(num_uavs=2, wind=NO_WIND, reward=rw, horizon_s=100.0)
    w = World(prm, dtype=torch.float64)
    w.reset(positions=torch.tensor([[[500.0, 500.0], [515.0, 500.0]]]))
    _, r, info = w.step(torch.zeros(1, 2, 2), 0.1)
    assert torch.allclose(info["r_minus"], torch.full((1, 2), -10.0 * (1 - 15 / 30),
                                                      dtype=torch.float64))


def test_progress_reward_pays_the_distance_gained_and_nothing_for_hovering():
    """rp = progress_weight * (distance gained this step) / distance_unit_m, on top of r+; a
    hovering UAV earns exactly the paper's r+, and with the weight at 0 nothing changes."""
    def one_step(weight, velocity):
        rw = RewardConfig(collision_weight=0.0, distance_unit_m=20.0, progress_weight=weight)
        w = World(WorldConfig(num_uavs=2, wind=NO_WIND, reward=rw, destination_m=(0.0, 0.0),
                              horizon_s=100.0), dtype=torch.float64)
        w.reset(positions=torch.tensor([[[300.0, 0.0], [0.0, 400.0]]]),
                velocities=torch.tensor([[[-velocity, 0.0], [0.0, 0.0]]]))
        _, r, info = w.step(torch.zeros(1, 2, 2), 0.5)
        return r[0], info["r_plus"][0]
    paper, _ = one_step(0.0, 10.0)
    r, r_plus = one_step(8.0, 10.0)
    # UAV 0 flew 5 m closer (10 m/s for 0.5 s): 8 * 5 / 20 = 2 more than the paper's reward
    assert torch.allclose(r - paper, torch.tensor([2.0, 0.0], dtype=torch.float64))
    assert torch.allclose(r_plus, r)  # rp counts as a goal term, not as a cost
    # UAV 1 hovered: exactly the paper's r+ = (400 / 20) ** -0.5
    assert math.isclose(float(r[1]), (400 / 20) ** -0.5, rel_tol=1e-12)


# ------------------------------------------------------------------------------ silent landed
@pytest.mark.parametrize("method", ["vanilla", "mha3", "isha3", "isha1"])
def test_a_landed_uav_enters_nobodys_message(method):
    """Changing a landed UAV's embedding changes no message; the batched (training) path gives
    the same messages as the module, slot by slot, with the mask."""
    torch.manual_seed(0)
    bank = HelperBank(method, 5)
    x = torch.randn(7, 5, 63)
    flying = torch.ones(7, 5, dtype=torch.bool)
    flying[:, 2] = False
    flying[3, :4] = False  # sample 3: only UAV 4 flies (nothing to attend: zeros, no NaN)
    m, _ = bank("policy", x, flying)
    x2 = x.clone()
    x2[:, 2] += 5.0 * torch.randn(7, 63)
    m2, _ = bank("policy", x2, flying)
    # every flying UAV's message is unchanged (the landed one's own message goes nowhere)
    assert torch.allclose(m[flying], m2[flying], atol=1e-6)
    assert torch.isfinite(m).all()
    m_all, _ = bank("policy", x2)  # without the mask the landed UAV does count
    assert not torch.allclose(m_all[flying], m2[flying], atol=1e-4)
    batched = StackedMessages(bank)
    xa = x.transpose(0, 1).contiguous()  # agent-major (N, B, D)
    mb = batched(("policy",), xa, (False,), flying.transpose(0, 1))
    assert torch.allclose(mb.transpose(0, 1)[flying], m[flying], atol=1e-5)


def test_masked_attention_has_finite_gradients_when_nothing_is_left():
    torch.manual_seed(1)
    bank = HelperBank("isha3", 4)
    x = torch.randn(4, 6, 63, requires_grad=True)  # agent-major (N, B, D)
    flying = torch.zeros(4, 6, dtype=torch.bool)
    flying[0] = True  # only agent 0 flies in every sample
    out = StackedMessages(bank)(("policy", "v"), torch.cat((x, x)), (False, False), flying)
    out.square().sum().backward()
    assert torch.isfinite(x.grad).all()
    assert all(torch.isfinite(p.grad).all() for p in bank.parameters() if p.grad is not None)


# ------------------------------------------------------------------------------ none, sharing
def test_none_has_no_message_and_no_helper_parameters():
    pol = Policy.fresh("none", 4)
    assert pol.helper.message_dim == 0 and pol.helper.param_count() == 0
    x = pol.agents.actor_embed(torch.randn(3, 4, 4))
    m, scores = pol.helper("policy", x)
    assert m.shape == (3, 4, 0) and scores is None


def test_shared_layer_is_one_linear_map_for_every_agent_and_any_n():
    layer = StackedLinear(4, 6, 5, shared=True)
    assert layer.weight.shape == (1, 6, 5)
    x = torch.randn(3, 7, 6)  # 7 agents: a shared layer takes any N
    ref = x @ layer.weight[0] + layer.bias[0, 0]
    assert torch.allclose(layer(x), ref, atol=1e-6)


def test_shared_policy_roundtrip_and_flies_another_n(tmp_path):
    pol = Policy.fresh("isha1", 8, obs_dim=6, share_parameters=True)
    pol.save(tmp_path / "p.pt")
    back = Policy.load(tmp_path / "p.pt")
    assert back.agents.shared and back.agents.obs_dim == 6
    obs = torch.randn(2, 8, 6)
    assert torch.equal(back.agents.actor_embed(obs), pol.agents.actor_embed(obs))
    x16 = back.agents.actor_embed(torch.randn(2, 16, 6))
    assert x16.shape == (2, 16, 63)
    per_agent = SACAgents(8, 21, 6).param_count_per_agent()["total"]
    assert back.agents.param_count_per_agent()["total"] == per_agent


# ------------------------------------------------------------------------------ evaluation
def _small_crossing(*extra: str) -> scn_mod.Scenario:
    return scn_mod.load(CROSSING, ["world.num_uavs=4", "world.horizon_s=6", *extra])


@pytest.mark.slow
def test_ablations_move_the_actions_of_a_policy_that_reads_its_message():
    scn = _small_crossing()
    pol = Policy.fresh("mha3", 4, seed=3, obs_dim=6, share_parameters=True)
    runs = {m: rollout(scn, pol, episodes=6, messages=m) for m in
            ("perfect", "zero", "frozen", "shuffled")}
    ref = runs["perfect"]["final_position_m"]
    for m in ("zero", "frozen", "shuffled"):  # a random head reads m: the flight changes
        moved = torch.linalg.vector_norm(runs[m]["final_position_m"] - ref, dim=-1)
        assert float(moved.max()) > 0.01, m
    again = rollout(scn, pol, episodes=6, messages="shuffled")
    assert torch.equal(again["final_position_m"], runs["shuffled"]["final_position_m"])


def test_ablations_cannot_move_the_none_baseline():
    scn = _small_crossing()
    pol = Policy.fresh("none", 4, seed=3, obs_dim=6, share_parameters=True)
    a = rollout(scn, pol, episodes=4, messages="perfect")
    b = rollout(scn, pol, episodes=4, messages="zero")
    assert torch.equal(a["final_position_m"], b["final_position_m"])


def test_intervals_respect_the_unit_interval_and_pairing_with_itself_is_zero():
    scn = _small_crossing()
    pol = Policy.fresh("vanilla", 4, seed=1, obs_dim=6)
    m = rollout(scn, pol, episodes=8)
    s = summary_with_intervals(m)
    for key in ("collision_risk", "arrived_fraction"):
        lo, hi = s[f"{key}_ci95"]
        assert 0.0 <= lo <= s[key] <= hi <= 1.0, key
    d = paired_differences(m, m)
    assert d["collision_risk"] == 0.0 and d["collision_risk_ci95"] == [0.0, 0.0]


@pytest.mark.processes
@pytest.mark.slow
def test_cli_evaluate_messages_compare_json(tmp_path):
    pol = Policy.fresh("isha1", 4, seed=2, obs_dim=6, share_parameters=True)
    pol.save(tmp_path / "p.pt")
    out = subprocess.run(
        [sys.executable, "-m", "cosim.cli", "evaluate", str(CROSSING), "--method", "isha1",
         "--policy", str(tmp_path / "p.pt"), "--episodes", "4", "--messages", "zero",
         "--compare", "perfect", "--json", "--set", "world.num_uavs=4",
         "--set", "world.horizon_s=5"],
        capture_output=True, text=True, timeout=300, cwd=ROOT,
    )
    assert out.returncode == 0, out.stderr
    res = json.loads(out.stdout)
    assert res["messages"] == "zero" and res["paired"]["against"] == "perfect"
    for key in ("collision_risk_ci95", "travel_time_mean_ci95", "arrived_fraction_ci95"):
        assert len(res[key]) == 2 and res[key][0] <= res[key][1]
    assert "collision_risk_ci95" in res["paired"]


@pytest.mark.processes
@pytest.mark.slow
def test_time_budget_stops_cleanly_with_a_policy(tmp_path):
    scn = _small_crossing("training.n_envs=2", "training.warmup_steps=50",
                          "training.batch_size=16", "training.validation_episodes=0",
                          "training.checkpoint_every=1000")
    summary = train(scn, "none", tmp_path, episodes=10_000, threads=1, progress=False,
                    command=["test"], time_budget_min=0.05)
    assert summary["stopped_by"] == "time budget" and summary["episodes"] < 10_000
    assert (tmp_path / "policy.pt").exists() and (tmp_path / "checkpoint.pt").exists()
    assert 3.0 <= summary["wall_s"] < 30.0
