"""Tests of the UAV world (cosim.plant: world, kinematics, wind, starts, reward, metrics), the
world section of the scenario it takes, and the PettingZoo adapter (cosim.plant.pettingzoo)."""

from __future__ import annotations

import math
from pathlib import Path
from typing import get_args

import numpy as np
import pydantic
import pytest
import torch

from agents.spaces import ACT_DIM, OBS_DIM
from cosim import scenario as S
from cosim.errors import UserError
from cosim.plant.metrics import summarize
from cosim.plant.starts import START_MODES
from cosim.plant.wind import (
    WIND_MODELS,
    gaussian_displacement_variance,
    ou_coefficients,
    ou_displacement_variance,
)
from cosim.plant.world import World
from cosim.scenario import RewardConfig, StartConfig, WindConfig, WorldConfig

ROOT = Path(__file__).resolve().parents[1]
NO_WIND = WindConfig(model="none")


def make(n=2, e=1, dtype=torch.float32, **kw):
    kw.setdefault("wind", NO_WIND)
    cfg = WorldConfig(num_uavs=n, **kw)
    return World(cfg, n_envs=e, dtype=dtype)


def changed(cfg: WorldConfig, **kw) -> WorldConfig:
    """``cfg`` with some keys replaced, validated again."""
    return WorldConfig.model_validate({**cfg.model_dump(), **kw})


def zeros_action(w: World) -> torch.Tensor:
    return torch.zeros(w.n_envs, w.n_uavs, ACT_DIM, dtype=w.dtype)


def gen(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


# ------------------------------------------------------------------------------ wind / drift
def test_zero_action_no_wind_is_exactly_stationary():
    w = make(n=3, e=2)
    obs0 = w.reset(gen(0)).clone()
    p0 = w.position.clone()
    for dt in (0.1, 1.0, 1.3, 0.05):
        obs, r, info = w.step(zeros_action(w), dt)
    assert torch.equal(w.position, p0)
    assert torch.equal(w.velocity, torch.zeros_like(w.velocity))
    assert torch.equal(obs, obs0)


@pytest.mark.parametrize("dts", [[2.0], [0.1] * 20, [0.7, 1.3]])
def test_gaussian_wind_drift_matches_std_whatever_the_interval(dts):
    std = 2.0
    e = 3000  # x 2 UAVs x 2 axes: 12000 samples
    w = make(n=2, e=e, wind=WindConfig(model="gaussian", std_mps=std))
    start = torch.full((e, 2, 2), 500.0)
    w.reset(gen(1), positions=start)
    for dt in dts:
        w.step(zeros_action(w), dt)
    disp = (w.position - start).reshape(-1).double()
    expected = math.sqrt(gaussian_displacement_variance(sum(dts), std))  # std*sqrt(T*0.1 s)
    assert expected == pytest.approx(std * math.sqrt(2.0 * 0.1))
    n = disp.numel()
    assert disp.std().item() == pytest.approx(expected, rel=0.04)  # 4 % ~ 4.4 sigma at n=12000
    assert abs(disp.mean().item()) < 5 * expected / math.sqrt(n)
    # the wind moves the UAV, it does not change its own (air-relative) velocity
    assert torch.equal(w.velocity, torch.zeros_like(w.velocity))


@pytest.mark.parametrize("dts", [[3.0], [0.1] * 30, [1.3, 1.7]])
def test_ou_wind_drift_matches_theory_whatever_the_interval(dts):
    std, tau = 1.5, 2.0
    e = 3000  # x 2 UAVs x 2 axes: 12000 samples
    w = make(n=2, e=e, wind=WindConfig(model="ou", std_mps=std, tau_s=tau))
    start = torch.full((e, 2, 2), 500.0)
    w.reset(gen(2), positions=start)
    assert w.wind_mps.std().item() == pytest.approx(std, rel=0.04)  # stationary start
    for dt in dts:
        w.step(zeros_action(w), dt)
    disp = (w.position - start).reshape(-1).double()
    expected = math.sqrt(ou_displacement_variance(3.0, tau, std))
    assert disp.std().item() == pytest.approx(expected, rel=0.04)
    assert w.wind_mps.std().item() == pytest.approx(std, rel=0.04)  # still stationary


def test_ou_coefficients_small_step_limit_and_consistency():
    # integrated OU over a tiny step ~ w0*h, conditional variance ~ 2 s^2 h^3/(3 tau) - ...
    c = ou_coefficients(1e-4, 5.0, 1.0)
    assert c.decay == pytest.approx(math.exp(-1e-4 / 5.0), rel=1e-15)
    assert c.gain == pytest.approx(1e-4, rel=1e-4)
    assert c.s_x >= 0.0
    # composing two half steps gives the one-step variance of the displacement (stationary w0)
    for h, tau in ((0.1, 5.0), (1.0, 0.5), (2.0, 2.0)):
        total = ou_displacement_variance(h, tau, 1.0)
        c = ou_coefficients(h, tau, 1.0)
        # Var(X) = gain^2 Var(w0) + x_on_w^2 s_w^2 + s_x^2 with Var(w0) = 1
        assert c.gain**2 + (c.x_on_w * c.s_w) ** 2 + c.s_x**2 == pytest.approx(total, rel=1e-9)


# ------------------------------------------------------------------------------ reward
def test_reward_matches_hand_computation_two_uavs():
    """Destination (0, 0); UAV 0 at (0, 100), UAV 1 at (0, 64); they are 36 m apart. N = 2.

    r+_0 = min(100^-0.5, 1) = 0.1        r+_1 = 64^-0.5 = 0.125
    r-_0 = r-_1 = -(1 / 2) * 36^-0.5 = -1/12
    r_0 = 0.1 - 1/12 = 0.0166...         r_1 = 0.125 - 1/12 = 0.04166...
    """
    pos = torch.tensor([[[0.0, 100.0], [0.0, 64.0]]])
    w = make(n=2)
    w.reset(positions=pos)
    _, r, info = w.step(zeros_action(w), 0.1)  # zero action, zero velocity: nothing moves
    assert torch.allclose(info["r_plus"], torch.tensor([[0.1, 0.125]]))
    assert torch.allclose(info["r_minus"], torch.tensor([[-1 / 12, -1 / 12]]))
    assert torch.allclose(r, torch.tensor([[0.1 - 1 / 12, 0.125 - 1 / 12]]), atol=1e-7)

    # goal cap r_g = 0.11 caps UAV 1 only: 0.11 - 1/12
    w = make(n=2, reward=RewardConfig(goal_cap=0.11))
    w.reset(positions=pos)
    _, r, _ = w.step(zeros_action(w), 0.1)
    assert torch.allclose(r, torch.tensor([[0.1 - 1 / 12, 0.11 - 1 / 12]]), atol=1e-7)

    # distance unit 4 m: 25^-0.5 = 0.2, 16^-0.5 = 0.25, pair 9^-0.5 = 1/3, weight 2:
    # r- = -(2 / 2) * 1/3 = -1/3
    w = make(n=2, reward=RewardConfig(distance_unit_m=4.0, collision_weight=2.0))
    w.reset(positions=pos)
    _, r, _ = w.step(zeros_action(w), 0.1)
    assert torch.allclose(r, torch.tensor([[0.2 - 1 / 3, 0.25 - 1 / 3]]), atol=1e-7)


def test_reward_singularity_guard_and_arrived_excluded():
    # Two UAVs at the same point (0, 100): pair distance 0 -> clamped to min_distance_m.
    pos = torch.tensor([[[0.0, 100.0], [0.0, 100.0], [0.0, 10.0]]])  # UAV 2 starts arrived
    w = make(n=3, reward=RewardConfig(min_distance_m=4.0))
    w.reset(positions=pos)
    assert w.arrived.tolist() == [[False, False, True]]
    _, r, info = w.step(zeros_action(w), 0.1)
    # r- = -(1/3) * 4^-0.5 = -1/6 (UAV 2 is landed: not counted); r+ = 0.1; landed reward 0
    assert torch.allclose(r, torch.tensor([[0.1 - 1 / 6, 0.1 - 1 / 6, 0.0]]), atol=1e-7)
    assert torch.isfinite(r).all()


# ------------------------------------------------------------------------------ integration
def test_interval_invariance_one_long_step_equals_ten_short_steps():
    pos = torch.tensor([[[500.0, 500.0], [300.0, 700.0]]])
    vel = torch.tensor([[[3.0, -2.0], [-5.0, 1.0]]])
    act = torch.tensor([[[0.3, -0.2], [0.6, 0.8]]])  # second one at |a| = 1
    a = make(n=2)
    b = make(n=2)
    a.reset(positions=pos, velocities=vel)
    b.reset(positions=pos, velocities=vel)
    _, ra, ia = a.step(act, 1.0)
    for _ in range(10):
        _, rb, ib = b.step(act, 0.1)
    assert ia["n_substeps"] == 10 and ia["substep_s"] == pytest.approx(0.1)
    torch.testing.assert_close(a.position, b.position, rtol=0, atol=1e-4)
    torch.testing.assert_close(a.velocity, b.velocity, rtol=0, atol=1e-5)
    assert float(a.time_s[0]) == pytest.approx(float(b.time_s[0]), abs=1e-12)
    # and both equal the closed form p0 + v0 t + a t^2 / 2 (no speed clipping here)
    acc = act * 5.0
    exact = pos.double() + vel.double() * 1.0 + 0.5 * acc.double() * 1.0
    torch.testing.assert_close(a.position.double(), exact, rtol=0, atol=1e-4)


def test_long_step_uses_substeps_and_matches_short_steps_float64():
    # UAV 1 is landed on the destination from the start: inert
    pos = torch.tensor([[[500.0, 500.0], [0.0, 0.0]]], dtype=torch.float64)
    vel = torch.tensor([[[15.0, 10.0], [0.0, 0.0]]], dtype=torch.float64)  # hits 20 m/s
    act = torch.tensor([[[1.0, 0.4], [0.0, 0.0]]], dtype=torch.float64)
    a = make(n=2, dtype=torch.float64)
    b = make(n=2, dtype=torch.float64)
    a.reset(positions=pos, velocities=vel)
    b.reset(positions=pos, velocities=vel)
    _, _, info = a.step(act, 1.3)
    assert info["n_substeps"] == 13
    for _ in range(13):
        b.step(act, 0.1)
    torch.testing.assert_close(a.position, b.position, rtol=0, atol=1e-9)
    torch.testing.assert_close(a.velocity, b.velocity, rtol=0, atol=1e-12)
    assert float(torch.linalg.vector_norm(a.velocity)) == pytest.approx(20.0)
    # a non-multiple interval is split into equal sub-steps <= substep_s, exact without clipping
    c = make(n=2, dtype=torch.float64)
    c.reset(positions=pos, velocities=torch.zeros_like(vel))
    _, _, info = c.step(act * 0.5, 0.25)
    assert info["n_substeps"] == 3 and info["substep_s"] == pytest.approx(0.25 / 3)
    acc = act * 0.5 * 5.0  # |0.5 act| < 1: not clipped
    torch.testing.assert_close(c.position, pos + 0.5 * acc * 0.25**2, rtol=0, atol=1e-12)


def test_speed_limit_and_action_clipping():
    e, n = 8, 4
    w = make(n=n, e=e, area_m=(5000.0, 5000.0), destination_m=(2500.0, 2500.0))
    w.reset(gen(3))
    g = gen(4)
    for _ in range(60):
        act = torch.randn(e, n, 2, generator=g) * 5  # far outside [-1, 1]: norm clipped
        p0 = w.position.clone()
        v0 = w.velocity.clone()
        w.step(act, 0.5)
        speed = torch.linalg.vector_norm(w.velocity, dim=-1)
        assert float(speed.max()) <= 20.0 * (1 + 1e-6)
        # |dv| <= a_max dt, |dp| <= v_max dt (trapezoid of clipped velocities)
        assert float(torch.linalg.vector_norm(w.velocity - v0, dim=-1).max()) <= 5.0 * 0.5 + 1e-4
        assert float(torch.linalg.vector_norm(w.position - p0, dim=-1).max()) <= 20.0 * 0.5 + 1e-3
    obs = w.observe()
    assert obs.shape == (e, n, OBS_DIM)
    assert float(obs[..., 2:].abs().max()) <= 1.0
    with pytest.raises(ValueError):
        w.step(torch.full((e, n, 2), float("nan")), 0.1)
    with pytest.raises(ValueError):
        w.step(torch.zeros(e, n, 3), 0.1)


# ------------------------------------------------------------------------------ arrival
def test_arrival_time_interpolated_and_uav_frozen():
    # UAV 0 at (105, 0) flying at -10 m/s along x: enters the 20 m disc at x = 20, t = 8.5 s.
    pos = torch.tensor([[[105.0, 0.0], [900.0, 900.0]]])
    vel = torch.tensor([[[-10.0, 0.0], [0.0, 0.0]]])
    w = make(n=2)
    w.reset(positions=pos, velocities=vel)
    for _ in range(8):
        _, r, info = w.step(zeros_action(w), 1.0)
        assert not bool(info["arrived"][0, 0])
    _, r, info = w.step(zeros_action(w), 1.0)
    assert bool(info["just_arrived"][0, 0]) and bool(info["arrived"][0, 0])
    assert float(w.arrival_time_s[0, 0]) == pytest.approx(8.5, abs=1e-4)
    torch.testing.assert_close(w.position[0, 0], torch.tensor([20.0, 0.0]), rtol=0, atol=1e-4)
    assert float(r[0, 0]) == pytest.approx(20**-0.5 - 0.5 * math.dist((20, 0), (900, 900)) ** -0.5)
    frozen_obs = w.observe()[0, 0].clone()
    frozen_p = w.position[0, 0].clone()
    for _ in range(5):
        obs, r, info = w.step(torch.ones(1, 2, 2), 1.0)
        assert float(r[0, 0]) == 0.0
        assert not bool(info["just_arrived"][0, 0])
        assert not bool(info["active"][0, 0])
    assert torch.equal(obs[0, 0], frozen_obs) and torch.equal(w.position[0, 0], frozen_p)
    assert float(w.arrival_time_s[0, 0]) == pytest.approx(8.5, abs=1e-4)  # first crossing kept
    assert not bool(w.done[0])  # UAV 1 has not arrived


def test_arrival_detected_when_passing_through_inside_a_substep():
    # Sub-step 1 s at 80 m/s: the segment (460,500)->(540,500) crosses the disc of radius 20
    # around (500,500) although both end points are outside; entry at x = 480, t = 0.25 s.
    # (zero action; UAV 1 is landed on the destination from the start)
    w = make(n=2, destination_m=(500.0, 500.0), max_speed_mps=100.0, substep_s=1.0)
    w.reset(
        positions=torch.tensor([[[460.0, 500.0], [500.0, 500.0]]]),
        velocities=torch.tensor([[[80.0, 0.0], [0.0, 0.0]]]),
    )
    _, _, info = w.step(zeros_action(w), 1.0)
    assert bool(info["arrived"][0, 0]) and bool(w.done[0])
    assert float(w.arrival_time_s[0, 0]) == pytest.approx(0.25, abs=1e-5)
    torch.testing.assert_close(w.position[0, 0], torch.tensor([480.0, 500.0]))
    m = w.metrics()
    assert summarize(m)["travel_time_max_s"] == pytest.approx(0.25, abs=1e-5)


def test_horizon_truncation_and_time_never_exceeds_horizon():
    w = make(n=2, horizon_s=1.0)
    w.reset(positions=torch.tensor([[[500.0, 500.0], [600.0, 600.0]]]))
    times = []
    for _ in range(4):
        _, _, info = w.step(zeros_action(w), 0.3)
        times.append(float(info["time_s"][0]))
    assert times == pytest.approx([0.3, 0.6, 0.9, 1.0])
    assert bool(info["done"][0]) and info["truncated"].all()
    m = w.metrics()
    assert m["never_arrived"].all() and torch.equal(m["travel_time_s"], torch.ones(1, 2).double())
    # a done environment is inert
    p = w.position.clone()
    _, r, _ = w.step(torch.ones(1, 2, 2), 1.0)
    assert torch.equal(w.position, p) and float(r.abs().sum()) == 0.0
    assert int(w.metrics()["rounds"][0]) == 4


# ------------------------------------------------------------------------------ metrics
def test_collision_risk_and_event_counting_hand_built():
    """UAV 1 at (525.5, 500) flies at -10 m/s past UAV 0 at (500, 500); UAV 2 far away.

    Metrics are sampled on the 0.1 s sub-steps: distance 0-1 = 25.5 - 10 t < 10 for
    1.55 < t < 3.55, i.e. at the sub-step ends t = 1.6 ... 3.5 (20 samples each for UAVs 0, 1).
    Samples: 3 UAVs x 50 sub-steps = 150; at risk 40 -> 40/150. Events: one onset (at 1.6 s,
    in round 2) for the pair (0, 1).
    """
    pos = torch.tensor([[[500.0, 500.0], [525.5, 500.0], [900.0, 100.0]]])
    vel = torch.tensor([[[0.0, 0.0], [-10.0, 0.0], [0.0, 0.0]]])
    w = make(n=3)
    w.reset(positions=pos, velocities=vel)
    onsets = []
    for _ in range(5):
        _, _, info = w.step(zeros_action(w), 1.0)
        onsets.append(int(info["collision_onsets"][0]))
    assert onsets == [0, 1, 0, 0, 0]
    m = w.metrics()
    assert int(m["risk_samples"].sum()) == 150 and int(m["risk_hits"].sum()) == 40
    assert m["risk_hits"].tolist() == [[20, 20, 0]]
    assert float(m["collision_risk"][0]) == pytest.approx(40 / 150)
    assert int(m["collision_events"][0]) == 1
    assert m["collision_events_per_uav"].tolist() == [[1, 1, 0]]
    # fly back: a second onset of the same pair counts again
    w.velocity[0, 1] = torch.tensor([10.0, 0.0])
    for _ in range(3):
        w.step(zeros_action(w), 1.0)  # round ends 14.5, 4.5, 5.5 -> onset in the 2nd
    assert int(w.metrics()["collision_events"][0]) == 2
    s = summarize(w.metrics())
    # back: 24.5 - 10 t < 10 at t = 1.5 ... 3.0 of these 3 s (16 samples each): 72 / 240
    assert s["collision_events"] == 2 and s["collision_risk"] == pytest.approx(72 / 240)
    assert s["arrived_fraction"] == 0.0 and s["travel_time_mean_s"] == pytest.approx(200.0)


def test_collision_events_count_per_pair_and_skip_landed_uavs():
    # three UAVs converge on one point: 3 pairs -> 3 events in the same round
    pos = torch.tensor([[[500.0, 520.0], [520.0, 500.0], [480.0, 500.0], [19.0, 0.0]]])
    vel = torch.tensor([[[0.0, -10.0], [-10.0, 0.0], [10.0, 0.0], [0.0, 0.0]]])
    w = make(n=4)
    w.reset(positions=pos, velocities=vel)
    assert bool(w.arrived[0, 3])  # starts inside the arrival disc: landed at t = 0
    _, _, info = w.step(zeros_action(w), 1.6)  # all at distance 4 from (500, 500)
    assert int(info["collision_onsets"][0]) == 3
    # a flying UAV passing over a landed one is not at risk
    w2 = make(n=2)
    w2.reset(
        positions=torch.tensor([[[15.0, 0.0], [40.0, 0.0]]]),
        velocities=torch.tensor([[[0.0, 0.0], [0.0, 10.0]]]),
    )
    for _ in range(3):
        _, _, info = w2.step(zeros_action(w2), 0.1)
    assert not info["at_risk"].any() and int(w2.metrics()["risk_hits"].sum()) == 0
    assert float(info["nearest_m"][0, 1]) == math.inf


def test_summarize_over_envs_and_episodes():
    w = make(n=2, e=2, horizon_s=50.0)
    pos = torch.tensor(
        [[[105.0, 0.0], [0.0, 60.0]], [[300.0, 300.0], [0.0, 30.0]]]
    )  # arrivals at 8.5 s and 4 s (env 0); never and 1 s (env 1)
    vel = torch.tensor([[[-10.0, 0.0], [0.0, -10.0]], [[0.0, 0.0], [0.0, -10.0]]])
    w.reset(positions=pos, velocities=vel)
    for _ in range(60):
        w.step(zeros_action(w), 1.0)
    m = w.metrics()
    assert m["arrived"].tolist() == [[True, True], [False, True]]
    torch.testing.assert_close(
        m["travel_time_s"], torch.tensor([[8.5, 4.0], [50.0, 1.0]]).double(), rtol=0, atol=1e-4
    )
    s = summarize(m)
    assert s["arrived_fraction"] == pytest.approx(0.75)
    assert s["travel_time_mean_s"] == pytest.approx((8.5 + 4 + 50 + 1) / 4, abs=1e-4)
    assert s["travel_time_max_s"] == pytest.approx((8.5 + 50) / 2, abs=1e-4)
    assert set(s) == {
        "arrived_fraction",
        "collision_risk",
        "collision_events",
        "travel_time_mean_s",
        "travel_time_max_s",
    }
    assert isinstance(s["collision_events"], int) and isinstance(s["collision_risk"], float)
    s2 = summarize([m, m])
    assert s2["travel_time_mean_s"] == pytest.approx(s["travel_time_mean_s"])


# ------------------------------------------------------------------------------ starts
def test_clustered_and_uniform_starts_respect_constraints():
    params = WorldConfig(num_uavs=4, start=StartConfig(mode="clustered"), wind=NO_WIND)
    w = World(params, n_envs=200)
    w.reset(gen(5))
    c = torch.tensor(params.start.cluster_center_m)
    assert float(torch.linalg.vector_norm(w.position - c, dim=-1).max()) <= 60.0 + 1e-4
    d = torch.linalg.vector_norm(w.position[:, :, None] - w.position[:, None], dim=-1)
    d = d + torch.eye(4) * 1e9
    assert float(d.min()) >= 20.0
    assert not w.arrived.any() and not w.done.any()

    w = World(changed(params, num_uavs=64, start=StartConfig()), n_envs=16)
    w.reset(gen(6))
    d = torch.linalg.vector_norm(w.position[:, :, None] - w.position[:, None], dim=-1)
    assert float((d + torch.eye(64) * 1e9).min()) >= 20.0
    assert float(w.position.min()) >= 0 and float(w.position.max()) <= 1000.0
    assert float(torch.linalg.vector_norm(w.position, dim=-1).min()) > 20.0  # not at the goal

    impossible = changed(params, num_uavs=64)  # 64 UAVs 20 m apart in a 60 m disc
    with pytest.raises(UserError, match="world.start.min_separation_m: could not place"):
        World(impossible).reset(gen(7))


def test_reset_subset_of_envs():
    w = make(n=4, e=3)
    w.reset(gen(8))
    for _ in range(3):
        w.step(torch.ones(3, 4, 2), 0.1)
    p = w.position.clone()
    w.reset(env_mask=torch.tensor([False, True, False]))
    assert torch.equal(w.position[0], p[0]) and torch.equal(w.position[2], p[2])
    assert not torch.equal(w.position[1], p[1])
    assert w.time_s.tolist() == pytest.approx([0.3, 0.0, 0.3])
    assert w.metrics()["rounds"].tolist() == [3, 0, 3]


# ------------------------------------------------------------------------------ batching / seeds
def run_episode(world: World, generator, steps=40, dt=0.3, act_seed=9):
    obs = [world.reset(generator).clone()]
    rewards = []
    g = gen(act_seed)
    for _ in range(steps):
        act = torch.rand(world.n_envs, world.n_uavs, 2, generator=g) * 2 - 1
        o, r, _ = world.step(act, dt)
        obs.append(o.clone())
        rewards.append(r.clone())
    return torch.stack(obs), torch.stack(rewards)


@pytest.mark.parametrize("model", ["gaussian", "ou"])
def test_batched_envs_equal_separate_runs_with_same_seeds(model):
    params = WorldConfig(num_uavs=4, wind=WindConfig(model=model, std_mps=2.0, tau_s=1.0))
    seeds = [11, 12, 13]
    batched = World(params, n_envs=3)
    # per-env actions: draw them for the batch and slice, so each separate run sees the same
    obs_b, rew_b = [batched.reset([gen(s) for s in seeds]).clone()], []
    ga = gen(0)
    acts = [torch.rand(3, 4, 2, generator=ga) * 2 - 1 for _ in range(30)]
    for a in acts:
        o, r, _ = batched.step(a, 0.3)
        obs_b.append(o.clone())
        rew_b.append(r.clone())
    for k, s in enumerate(seeds):
        single = World(params, n_envs=1)
        o_s = [single.reset(gen(s)).clone()]
        r_s = []
        for a in acts:
            o, r, _ = single.step(a[k : k + 1], 0.3)
            o_s.append(o.clone())
            r_s.append(r.clone())
        torch.testing.assert_close(torch.stack(o_s)[:, 0], torch.stack(obs_b)[:, k], rtol=0, atol=0)
        torch.testing.assert_close(torch.stack(r_s)[:, 0], torch.stack(rew_b)[:, k], rtol=0, atol=0)
    # deterministic (no wind) dynamics: a single generator batch equals separate runs too,
    # given the same start positions
    params0 = changed(params, wind=NO_WIND)
    b = World(params0, n_envs=3)
    b.reset(gen(1))
    start = b.position.clone()
    for a in acts:
        b.step(a, 0.3)
    for k in range(3):
        s1 = World(params0, n_envs=1)
        s1.reset(positions=start[k : k + 1])
        for a in acts:
            s1.step(a[k : k + 1], 0.3)
        assert torch.equal(s1.position[0], b.position[k])


def test_reproducible_with_same_seed():
    params = WorldConfig(num_uavs=4, wind=WindConfig(model="gaussian", std_mps=1.0))
    o1, r1 = run_episode(World(params, n_envs=5), gen(21))
    o2, r2 = run_episode(World(params, n_envs=5), gen(21))
    o3, _ = run_episode(World(params, n_envs=5), gen(22))
    assert torch.equal(o1, o2) and torch.equal(r1, r2)
    assert not torch.equal(o1, o3)


def test_float64_option_close_to_float32():
    params = WorldConfig(num_uavs=4, wind=NO_WIND)
    o64, _ = run_episode(World(params, n_envs=2, dtype=torch.float64), gen(3), steps=3)
    assert o64.dtype == torch.float64
    # float32 and float64 draws differ: compare the dynamics from the same starts
    w32 = World(params, n_envs=2)
    w64 = World(params, n_envs=2, dtype=torch.float64)
    w64.reset(gen(3))
    w32.reset(positions=w64.position.float())
    g = gen(4)
    for _ in range(50):
        a = torch.rand(2, 4, 2, generator=g, dtype=torch.float64) * 2 - 1
        w64.step(a, 0.5)
        w32.step(a.float(), 0.5)
    torch.testing.assert_close(w32.position.double(), w64.position, rtol=0, atol=1e-2)


# ------------------------------------------------------------------------------ config
def test_world_config_gives_the_plant_floats_pairs_and_derived_sizes():
    cfg = WorldConfig.model_validate({
        "num_uavs": 6, "area_m": [800, 600], "altitude_m": 40, "destination_m": [10, 20],
        "start": {"mode": "clustered", "cluster_center_m": [400, 300], "cluster_radius_m": 80},
        "max_speed_mps": 15, "max_accel_mps2": 3,
        "wind": {"model": "ou", "std_mps": 0.5, "tau_s": 2},
        "arrival_radius_m": 15, "collision_radius_m": 8, "horizon_s": 100, "substep_s": 0.05,
        "reward": {"goal_cap": 2, "distance_unit_m": 10},
    })
    assert cfg.num_uavs == 6 and cfg.area_m == (800.0, 600.0) and cfg.destination_m == (10.0, 20.0)
    assert isinstance(cfg.area_m[0], float) and isinstance(cfg.horizon_s, float)
    assert cfg.start == StartConfig(mode="clustered", cluster_center_m=(400.0, 300.0),
                                    cluster_radius_m=80.0, min_separation_m=20.0)
    assert cfg.wind == WindConfig(model="ou", std_mps=0.5, tau_s=2.0)
    assert cfg.reward == RewardConfig(goal_cap=2.0, distance_unit_m=10.0, collision_weight=1.0,
                                      min_distance_m=1.0)
    assert cfg.substep_s == 0.05 and cfg.area_scale_m == 800.0
    assert cfg.obs_dim == OBS_DIM and changed(cfg, observe_position=True).obs_dim == OBS_DIM + 2
    w = World(cfg, n_envs=2)
    assert w.n_uavs == 6 and w.reset(gen(0)).shape == (2, 6, OBS_DIM)
    # the plant's mode names are the schema's
    assert START_MODES == get_args(StartConfig.model_fields["mode"].annotation)
    assert WIND_MODELS == get_args(WindConfig.model_fields["model"].annotation)


def test_scenario_world_section_goes_to_the_world_as_it_is():
    scn = S.load(ROOT / "scenarios" / "crossing.yaml")
    w = World(scn.world, n_envs=3)
    assert w.cfg is scn.world
    obs = w.reset(gen(1))
    assert obs.shape == (3, scn.world.num_uavs, scn.world.obs_dim)


@pytest.mark.parametrize(
    "world, key",
    [
        ({"wind": {"model": "storm"}}, "world.wind.model"),
        ({"destination_m": [2000, 0]}, "world.destination_m: outside world.area_m"),
        ({"start": {"mode": "crossing", "crossing_center_m": [100, 500]}},
         "world.start.crossing_center_m"),
        ({"start": {"crossing_radius_m": 50, "crossing_radius_jitter_m": 50}},
         "world.start.crossing_radius_jitter_m: must be less than world.start.crossing_radius_m"),
        ({"reward": {"goal_cap": 0}}, "world.reward.goal_cap"),
        ({"num_uavs": 1}, "world.num_uavs"),
    ],
)
def test_world_section_validation_names_the_key(world, key):
    with pytest.raises(S.ScenarioError) as info:
        S.from_dict({"method": "vanilla", "world": world}, "x.yaml")
    assert key in str(info.value)


def test_world_config_alone_refuses_bad_sections():
    with pytest.raises(pydantic.ValidationError, match="model"):
        WorldConfig(wind={"model": "storm"})
    with pytest.raises(pydantic.ValidationError, match="crossing_radius_jitter_m"):
        StartConfig(crossing_radius_m=50.0, crossing_radius_jitter_m=60.0)


# ------------------------------------------------------------------------------ checkpoints
def test_state_dict_round_trip_continues_the_same_episode():
    cfg = WorldConfig(num_uavs=4, wind=WindConfig(model="ou", std_mps=2.0), collision_radius_m=400)
    a = World(cfg, n_envs=2)
    a.reset(gen(5))
    act = torch.rand(2, 4, ACT_DIM, generator=gen(6)) * 2 - 1
    for _ in range(3):
        a.step(act, 0.3)
    state = a.state_dict()
    assert list(state) == ["position", "velocity", "wind_mps", "destination", "action", "arrived",
                           "arrival_time_s", "time_s", "done", "_contact", "metrics",
                           "any_contact", "was_reset"]
    assert state["any_contact"] and bool(state["_contact"].any())
    b = World(cfg, n_envs=2)
    b.load_state_dict(state)
    ga, gb = gen(7), gen(7)
    for _ in range(3):
        oa, ra, _ = a.step(act, 0.3, generator=ga)
        ob, rb, _ = b.step(act, 0.3, generator=gb)
    assert torch.equal(oa, ob) and torch.equal(ra, rb)
    ma, mb = a.metrics(), b.metrics()
    for k in ("rounds", "risk_samples", "risk_hits", "collision_events", "time_s", "done"):
        assert torch.equal(ma[k], mb[k]), k
    with pytest.raises(ValueError, match="world state 'position'"):
        World(changed(cfg, num_uavs=3), n_envs=2).load_state_dict(state)


# ------------------------------------------------------------------------------ PettingZoo
def small_env(**kw):
    from cosim.plant.pettingzoo import UavParallelEnv

    params = WorldConfig(num_uavs=3, horizon_s=20.0, start=StartConfig(mode="clustered"))
    return UavParallelEnv(params, **kw)


def test_pettingzoo_parallel_api():
    from pettingzoo.test import parallel_api_test

    parallel_api_test(small_env(), num_cycles=300)


def test_pettingzoo_seed_and_episode():
    from pettingzoo.test import parallel_seed_test

    parallel_seed_test(small_env, num_cycles=100)
    env = small_env(render_mode="ansi", control_interval_s=1.0)
    obs, infos = env.reset(seed=3)
    assert set(obs) == {"uav_0", "uav_1", "uav_2"}
    assert obs["uav_0"].dtype == np.float32 and obs["uav_0"].shape == (OBS_DIM,)
    assert env.observation_space("uav_0").contains(obs["uav_0"])
    steps = 0
    while env.agents:
        acts = {a: -obs[a][:2] / max(np.linalg.norm(obs[a][:2]), 1e-6) for a in env.agents}
        obs, rew, term, trunc, infos = env.step(acts)
        steps += 1
    assert steps == 20  # 1 s per step, 20 s horizon (clustered start is ~1.1 km from goal)
    assert all(trunc.values()) and "uav_0" in env.render()
    obs2, _ = small_env().reset(seed=3)
    env.reset(seed=3)
    assert all(np.array_equal(obs2[a], env._last_obs[i]) for i, a in enumerate(obs2))


@pytest.mark.parametrize("dt", [0.1, 1.0, 1.3])
def test_arrival_time_does_not_depend_on_the_control_interval(dt):
    # held action towards the goal from rest: arrival time is a property of the trajectory
    # UAV 1 is landed on the destination from the start: done when UAV 0 arrives
    w = make(n=2, dtype=torch.float64)
    w.reset(positions=torch.tensor([[[300.0, 400.0], [0.0, 0.0]]], dtype=torch.float64))
    act = torch.tensor([[[-0.6, -0.8], [0.0, 0.0]]], dtype=torch.float64)
    while not bool(w.done[0]):
        w.step(act, dt)
    # straight line, 500 m to go, 480 m to the disc: accelerate at 5 m/s^2 to 20 m/s (4 s, 40 m),
    # then 440 m at 20 m/s = 22 s -> 26 s
    assert float(w.arrival_time_s[0, 0]) == pytest.approx(26.0, abs=1e-6)
