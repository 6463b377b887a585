"""The SimPy link emulator on a fixed-rate test link: times, aborts, phase ends, ages."""

import numpy as np
import pytest

import netmodel as nm
from cosim import scenario as S
from cosim.link.access import Access
from cosim.link.channel import FixedRateChannel, RadioChannel
from cosim.link.emulator import HeldCopies, LinkEmulator, make_transfers


def test_phase_times_and_aborts_by_hand():
    # 10 kbit/s for every UAV, cap 0.5 s.
    link = FixedRateChannel(10_000).state(np.zeros((3, 2)), 30.0)
    emu = LinkEmulator()
    ul = make_transfers("ul", 0, link, [2016, 2016, 4000], [160, 160, 160], 40.0, 0.5)
    delivered_at = {}
    res = emu.run_phase(ul, on_deliver=lambda t: delivered_at.setdefault(t.uav, emu.now))
    # 2176 bits / 10 kb/s = 0.2176 s; 4160 bits = 0.416 s; all within the cap.
    assert delivered_at == pytest.approx({0: 0.2176, 1: 0.2176, 2: 0.416})
    assert res.duration_s == pytest.approx(0.416)
    dl = make_transfers("dl", 0, link, [6048, 672, 672], [160, 160, 160], 30.0, 0.5, "payload")
    res2 = emu.run_phase(dl)
    # payload only: 6048 bits = 0.6048 s > 0.5 -> aborted at the cap; 672 bits = 0.0672 s.
    assert [t.delivered for t in dl] == [False, True, True]
    assert dl[0].airtime_s == 0.5 and dl[0].t_deliver_s is None
    assert dl[1].t_deliver_s == pytest.approx(0.416 + 0.0672)
    assert res2.duration_s == pytest.approx(0.5)
    # Control interval = max(T_min, UL + DL) = 0.916 s; energy = P_T * airtime.
    assert max(0.1, res.duration_s + res2.duration_s) == pytest.approx(0.916)
    assert dl[0].energy_j == pytest.approx(1.0 * 0.5)  # 30 dBm = 1 W, spent up to the cap
    assert ul[2].energy_j == pytest.approx(10.0 * 0.416)  # 40 dBm = 10 W
    emu.advance_to(1.0)
    assert emu.now == 1.0


def test_held_copies_ages():
    held = HeldCopies(2)
    held.deliver(0, b"x", generated_at_s=0.0, at_s=0.2)
    assert held.has(0) and not held.has(1)
    age = held.age_s(0.7)
    assert age[0] == pytest.approx(0.7) and np.isnan(age[1])


def test_record_satisfies_the_trace_invariants():
    link = FixedRateChannel(1000).state(np.zeros((2, 2)), 30.0)
    transfers = make_transfers("ul", 3, link, [100, 2000], [0, 0], 20.0, 1.0)
    LinkEmulator().run_phase(transfers)
    for t in transfers:
        rec = t.record()
        assert rec["delivered"] == (rec["timed_bits"] / rec["rate_bps"] <= rec["max_delay_s"])
        if rec["delivered"]:
            assert rec["airtime_s"] == pytest.approx(rec["timed_bits"] / rec["rate_bps"])
        assert rec["round"] == 3


def test_radio_channel_matches_netmodel():
    scn = S.from_dict({})
    ch = RadioChannel(scn.radio, 50.0, np.random.default_rng(0))
    pos = np.array([[0.0, 0.0], [900.0, 1000.0]])
    st = ch.state(pos, 27.0)
    pl = nm.pathloss_db(np.array([np.hypot(1000, 1000), 100.0]), 50.0, 10.0, 2.0, True)
    np.testing.assert_allclose(st.pathloss_db, pl)
    np.testing.assert_allclose(st.rate_bps, nm.rate_bps(27.0, pl, 5e6, -100.0))
    assert st.los.all()


@pytest.mark.parametrize("los_model, shadowing", [("los", False), ("probabilistic", True)])
def test_a_uav_beyond_the_models_4_km_gets_no_rate_and_changes_no_other_link(los_model,
                                                                                shadowing):
    """Beyond the TR's aerial validity the link carries nothing (its transfers abort at the
    cap) instead of the run failing; the UAVs in range get exactly what they got before, the
    random draws included."""
    scn = S.from_dict({"radio": {"los_model": los_model, "shadowing": shadowing}})
    inside = np.array([[0.0, 0.0], [900.0, 1000.0], [1000.0 - 3999.0, 1000.0]])
    far = inside.copy()
    far[2, 0] = 1000.0 - 4000.5  # 4000.5 m from the BS
    alone = RadioChannel(scn.radio, 50.0, np.random.default_rng(3)).state(inside, 27.0)
    st = RadioChannel(scn.radio, 50.0, np.random.default_rng(3)).state(far, 27.0)
    assert alone.rate_bps[2] > 0
    assert st.rate_bps[2] == 0.0 and st.pathloss_db[2] == np.inf and not st.los[2]
    np.testing.assert_array_equal(st.pathloss_db[:2], alone.pathloss_db[:2])
    np.testing.assert_array_equal(st.rate_bps[:2], alone.rate_bps[:2])
    emu = LinkEmulator(3)
    (t,) = make_transfers("ul", 0, st, [2016] * 3, [0] * 3, 40.0, 0.5, uavs=[2])
    emu.run_phase([t])
    assert not t.delivered and t.airtime_s == 0.5


def test_the_emulator_keeps_the_radio_books_ages_and_energy_per_uav_and_direction():
    # 10 kbit/s, caps 0.5 s. Round 0: both uplinks delivered (2000 bit: 0.2 s); round 1 at
    # t = 1: UAV 1's uplink (8000 bit: 0.8 s) is aborted, so the helper still holds its
    # round-0 copy made at t = 0.
    emu = LinkEmulator(2, FixedRateChannel(10_000))
    frames = {0: (2000, 0, b"a"), 1: (2000, 0, b"b")}
    got = []
    ul = emu.exchange("ul", 0, np.zeros((2, 2)), frames, 30.0, 0.5, "payload", 0.0,
                      forward=lambda t: got.append((t.uav, t.payload, emu.now)))
    assert got == [(0, b"a", pytest.approx(0.2)), (1, b"b", pytest.approx(0.2))]
    emu.settle(ul, emu.now)
    assert [t.age_s for t in ul] == pytest.approx([0.2, 0.2])
    emu.advance_to(1.0)
    ul = emu.exchange("ul", 1, np.zeros((2, 2)), {0: (2000, 0, b""), 1: (8000, 0, b"")},
                      30.0, 0.5, "payload", 1.0)
    emu.settle(ul, emu.now)
    assert [t.delivered for t in ul] == [True, False]
    assert [t.age_s for t in ul] == pytest.approx([0.5, 1.5])
    dl = emu.exchange("dl", 1, np.zeros((2, 2)), {0: (1000, 0, b"")}, 20.0, 0.5, "payload",
                      1.5)
    emu.settle(dl, emu.now)
    assert dl[0].age_s == pytest.approx(0.1)
    # 30 dBm = 1 W on the uplink, 20 dBm = 0.1 W on the downlink; an abort spends the cap
    np.testing.assert_allclose(emu.energy_j, [[0.4, 0.1 * 0.1], [0.2 + 0.5, 0.0]])


class _TwoArgChannel:
    """A channel of the old protocol, state(positions_m, power_dbm) only."""

    def state(self, positions_m, power_dbm):
        return FixedRateChannel(10_000).state(positions_m, power_dbm)


def test_a_channel_without_a_band_serves_orthogonal_access_only():
    frames = {0: (1000, 0, b"")}
    emu = LinkEmulator(1, _TwoArgChannel())
    (t,) = emu.exchange("ul", 0, np.zeros((1, 2)), frames, 30.0, 0.5, "payload", 0.0)
    assert t.t_deliver_s == pytest.approx(0.1) and t.record()["bandwidth_hz"] is None
    shared = LinkEmulator(1, _TwoArgChannel(), access=Access("fdma", bandwidth_hz=1e6))
    with pytest.raises(ValueError, match="orthogonal access only"):
        shared.exchange("ul", 0, np.zeros((1, 2)), frames, 30.0, 0.5, "payload", 0.0)
    with pytest.raises(ValueError, match="orthogonal access only"):
        FixedRateChannel(10_000).state(np.zeros((1, 2)), 30.0, bandwidth_hz=1e6)
