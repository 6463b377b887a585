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


# ---------------------------------------------------------------------------- packets

from cosim.link.packets import AUTO_BLER, PacketModel  # noqa: E402

# 10 kbit/s; 100-byte packets (800 bit) with a 10-byte header (80 bit). A message of 2000
# timed bits is 3 packets: 800 + 800 + 400 bit of it, 2240 bit on air with the headers.
NEVER, ALWAYS = -1000.0, 1000.0  # thresholds that force BLER to 0 and to 1 (SNR 10 dB)


def _packet_emu(threshold_db, snr_db=10.0, access=None, rates=10_000, seed=0):
    model = PacketModel(100, 10, threshold_db, 1.0)
    ch = FixedRateChannel(rates, bandwidth_hz=1e6, access=access, snr_db=snr_db, packets=model,
                          packet_rng=np.random.default_rng(seed))
    return LinkEmulator(len(np.atleast_1d(snr_db)) if np.ndim(snr_db) else 1, ch)


def _one(emu, bits=2000, cap=0.5, power=30.0):
    return emu.exchange("ul", 0, np.zeros((emu.n, 2)), {m: (bits, 0, b"") for m in range(emu.n)},
                        power, cap, "payload", 0.0)


def test_packets_without_erasures_take_the_message_plus_the_headers_by_hand():
    emu = _packet_emu(NEVER)
    (t,) = _one(emu)
    assert (t.packets, t.retransmissions, t.delivered) == (3, 0, True)
    assert t.airtime_s == pytest.approx(0.224) and t.t_deliver_s == pytest.approx(0.224)
    assert t.timed_bits == 2000  # the headers go on air, not into timed_bits
    emu.settle([t], emu.now)
    assert emu.energy_j[0, 0] == pytest.approx(1.0 * 0.224)  # 30 dBm = 1 W
    rec = t.record()
    assert (rec["packets"], rec["retransmissions"]) == (3, 0)


def test_packets_always_erased_are_resent_until_the_cap_by_hand():
    # BLER 1: packet 0 (880 bit = 0.088 s a try) is sent over and over; tries start at
    # 0, 0.088, ..., 0.44: 6 on air (the 6th cut at 0.5), 5 of them retransmissions.
    emu = _packet_emu(ALWAYS)
    (t,) = _one(emu)
    assert (t.delivered, t.t_deliver_s, t.packets, t.retransmissions) == (False, None, 3, 5)
    assert t.airtime_s == 0.5 and emu.now == 0.5
    emu.settle([t], emu.now)
    assert emu.energy_j[0, 0] == 1.0 * 0.5  # P_T x the cap


def test_retransmissions_cost_airtime_and_energy():
    # BLER 1/2 (threshold at the SNR), one message of 40 full packets (32 000 bit; 880 bit a try
    # with its header): the airtime is every try's, (packets + retransmissions) x 0.088 s.
    emu = _packet_emu(10.0, seed=3)
    (t,) = _one(emu, bits=32_000, cap=100.0, power=40.0)
    assert t.delivered and t.packets == 40 and t.retransmissions > 10
    assert t.airtime_s == pytest.approx((40 + t.retransmissions) * 0.088)
    emu.settle([t], emu.now)
    assert emu.energy_j[0, 0] == pytest.approx(10.0 * (40 + t.retransmissions) * 0.088)
    assert emu.energy_j[0, 0] > 10.0 * 40 * 0.088  # more than without erasures
    # same seed, same tries
    (again,) = _one(_packet_emu(10.0, seed=3), bits=32_000, cap=100.0, power=40.0)
    assert again.retransmissions == t.retransmissions


@pytest.mark.parametrize("schedule, starts, delivered, retx", [
    # round robin: UAV 0 (BLER 1) holds the band to the cap; UAV 1 never starts
    ("round_robin", [0.0, None], [False, False], [5, 0]),
    # shortest first by airtime without erasures: UAV 1 (1000 bit: 2 packets, 1160 bit =
    # 0.116 s) first, then UAV 0 from 0.116 (tries of 0.088 s: 5 start before 0.5)
    ("shortest_first", [0.116, 0.0], [False, True], [4, 0]),
])
def test_tdma_a_transfer_keeps_the_band_until_its_message_is_done_or_its_cap(
        schedule, starts, delivered, retx):
    emu = _packet_emu(0.0, snr_db=[-1000.0, 1000.0], access=Access("tdma", schedule, 1e6))
    tr = emu.exchange("ul", 0, np.zeros((2, 2)), {0: (2000, 0, b""), 1: (1000, 0, b"")}, 30.0,
                      0.5, "payload", 0.0)
    assert [t.t_start_s for t in tr] == pytest.approx(starts)
    assert [t.delivered for t in tr] == delivered
    assert [t.retransmissions for t in tr] == retx
    assert [t.packets for t in tr] == [3, 2]
    assert sum(t.airtime_s for t in tr) == pytest.approx(0.5)  # the band busy to the cap
    assert emu.now == 0.5


def _erasure_table(model_radio: dict, n_packets: int = 20_000):
    """(SNR, model BLER, measured erasure fraction, tries) at three distances on the UL."""
    r = S.from_dict({"radio": {"packet_bytes": 1, **model_radio}}).radio
    ch = RadioChannel(r, 50.0, np.random.default_rng(np.random.SeedSequence([21, 1])))
    emu = LinkEmulator(3, ch)
    pos = np.array([[900.0, 1000.0], [500.0, 1000.0], [0.0, 1000.0]])  # 100, 500, 1000 m
    per_round = 1000  # 8000-bit messages: 1000 one-byte packets
    tr = [t for k in range(n_packets // per_round)
          for t in emu.exchange("ul", k, pos, {m: (8 * per_round, 0, b"") for m in range(3)},
                                40.0, 1e9, "payload", emu.now)]
    rows = []
    for m in range(3):
        mine = [t for t in tr if t.uav == m]
        assert all(t.delivered and t.packets == per_round for t in mine)
        retx = sum(t.retransmissions for t in mine)
        snr = mine[0].snr_db
        thr = r.bler_threshold_db
        model = AUTO_BLER if thr == "auto" else 1 / (1 + np.exp(r.bler_slope_per_db * (snr - thr)))
        rows.append((snr, model, retx / (n_packets + retx), n_packets + retx))
    return rows


@pytest.mark.parametrize("model_radio", [
    {"bler_threshold_db": -20.0, "bler_slope_per_db": 0.3},  # BLER 0.02 / 0.62 / 0.92
    {},  # auto: 0.1 at every SNR
])
def test_the_packet_erasure_rate_matches_the_model_at_three_snrs(model_radio):
    # every try is a Bernoulli trial with the model's BLER: the erased fraction of the tries is
    # within the binomial 99 % bound 2.576 sqrt(q (1 - q) / tries)
    rows = _erasure_table(model_radio)
    assert [round(s, 1) for s, *_ in rows] == [-7.4, -21.7, -28.1]
    for _snr, q, measured, tries in rows:
        assert abs(measured - q) <= 2.576 * np.sqrt(q * (1 - q) / tries)


def test_packet_keys_are_checked_and_reach_the_channel():
    r = S.from_dict({"radio": {"packet_bytes": 125, "packet_header_bytes": 8,
                               "bler_threshold_db": -3.5, "bler_slope_per_db": 1.5}}).radio
    ch = RadioChannel(r, 50.0, np.random.default_rng(0))
    assert ch.packets == PacketModel(125, 8, -3.5, 1.5) and ch.packet_rng is not None
    off = S.from_dict({}).radio
    assert (off.packet_bytes, off.packet_header_bytes, off.bler_threshold_db) == (None, 0, "auto")
    assert not PacketModel.of(off).enabled and not PacketModel(0).enabled
    assert RadioChannel(off, 50.0, np.random.default_rng(0)).packet_rng is None
    for key, bad in (("packet_bytes", -1), ("packet_header_bytes", -1),
                     ("bler_threshold_db", "soft"), ("bler_slope_per_db", 0),
                     ("packet_bytes", True)):
        with pytest.raises(S.ScenarioError, match=f"radio.{key}"):
            S.from_dict({"radio": {key: bad}})


def test_packets_leave_the_channel_draws_as_they_were():
    # probabilistic LoS with shadowing: the same path losses with packets on as off (the
    # erasures draw from a generator of their own)
    def losses(radio):
        r = S.from_dict({"radio": {"los_model": "probabilistic", "shadowing": True, **radio}}).radio
        emu = LinkEmulator(3, RadioChannel(r, 50.0, np.random.default_rng(
            np.random.SeedSequence([7, 1]))))
        pos = np.array([[100.0, 900.0], [600.0, 700.0], [900.0, 990.0]])
        return [t.pathloss_db for k in range(3) for d in ("ul", "dl")
                for t in emu.exchange(d, k, pos, {m: (2016, 160, b"") for m in range(3)}, 40.0,
                                      0.5, "payload+header", emu.now)]
    assert losses({}) == losses({"packet_bytes": 50, "bler_threshold_db": -30.0})
