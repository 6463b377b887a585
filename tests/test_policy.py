"""Policy files: weights-only round trip, identical actions, clear errors."""

import pytest
import torch

from cosim.policy import Policy, load_shipped


@pytest.mark.parametrize("method", ["vanilla", "mha3", "isha1"])
def test_save_load_gives_identical_actions(tmp_path, method):
    pol = Policy.fresh(method, 4, seed=3)
    pol.save(tmp_path / "p.pt")
    state = torch.load(tmp_path / "p.pt", weights_only=True)  # plain data only
    assert state["method"] == method
    back = Policy.load(tmp_path / "p.pt")
    obs = torch.randn(5, 4, 4)
    for p in (pol, back):
        x = p.agents.actor_embed(obs)
        m, _ = p.helper("policy", x)
        a, _ = p.agents.act(x, m, deterministic=True)
        p.result = a
    torch.testing.assert_close(pol.result, back.result, rtol=0, atol=0)


def test_fresh_is_seeded():
    a = Policy.fresh("isha3", 4, seed=1).agents.policy.encoder
    b = Policy.fresh("isha3", 4, seed=1).agents.policy.encoder
    c = Policy.fresh("isha3", 4, seed=2).agents.policy.encoder
    sa, sb, sc = (list(x.state_dict().values())[0] for x in (a, b, c))
    assert torch.equal(sa, sb) and not torch.equal(sa, sc)


def test_bad_files_are_clear_errors(tmp_path):
    with pytest.raises(ValueError, match="no such policy"):
        Policy.load(tmp_path / "missing.pt")
    (tmp_path / "junk.pt").write_bytes(b"not a policy")
    with pytest.raises(ValueError, match="cannot load policy"):
        Policy.load(tmp_path / "junk.pt")
    torch.save({"format": "other"}, tmp_path / "other.pt")
    with pytest.raises(ValueError, match="not a uav-cosim-policy"):
        Policy.load(tmp_path / "other.pt")
    with pytest.raises(ValueError, match="no shipped policy for 'mha7'"):
        load_shipped("mha7")
