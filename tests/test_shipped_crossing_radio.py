"""The shipped radio-trained crossing policies (cosim/policies/crossing_radio/) fly the radio
more safely than the perfect-channel ones, because they were trained under it: the mechanism,
not only the outcome.

Every policy flies the same 100 held-out starts of the evaluation stream through the batched
control round. At the gate powers (part of the downlinks stale) the radio-trained policy must
be safer than the shipped perfect-channel one *and* than the control, the same fine-tuning (same
start, reward, recipe and updates) under the perfect channel (results/crossing_radio/control/):
the control takes the reward's part away, what is left is the radio's. Held for the two methods
whose advantage over the control stands on both streams of 200 starts (README there). At 48 dBm
the radio-trained policies must still read their messages: zeroing them raises the risk.
"""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from cosim import scenario as S
from cosim.jobs.evaluate import rollout
from cosim.plant.metrics import summarize
from cosim.policy import Policy, load_shipped

CONTROL = Path(__file__).resolve().parents[1] / "results" / "crossing_radio" / "control"
GATE_POWER = {"vanilla": 44, "isha3": 32}
EPISODES = 100


def _fly(method: str, power: float, policy: Policy, messages: str = "perfect"):
    scn = S.load(S.builtin_path("crossing_radio"), [f"radio.downlink.power_dbm={power}"])
    run = rollout(scn, policy, EPISODES, None, messages=messages, channel="emulated")
    return summarize(run)["collision_risk"]


@pytest.fixture(scope="module")
def one_thread():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # as the README's numbers; restored below
    yield
    torch.set_num_threads(threads)


@pytest.mark.slow
@pytest.mark.parametrize("method", list(GATE_POWER))
def test_the_radio_trained_policy_is_safer_than_its_control_at_the_gate_power(one_thread, method):
    power = GATE_POWER[method]
    risk = {"radio": _fly(method, power, load_shipped(method, "crossing_radio")),
            "perfect": _fly(method, power, load_shipped(method, "crossing")),
            "control": _fly(method, power, Policy.load(CONTROL / f"{method}.pt"))}
    assert risk["radio"] < 0.95 * risk["perfect"], risk
    assert risk["radio"] < 0.95 * risk["control"], risk


@pytest.mark.slow
@pytest.mark.parametrize("method", ["isha3", "isha1"])
def test_the_radio_trained_policy_still_reads_its_messages(one_thread, method):
    pol = load_shipped(method, "crossing_radio")
    assert _fly(method, 48, pol, "zero") > 1.3 * _fly(method, 48, pol)
