"""A shared-parameter policy flies any N (`Policy.for_uavs`): the same weights rebuilt for
another number of UAVs, in evaluation and in the co-simulation (direct calls, node processes);
Vanilla, whose message grows with N, and per-agent policies are refused naming
`world.num_uavs`."""

from __future__ import annotations

import pandas as pd
import pytest
import torch

from cosim import scenario as S
from cosim.cli import main
from cosim.errors import UserError
from cosim.policy import Policy, load_shipped

CROSSING = str(S.builtin_path("crossing"))


@pytest.fixture(scope="module")
def shared_isha1():
    pol = load_shipped("isha1", "crossing")
    assert pol.agents.shared and pol.num_uavs == 16
    return pol


def test_the_rebuilt_policy_is_the_same_networks(shared_isha1):
    """At N = 32 with the 16 extra UAVs landed (silent: they enter nobody's message), the first
    16 get the messages and actions the N = 16 policy gives them. The extra UAVs are then
    switched on: the messages of the first 16 move, so the rebuilt helper does read them."""
    big = shared_isha1.for_uavs(32)
    assert big.num_uavs == 32 and big.meta["trained_num_uavs"] == 16
    assert shared_isha1.for_uavs(16) is shared_isha1
    g = torch.Generator().manual_seed(3)
    obs = torch.randn(5, 32, shared_isha1.agents.obs_dim, generator=g)
    flying = torch.zeros(5, 32, dtype=torch.bool)
    flying[:, :16] = True
    with torch.no_grad():
        x16 = shared_isha1.agents.actor_embed(obs[:, :16])
        m16 = shared_isha1.helper("policy", x16)[0]
        mean16, _ = shared_isha1.agents.policy_params(x16, m16)
        x32 = big.agents.actor_embed(obs)
        m32 = big.helper("policy", x32, flying)[0]
        mean32, _ = big.agents.policy_params(x32, m32)
        m_all = big.helper("policy", x32)[0]
    assert torch.allclose(m32[:, :16], m16, atol=1e-5)
    assert torch.allclose(mean32[:, :16], mean16, atol=1e-5)
    assert (m_all[:, :16] - m16).abs().max() > 1e-2


def test_vanilla_and_per_agent_policies_are_refused_at_another_n(tmp_path, capsys):
    scn = S.load(CROSSING)
    van = Policy.fresh("vanilla", 8, obs_dim=scn.world.obs_dim, share_parameters=True)
    with pytest.raises(UserError, match="world.num_uavs.*vanilla's message carries"):
        van.for_uavs(16)
    per_agent = Policy.fresh("isha1", 8, obs_dim=scn.world.obs_dim)
    with pytest.raises(UserError, match="world.num_uavs.*per agent"):
        per_agent.for_uavs(4)
    isha3 = Policy.fresh("isha3", 8, obs_dim=scn.world.obs_dim, share_parameters=True)
    with pytest.raises(UserError, match="world.num_uavs.*at least 4 agents"):
        isha3.for_uavs(3)
    path = tmp_path / "vanilla.pt"
    van.save(path)
    rc = main(["run", CROSSING, "--out", str(tmp_path / "x"), "--quiet", "--no-sweep",
               "--set", "method=vanilla", "--policy", str(path), "--set", "world.num_uavs=4"])
    err = capsys.readouterr().err
    assert rc == 2 and "world.num_uavs" in err and "Traceback" not in err
    assert not (tmp_path / "x").exists()


def _run(tmp_path, name, n, *extra):
    out = tmp_path / name
    rc = main(["run", CROSSING, "--out", str(out), "--episodes", "1", "--set", "method=isha1",
               "--quiet", "--no-sweep", "--no-trace", "--set", f"world.num_uavs={n}",
               "--set", "world.horizon_s=8", *extra])
    assert rc == 0
    return pd.read_csv(out / "episodes.csv")


@pytest.mark.slow
def test_the_shipped_shared_policy_flies_4_8_and_16_in_the_cosimulation(tmp_path):
    for n in (4, 8, 16):
        ep = _run(tmp_path, f"n{n}", n, "--transport", "direct")
        assert len(ep) == 1 and ep.loc[0, "rounds"] > 5
        assert ep.loc[0, "energy_dl_j"] > 0  # every UAV's downlink went out at this N


@pytest.mark.processes
@pytest.mark.slow
@pytest.mark.zenoh
def test_node_processes_rebuild_the_shared_policy_for_the_runs_n(tmp_path):
    """The node processes load the N = 16 file and rebuild it for N = 4 (`--num-uavs`): the same
    physics as direct calls."""
    cols = ["travel_time_mean_s", "collision_risk", "rounds", "energy_ul_j", "energy_dl_j"]
    direct = _run(tmp_path, "direct", 4, "--transport", "direct")
    procs = _run(tmp_path, "procs", 4, "--processes", "--agents-per-process", "2")
    pd.testing.assert_frame_equal(procs[cols], direct[cols])


# ------------------------------------------------------------------ the geometry at another N
def _crossing_at(n, *extra):
    return S.load(CROSSING, ["world.start.crossing_reference_uavs=8", f"world.num_uavs={n}",
                             *extra])


def test_the_crossing_circle_grows_with_the_root_of_n():
    """Radius, its jitter and the horizon grow with sqrt(N / 8); the validated scenario holds
    the values for its N (reloading it changes nothing); a sweep over N scales each cell."""
    ref = _crossing_at(8).world
    for n in (4, 12, 16):
        w = _crossing_at(n).world
        f = (n / 8) ** 0.5
        assert w.start.crossing_radius_m == pytest.approx(ref.start.crossing_radius_m * f)
        assert w.start.crossing_radius_jitter_m == pytest.approx(
            ref.start.crossing_radius_jitter_m * f)
        assert w.horizon_s == pytest.approx(ref.horizon_s * f)
        assert w.start.crossing_reference_uavs == n
        assert S.from_dict(_crossing_at(n).model_dump(mode="json")).world == w
    uniform = S.load(CROSSING, ["world.start.mode=uniform", "world.num_uavs=16"]).world
    assert uniform.horizon_s == ref.horizon_s  # only the crossing start is scaled
    plain = S.load(CROSSING, ["world.start.crossing_reference_uavs=null",
                            "world.num_uavs=32"]).world  # no reference: used as written
    assert plain.start.crossing_radius_m == S.load(CROSSING).world.start.crossing_radius_m
    swept = S.load(CROSSING, ["world.start.crossing_reference_uavs=8",
                              "sweep={world.num_uavs: [4, 16]}"])
    radii = [c.world.start.crossing_radius_m for _, c in S.expand(swept)]
    assert radii == pytest.approx([ref.start.crossing_radius_m * f for f in (0.5 ** 0.5, 2 ** 0.5)])


def test_the_reference_leaves_the_training_hash_at_its_own_n():
    from cosim.jobs.checkpoint import training_hash

    # the shipped policies were trained with the reference off at the scenario's N = 16
    at_16 = S.load(CROSSING, ["world.start.crossing_reference_uavs=null"])
    assert training_hash(at_16) == training_hash(S.load(CROSSING))
    assert training_hash(_crossing_at(8)) != training_hash(S.load(CROSSING))
