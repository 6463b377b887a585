"""n-step transitions (agents.nstep) against a plain per-environment, per-agent reference, and a
training with `training.n_step` that resumes exactly (the learner's n-step target: test_sac)."""

from __future__ import annotations

from pathlib import Path

import pandas as pd
import pytest
import torch
from conftest import run_interrupted

from agents.nstep import NStepWindow
from cosim import scenario as scn_mod
from cosim.jobs.train import CHECKPOINT, LOG, Trainer, train

ROOT = Path(__file__).resolve().parents[1]
SMOKE = ROOT / "scenarios" / "smoke.yaml"
FAST = [
    "world.horizon_s=5", "training.n_envs=4", "training.batch_size=64",
    "training.warmup_steps=100", "training.checkpoint_every=4", "training.lr=1e-3",
    "training.buffer_size=5000", "training.validation_episodes=0", "training.n_step=3",
]


def _episodes(e: int, n: int, t: int, seed: int):
    """t batched steps of e envs x n agents with random arrivals and episode ends (an ended
    env is idle for a step, then starts again, as the trainer does)."""
    g = torch.Generator().manual_seed(seed)
    steps, live = [], torch.ones(e, dtype=torch.bool)
    flying = torch.ones(e, n, dtype=torch.bool)
    for _ in range(t):
        active = live[:, None] & flying
        arrived = active & (torch.rand(e, n, generator=g) < 0.15)
        flying = flying & ~arrived
        done = live & ((~flying).all(-1) | (torch.rand(e, generator=g) < 0.1))
        steps.append(dict(
            obs=torch.randn(e, n, 3, generator=g), act=torch.randn(e, n, 2, generator=g),
            rew=torch.randn(e, n, generator=g) * active, next_obs=torch.randn(e, n, 3, generator=g),
            active=active, arrived=arrived, live=live.clone(), done=done))
        restart = ~live  # idle envs start a new episode at the next step
        live = (live & ~done) | restart
        flying[restart] = True
    return steps


def _reference(steps, t0: int, env: int, agent: int, n: int, gamma: float):
    """The n-step transition from step t0 for one agent, by plain loops."""
    s0 = steps[t0]
    if not bool(s0["active"][env, agent]):
        return 0.0, 1.0, False
    r, m, arrived = 0.0, 0, False
    for j in range(n):
        s = steps[t0 + j]
        r += gamma ** j * float(s["rew"][env, agent])
        m += 1
        if bool(s["arrived"][env, agent]):
            arrived = True
            break
        if bool(s["done"][env]):
            break
    return r, float(m), arrived


@pytest.mark.parametrize("n", [1, 2, 4])
def test_window_matches_a_loop_reference(n):
    e, a, t, gamma = 5, 3, 40, 0.9
    steps = _episodes(e, a, t, seed=n)
    win = NStepWindow(n, gamma)
    outs = [win.push(**s) for s in steps]
    assert all(o is None for o in outs[: n - 1])
    checked = 0
    for t0, out in enumerate(outs[n - 1 :]):
        obs, act, rew, next_obs, active, arrived, m = out
        envs = steps[t0]["live"].nonzero().squeeze(1).tolist()
        assert obs.shape[0] == len(envs)
        for k, env in enumerate(envs):
            assert torch.equal(obs[k], steps[t0]["obs"][env])
            assert torch.equal(act[k], steps[t0]["act"][env])
            # the env's window ends at its episode's end or after n steps
            end = next((t0 + j for j in range(n) if bool(steps[t0 + j]["done"][env])), t0 + n - 1)
            assert torch.equal(next_obs[k], steps[end]["next_obs"][env])
            for ag in range(a):
                r, mm, arr = _reference(steps, t0, env, ag, n, gamma)
                if bool(active[k, ag]):
                    assert float(rew[k, ag]) == pytest.approx(r, abs=1e-5)
                    assert float(m[k, ag]) == mm and bool(arrived[k, ag]) == arr
                    checked += 1
    assert checked > 100


def test_window_state_round_trip_continues_the_same():
    steps = _episodes(4, 2, 20, seed=7)
    a, b = NStepWindow(3, 0.95), NStepWindow(3, 0.95)
    for s in steps[:10]:
        a.push(**s)
    b.load_state_dict(a.state_dict())
    for s in steps[10:]:
        for x, y in zip(a.push(**s), b.push(**s), strict=True):
            assert torch.equal(x, y)
    with pytest.raises(ValueError, match="n=3"):
        NStepWindow(2, 0.95).load_state_dict(a.state_dict())


@pytest.mark.slow
def test_training_with_n_step_targets_resumes_exactly(tmp_path):
    scn = scn_mod.load(SMOKE, FAST)
    full = tmp_path / "full"
    train(scn, "isha1", full, episodes=12, seed=0, threads=1, progress=False)
    ck = torch.load(full / CHECKPOINT, weights_only=True)
    assert ck["nstep"]["n"] == 3 and "steps" in ck["replay"]
    # every transition in the buffer spans 1..3 steps, and some span 3
    m = ck["replay"]["steps"][ck["replay"]["active"]]
    assert float(m.min()) >= 1 and float(m.max()) == 3
    part = tmp_path / "part"
    part.mkdir()
    tr = Trainer(scn, "isha1", part, seed=0, threads=1)
    run_interrupted(tr, 12, after_steps=110)  # after updates began, mid-episode
    train(scn, "isha1", part, episodes=12, seed=0, resume=True, threads=1, progress=False)
    rows = [pd.read_csv(p / LOG).drop(columns=["wall_s"]) for p in (part, full)]
    pd.testing.assert_frame_equal(*rows)
