"""The batched round with the radio as TorchRL and PettingZoo environments (cosim.envs): specs,
seeds, what the raw vectors deliver and when, stale links, partial resets, landed UAVs, bad
input, and that the PettingZoo view is the same round."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from cosim.envs import make_pettingzoo_env
from cosim.envs.core import RadioEnvCore
from cosim.errors import UserError
from cosim.scenario import load

ROOT = Path(__file__).resolve().parents[1]
CROSSING = ROOT / "scenarios" / "crossing.yaml"
N = 4  # the crossing benchmark scaled to four UAVs (its geometry and horizon follow N)


@pytest.fixture(autouse=True)
def _one_thread():
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def crossing(*overrides: str):
    return load(CROSSING, [f"world.num_uavs={N}", "world.horizon_s=6", *overrides])


def torchrl_env(*overrides: str, num_envs: int = 2, comm: str = "raw", **kw):
    pytest.importorskip("torchrl")
    from cosim.envs import make_torchrl_env

    return make_torchrl_env(crossing(*overrides), num_envs=num_envs, comm=comm, **kw)


def actions(env, gen: torch.Generator) -> torch.Tensor:
    c = env.core
    return torch.rand(c.E, c.N, c.action_dim, generator=gen) * 2 - 1


def step(env, td, a):
    """One TorchRL step with the actions ``a``; the next root with its reward (step_mdp)."""
    from torchrl.envs.utils import step_mdp

    td.set(("agents", "action"), a)
    return step_mdp(env.step(td), exclude_reward=False)


@pytest.mark.parametrize("comm", ["raw", "helper"])
def test_check_env_specs_passes(comm):
    from torchrl.envs.utils import check_env_specs

    env = torchrl_env(comm=comm, num_envs=3)
    check_env_specs(env, break_when_any_done="both")
    td = env.rollout(12, break_when_any_done=False)  # episodes end and restart in between
    assert bool(td["next", "done"].any())
    assert td["agents", "observation"].dtype == torch.float32
    assert td["next", "agents", "reward"].shape == (3, 12, N, 1)
    assert td["agents", "action"].shape[-1] == (10 if comm == "raw" else 2)


def _rollout(env, seed: int, steps: int = 14) -> list:
    env.set_seed(seed)
    gen = torch.Generator().manual_seed(99)
    td = env.reset()
    seen = []
    for _ in range(steps):
        out, td = env.step_and_maybe_reset(td.set(("agents", "action"), actions(env, gen)))
        seen.append(out["next"].clone())  # td: the environments that ended restarted
    return seen


@pytest.mark.parametrize("comm", ["raw", "helper"])
def test_same_seed_same_rollout(comm):
    # shadowing: the channel draws matter too
    over = ("radio.shadowing=true", "radio.downlink.power_dbm=30")
    a = _rollout(torchrl_env(*over, comm=comm), 5)
    b = _rollout(torchrl_env(*over, comm=comm), 5)
    c = _rollout(torchrl_env(*over, comm=comm), 6)
    assert any(bool(x["done"].any()) for x in a)  # the partial resets are reproduced as well
    assert all((x == y).all() for x, y in zip(a, b, strict=True))
    assert not all((x == y).all() for x, y in zip(a, c, strict=True))


def test_raw_vectors_arrive_one_round_later_in_ascending_order():
    env = torchrl_env("radio.downlink.power_dbm=48", num_envs=2, vector_dim=3)
    gen = torch.Generator().manual_seed(0)
    td = env.reset()
    first = td["agents"].clone()
    assert bool(first["message_mask"].all())  # round 0: every UAV's zeros arrived
    assert bool((first["message"] == 0).all()) and bool((first["message_age"] == 0).all())
    a = actions(env, gen)
    td = step(env, td, a)
    msg = td["agents", "message"]  # (E, N, N - 1, V)
    assert bool(td["agents", "message_mask"].all())
    assert bool((td["agents", "message_age"] == 0).all())  # uploaded in this round
    for n in range(N):
        others = [j for j in range(N) if j != n]
        assert torch.equal(msg[:, n], a[:, others, 2:])
    # the same round with the vectors zeroed: the agents read something else, and their own
    # state is the same (the vector is not the control)
    env2 = torchrl_env("radio.downlink.power_dbm=48", num_envs=2, vector_dim=3)
    td2 = step(env2, env2.reset(), torch.cat([a[..., :2], torch.zeros_like(a[..., 2:])], -1))
    assert torch.equal(td2["agents", "observation"], td["agents", "observation"])
    assert bool((td2["agents", "message"] == 0).all())
    assert not torch.equal(td2["agents", "message"], msg)


def test_stale_downlink_at_low_power_delivers_nothing():
    for comm in ("raw", "helper"):
        env = torchrl_env("radio.downlink.power_dbm=24", comm=comm)
        td = env.reset()
        for _ in range(3):
            td = step(env, td, torch.zeros(2, N, env.core.action_dim))
            ag = td["agents"]
            assert bool((ag["message"] == 0).all())
            # no message ever: ages read as capped (1, 1); the interval is the capped round's
            assert bool((ag["context"][..., :2] == 1).all())
            assert bool((ag["context"][..., 2] > 0.5).all())
            if comm == "raw":
                assert not bool(ag["message_mask"].any())
                assert bool((ag["message_age"] == 0).all())


def test_ages_count_rounds_since_the_uplink_and_since_the_downlink():
    env = torchrl_env("radio.downlink.power_dbm=48", num_envs=2, vector_dim=2)
    rnd = env.core.round
    td = env.reset()  # round 0 delivered both ways
    rnd.ul_power_dbm[:] = -40.0  # from round 1 on the uplinks miss the cap: the base station
    for k in (1, 2):  # keeps round 0's vectors, sent fresh every round
        td = step(env, td, torch.full((2, N, 4), 0.5))
        ag = td["agents"]
        assert bool(ag["message_mask"].all())
        assert bool((ag["message_age"] == k).all())
        assert bool((ag["message"] == 0).all())  # round 0's vectors, not the chosen 0.5s
        assert torch.allclose(ag["context"][..., 0], torch.zeros(()))  # the message is fresh
    rnd.ul_power_dbm[:] = 40.0
    rnd.dl_power_dbm[1] = -40.0  # environment 1's downlinks now miss: it holds round 2's
    for k in (3, 4):
        td = step(env, td, torch.full((2, N, 4), 0.5))
        ag = td["agents"]
        assert bool((ag["message"][0] == 0.5).all()) and bool((ag["message_age"][0] == 0).all())
        assert bool((ag["message"][1] == 0).all()) and bool((ag["message_age"][1] == k).all())
        assert bool(ag["message_mask"].all())
        ctx = ag["context"][1]  # its message's age: k - 2 rounds, and in seconds
        assert torch.allclose(ctx[:, 0], torch.full((N,), (k - 2) / 10))
        assert bool((ctx[:, 1] > 0).all())


def test_partial_reset_leaves_the_other_environments_alone():
    # no wind: the plant's one generator then draws only the new starts, so the others must
    # go on bit for bit; the helper's compute time moves every clock: it must be put back
    over = ("control.compute=fixed", "control.compute_helper_s=0.05",
            "radio.downlink.power_dbm=34", "world.wind.model=none")
    a, b = torchrl_env(*over, num_envs=3), torchrl_env(*over, num_envs=3)
    gen_a, gen_b = torch.Generator().manual_seed(1), torch.Generator().manual_seed(1)
    ta, tb = a.reset(), b.reset()
    for _ in range(3):
        ta, tb = step(a, ta, actions(a, gen_a)), step(b, tb, actions(b, gen_b))
    mask = torch.tensor([True, False, False])
    before = ta.clone()
    ta = a.reset(ta.set("_reset", mask[:, None]))
    assert (ta[1:] == before[1:]).all()
    assert not torch.equal(ta["agents", "observation"][0], before["agents", "observation"][0])
    assert bool((ta["agents", "context"][0, :, 2] == 0).all())  # a new episode: no interval
    assert float(a.core.round.link.now[0]) < float(b.core.round.link.now[0])
    for _ in range(4):
        act = actions(b, gen_b)
        ta, tb = step(a, ta, act), step(b, tb, act)
        assert (ta[1:] == tb[1:]).all()  # bit for bit where nothing was reset
        assert np.array_equal(a.core.round.link.now[1:], b.core.round.link.now[1:])


def test_landed_uavs_stay_masked_with_no_reward_and_ignored_actions():
    # near arrivals: UAVs land within a few rounds, all before the horizon
    over = ("world.arrival_radius_m=60", "world.horizon_s=30")
    a, b = torchrl_env(*over, num_envs=1), torchrl_env(*over, num_envs=1)
    ta, tb = a.reset(), b.reset()
    towards = -ta["agents", "observation"][..., :2]  # fly at the destination
    towards = towards / towards.norm(dim=-1, keepdim=True)
    landed_seen = False
    for k in range(30):
        mask = ta["agents", "mask"]
        act = torch.cat([towards, torch.zeros(1, N, 8)], -1)
        noise = torch.where(mask[..., None], 0.0, torch.full_like(act, 0.9 * (-1) ** k))
        ta, tb = step(a, ta, act), step(b, tb, act + noise)  # b: landed UAVs "act" wildly
        out = a.core.round.world
        landed = out.arrived
        assert torch.equal(ta["agents", "mask"], ~landed & ~out.done[:, None])
        assert torch.equal(ta["agents", "observation"], tb["agents", "observation"])
        now = ta["agents", "mask"][0]
        for n in range(N):  # fresh messages: a slot is real exactly while its sender flies
            if now[n] and not bool(ta["done"]):
                others = [j for j in range(N) if j != n]
                assert torch.equal(ta["agents", "message_mask"][0, n], now[others])
        gone = ~mask[..., None]  # landed before this round: nothing more to earn or lose
        assert bool((ta["agents", "reward"][gone] == 0).all())
        landed_seen |= bool((landed & mask).any())
        if bool(ta["done"].any()):
            assert bool(ta["terminated"].all()) and not bool(ta["truncated"].any())
            break
    assert landed_seen
    assert bool(ta["done"].all())


def test_bad_arguments_name_the_argument():
    scn = crossing()
    for kw, key in ((dict(comm="foo"), "comm"), (dict(num_envs=0), "num_envs"),
                    (dict(num_envs=True), "num_envs"), (dict(vector_dim=0), "vector_dim"),
                    (dict(comm="helper", vector_dim=4), "vector_dim"),
                    (dict(policy="x.pt"), "policy"), (dict(comm="helper", policy=3), "policy")):
        with pytest.raises(UserError) as err:
            RadioEnvCore(scn, **kw)
        assert err.value.key == key, (kw, str(err.value))
    with pytest.raises(UserError, match="scenario"):
        RadioEnvCore(42)
    with pytest.raises(UserError) as err:  # the batched round's own refusals come through
        RadioEnvCore(crossing("radio.access=tdma"))
    assert err.value.key == "radio.access"
    with pytest.raises(ValueError, match="shape"):
        core = RadioEnvCore(scn, 2)
        core.reset()
        core.step(torch.zeros(2, N, 2))


@pytest.mark.parametrize("comm", ["raw", "helper"])
def test_pettingzoo_api_and_seeds(comm):
    from pettingzoo.test import parallel_api_test, parallel_seed_test

    scn = crossing()
    parallel_api_test(make_pettingzoo_env(scn, comm), num_cycles=200)
    parallel_seed_test(lambda: make_pettingzoo_env(scn, comm), num_cycles=50)


def test_pettingzoo_is_the_same_round_as_torchrl():
    pz = make_pettingzoo_env(crossing("radio.downlink.power_dbm=34"), "raw", seed=3)
    tr = torchrl_env("radio.downlink.power_dbm=34", num_envs=1, seed=3)
    obs, _ = pz.reset()
    td = tr.reset()
    gen = torch.Generator().manual_seed(4)
    for _ in range(5):
        for agent, o in obs.items():
            i = int(agent.split("_")[1])
            for key, value in o.items():
                assert np.array_equal(value, td["agents", key][0, i].numpy()), key
        a = actions(tr, gen)
        obs, rew, *_ = pz.step({f"uav_{i}": a[0, i].numpy() for i in range(N)})
        td = step(tr, td, a)
        assert rew["uav_0"] == float(td["agents", "reward"][0, 0])


def test_the_example_trains_and_writes_its_outputs(tmp_path):
    """examples/train_mappo_raw.py end to end at a toy size: one batch, then its curve and
    its message ablation (the long run is the lead's)."""
    pytest.importorskip("torchrl")
    import importlib.util

    spec = importlib.util.spec_from_file_location(
        "train_mappo_raw", ROOT / "examples" / "train_mappo_raw.py")
    example = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(example)
    import sys

    argv = ["train_mappo_raw.py", "--minutes", "0", "--envs", "4", "--steps", "4",
            "--eval-episodes", "2", "--ablation-episodes", "2", "--hidden", "16",
            "--out", str(tmp_path), "--set", f"world.num_uavs={N}", "--set",
            "world.horizon_s=4"]
    old, sys.argv = sys.argv, argv
    try:
        example.main()
    finally:
        sys.argv = old
    for name in ("curve.csv", "curve.png", "ablation.csv", "policy.pt"):
        assert (tmp_path / name).stat().st_size > 0
    rows = (tmp_path / "ablation.csv").read_text().splitlines()
    assert rows[0].startswith("vectors,") and [r.split(",")[0] for r in rows[1:]] == [
        "delivered", "zeroed"]
