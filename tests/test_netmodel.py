"""netmodel against values computed by hand from TR 36.777 / TR 38.901, plus properties."""

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

import netmodel as nm

# Shared logs for the paper geometry (h_UT = 50 m, h_BS = 10 m, fc = 2 GHz):
#   log10(50) = 1.698970004, 20 log10(2) = 6.020599913.


def test_aerial_los_and_nlos_by_hand_at_1000m():
    # d3D = sqrt(1000^2 + 40^2) = 1000.799680, log10 d3D = 3.000347155
    # FSPL   = 32.45 + 20*3.000347155 + 6.020600                         = 98.477543
    # LoS    = 30.9 + (22.25 - 0.5*1.698970)*3.000347155 + 6.020600
    #        = 30.9 + 21.400515*3.000347155 + 6.020600                   = 101.129574
    #   -> max(FSPL, LoS) = 101.129574
    # NLoS   = 32.4 + (43.2 - 7.6*1.698970)*3.000347155 + 6.020600
    #        = 32.4 + 30.287828*3.000347155 + 6.020600                   = 129.294598
    assert nm.pathloss_db(1000.0, 50.0, 10.0, 2.0, True) == pytest.approx(101.129574, abs=0.01)
    assert nm.pathloss_db(1000.0, 50.0, 10.0, 2.0, False) == pytest.approx(129.294598, abs=0.01)


def test_free_space_wins_close_to_the_bs_at_high_altitude():
    # h = 300 m, d2D = 10 m: d3D = sqrt(100 + 290^2) = 290.172363, log10 = 2.462655
    # FSPL = 32.45 + 49.253104 + 6.020600 = 87.723704
    # LoS formula = 30.9 + (22.25 - 0.5*2.477121)*2.462655 + 6.020600
    #             = 30.9 + 21.011439*2.462655 + 6.020600 = 88.667148  -> LoS formula wins
    # At d2D = 10 m and h = 25 m: d3D = sqrt(100+225) = 18.027756, log10 = 1.255943
    # FSPL = 32.45 + 25.118860 + 6.020600 = 63.589460
    # LoS formula = 30.9 + (22.25 - 0.5*1.397940)*1.255943 + 6.020600
    #             = 30.9 + 21.551030*1.255943 + 6.020600 = 63.987386 -> still the formula
    assert nm.pathloss_db(10.0, 300.0, 10.0, 2.0, True) == pytest.approx(88.667148, abs=0.01)
    assert nm.pathloss_db(10.0, 25.0, 10.0, 2.0, True) == pytest.approx(63.987386, abs=0.01)
    # Where the LoS formula would drop below free space, the max keeps FSPL.
    d3d = np.sqrt(10.0**2 + 290.0**2)
    fspl = 32.45 + 20 * np.log10(d3d) + 20 * np.log10(2.0)
    assert nm.pathloss_db(10.0, 300.0, 10.0, 2.0, True) >= fspl


def test_aerial_los_probability_by_hand():
    # d1 = max(294.05*1.698970 - 432.94, 18) = 66.635130
    # p1 = 233.98*1.698970 - 0.95            = 396.572998
    # d2D = 1000: 66.635130/1000 + exp(-1000/396.572998)*(1 - 0.066635)
    #           = 0.066635 + 0.080332*0.933365 = 0.141615
    assert nm.los_probability(1000.0, 50.0) == pytest.approx(0.141615, abs=2e-5)
    assert nm.los_probability(60.0, 50.0) == 1.0  # d2D <= d1


def test_terrestrial_fallback_by_hand():
    # h = 20 m (<= 22.5 m): TR 38.901 UMi street canyon.
    # d'BP = 4*(10-1)*(20-1)*2e9/c = 4563.157 m, so d2D = 100 m uses PL1.
    # d3D = sqrt(100^2 + 10^2) = 100.498756, log10 = 2.002166
    # PL1  = 32.4 + 21*2.002166 + 6.020600                         = 80.466088
    # NLoS = 35.3*2.002166 + 22.4 + 21.3*0.301030 - 0.3*(20-1.5)
    #      = 70.676463 + 22.4 + 6.411939 - 5.55                    = 93.938402
    # P_LoS = 18/100 + exp(-100/36)*(1 - 0.18) = 0.18 + 0.062177*0.82 = 0.230985
    assert nm.pathloss_db(100.0, 20.0, 10.0, 2.0, True) == pytest.approx(80.466088, abs=0.01)
    assert nm.pathloss_db(100.0, 20.0, 10.0, 2.0, False) == pytest.approx(93.938402, abs=0.01)
    assert nm.los_probability(100.0, 20.0) == pytest.approx(0.230985, abs=2e-5)
    # Beyond the breakpoint (h = 20 m, d2D = 5000 m > 4563 m) PL2 applies:
    # d3D = 5000.01, PL2 = 32.4 + 40*3.698971 + 6.020600 - 9.5*log10(4563.157^2 + 10^2)
    #     = 32.4 + 147.958835 + 6.020600 - 9.5*7.318533 = 116.853373
    assert nm.pathloss_db(5000.0, 20.0, 10.0, 2.0, True) == pytest.approx(116.853373, abs=0.01)


def test_los_probability_jumps_at_22_5_m_as_the_tr_defines():
    # h = 22.5 m (terrestrial): 18/300 + exp(-300/36)*(1 - 0.06) = 0.060226
    # h just above (aerial): d1 = max(294.05*1.352184 - 432.94, 18) = 18,
    #   p1 = 233.98*1.352184 - 0.95 = 315.434; 0.06 + exp(-300/315.434)*0.94 = 0.423148
    assert nm.los_probability(300.0, 22.5) == pytest.approx(0.060226, abs=2e-5)
    assert nm.los_probability(300.0, 22.5001) == pytest.approx(0.423148, abs=2e-5)


def test_rate_and_transfer_time_by_hand():
    # P_N B = -100 dBm/Hz + 10 log10(5e6) = -33.0103 dBm; L = 104 dB, P_T = 27 dBm
    # SNR = 27 - 104 + 33.0103 = -43.9897 dB = 3.99097e-5
    # R = 5e6 * log2(1 + 3.99097e-5) = 5e6 * 5.75757e-5 = 287.877 bit/s
    r = nm.rate_bps(27.0, 104.0, 5e6, -100.0)
    assert r == pytest.approx(287.877, rel=1e-4)
    assert nm.transfer_time_s(2016, r) == pytest.approx(2016 / 287.877, rel=1e-4)
    assert nm.snr_db(27.0, 104.0, 5e6, -100.0) == pytest.approx(-43.9897, abs=1e-4)
    assert nm.transfer_time_s(100, 0.0) == np.inf


def test_paper_regime_from_design():
    # DESIGN.md: 2016 bits take about 7.6 s at 27 dBm and 0.38 s at 40 dBm at the corner.
    pl = nm.pathloss_db(np.hypot(1000, 1000), 50.0, 10.0, 2.0, True)
    assert nm.transfer_time_s(2016, nm.rate_bps(27, pl, 5e6, -100)) == pytest.approx(7.6, abs=0.1)
    assert nm.transfer_time_s(2016, nm.rate_bps(40, pl, 5e6, -100)) == pytest.approx(0.38, abs=0.01)


def test_energy_is_power_times_airtime():
    # 30 dBm = 1 W; 0.25 s -> 0.25 J. 40 dBm = 10 W.
    assert nm.airtime_energy_j(30.0, 0.25) == pytest.approx(0.25)
    assert nm.airtime_energy_j(40.0, 0.1) == pytest.approx(1.0)


def test_shadowing_is_seeded_and_has_the_tr_std():
    # LoS at h=50: sigma = max(5*exp(-0.5), 2) = 3.032653 dB; NLoS 8 dB.
    assert nm.shadowing_std_db(50.0, True) == pytest.approx(3.032653, abs=1e-6)
    assert nm.shadowing_std_db(50.0, False) == 8.0
    assert nm.shadowing_std_db(200.0, True) == 2.0
    d = np.full(20000, 500.0)
    a = nm.pathloss_db(d, 50.0, los=True, shadowing=True, rng=np.random.default_rng(1))
    b = nm.pathloss_db(d, 50.0, los=True, shadowing=True, rng=np.random.default_rng(1))
    np.testing.assert_array_equal(a, b)
    mean = nm.pathloss_db(500.0, 50.0, los=True)
    assert np.std(a - mean) == pytest.approx(3.032653, rel=0.03)
    with pytest.raises(ValueError, match="rng"):
        nm.pathloss_db(500.0, 50.0, shadowing=True)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(d2d_m=100.0, h_uav_m=301.0), "h_uav_m above 300"),
        (dict(d2d_m=4001.0, h_uav_m=50.0), "beyond 4000"),
        (dict(d2d_m=-1.0, h_uav_m=50.0), ">= 0"),
        (dict(d2d_m=100.0, h_uav_m=1.0), "below 1.5"),
        (dict(d2d_m=np.nan, h_uav_m=50.0), "finite"),
    ],
)
def test_outside_validity_is_a_clear_error(kwargs, match):
    with pytest.raises(ValueError, match=match):
        nm.pathloss_db(**kwargs)


def test_minimum_distance_is_clamped():
    assert nm.pathloss_db(0.0, 50.0) == nm.pathloss_db(nm.MIN_D2D_M, 50.0)
    assert nm.pathloss_db(3.0, 15.0) == nm.pathloss_db(nm.MIN_D2D_M, 15.0)


def test_los_model_selector():
    d = np.array([100.0, 800.0, 1400.0])
    pl_los, los = nm.link_pathloss_db("los", d, 50.0)
    assert los.all() and np.allclose(pl_los, nm.pathloss_db(d, 50.0, los=True))
    pl_nlos, los = nm.link_pathloss_db("nlos", d, 50.0)
    assert not los.any() and np.all(pl_nlos >= pl_los)
    pl_exp, _ = nm.link_pathloss_db("expected", d, 50.0)
    p = nm.los_probability(d, 50.0)
    assert np.allclose(pl_exp, p * pl_los + (1 - p) * pl_nlos)
    draws = np.full(40000, 800.0)
    pl, los = nm.link_pathloss_db("probabilistic", draws, 50.0, rng=np.random.default_rng(0))
    assert los.mean() == pytest.approx(nm.los_probability(800.0, 50.0), abs=0.01)
    assert set(np.round(np.unique(pl), 6)) == {
        round(float(nm.pathloss_db(800.0, 50.0, los=True)), 6),
        round(float(nm.pathloss_db(800.0, 50.0, los=False)), 6),
    }
    with pytest.raises(ValueError, match="los_model"):
        nm.link_pathloss_db("sometimes", d, 50.0)


heights = st.floats(1.5, 300.0)
dists = st.floats(0.0, 3999.0)


@given(d=dists, dd=st.floats(1.0, 500.0), h=heights)
def test_monotone_in_distance_and_nlos_above_los(d, dd, h):
    d2 = min(d + dd, 3999.0)
    for los in (True, False):
        assert nm.pathloss_db(d2, h, los=los) >= nm.pathloss_db(d, h, los=los) - 1e-9
    assert nm.pathloss_db(d, h, los=False) >= nm.pathloss_db(d, h, los=True)
    assert nm.los_probability(d2, h) <= nm.los_probability(d, h) + 1e-12


@given(p=st.floats(-10, 50), dp=st.floats(0.1, 20), pl=st.floats(60, 160))
def test_rate_monotone_in_power(p, dp, pl):
    assert nm.rate_bps(p + dp, pl, 5e6, -100) > nm.rate_bps(p, pl, 5e6, -100)


def test_scalar_equals_array():
    d = np.array([10.0, 250.0, 999.0, 3000.0])
    h = np.array([10.0, 30.0, 50.0, 120.0])
    for los in (True, False):
        arr = nm.pathloss_db(d, h, los=los)
        assert arr.shape == (4,)
        for i in range(4):
            assert nm.pathloss_db(float(d[i]), float(h[i]), los=los) == arr[i]
    assert np.isscalar(nm.pathloss_db(100.0, 50.0))
    grid = nm.pathloss_db(d[:, None], h[None, :])
    assert grid.shape == (4, 4)


def test_consistent_pathloss_from_given_variables_by_hand():
    # d2D = 1000 m, h = 50 m: P_LoS = 0.141620, LoS 101.129574 dB, NLoS 129.294598 dB
    # (above); sigma LoS = max(5 e^-0.5, 2) = 3.032653 dB, NLoS 8 dB.
    # probabilistic: Phi(-1.2816) = 0.100 < P_LoS -> LoS: 101.129574 + 3.032653 * 1.0
    #   = 104.162227; Phi(-0.8416) = 0.200 >= P_LoS -> NLoS: 129.294598 + 8 * (-0.5)
    #   = 125.294598 (the NLoS variable, not the LoS one)
    pl, los = nm.consistent_pathloss_db(
        "probabilistic", [1000.0, 1000.0], 50.0, shadowing=True, los_gauss=[-1.2816, -0.8416],
        shadow_los=[1.0, 1.0], shadow_nlos=[-0.5, -0.5])
    assert list(los) == [True, False]
    assert pl == pytest.approx([104.162227, 125.294598], abs=0.01)
    # expected: 0.141620 * 101.129574 + 0.858380 * 129.294598 = 125.305814, state NLoS
    # (P_LoS < 0.5), shadowing 8 * (-0.5): 121.305814; the LoS Gaussian plays no part
    for g in (-3.0, 3.0):
        pl, los = nm.consistent_pathloss_db("expected", 1000.0, 50.0, shadowing=True,
                                            los_gauss=g, shadow_los=1.0, shadow_nlos=-0.5)
        assert pl == pytest.approx(121.305814, abs=0.01) and not los
    # fixed states, no shadowing: the TR formulas
    assert nm.consistent_pathloss_db("nlos", 1000.0, 50.0, los_gauss=0.0, shadow_los=1.0,
                                     shadow_nlos=1.0)[0] == pytest.approx(129.294598, abs=0.01)


def test_gudmundson_rho_and_normal_cdf():
    assert nm.gudmundson_rho([0.0, 10.0, 26.0], [10.0, 10.0, 13.0]) == pytest.approx(
        [1.0, math.exp(-1.0), math.exp(-2.0)])
    assert nm.normal_cdf([-1.959964, 0.0, 1.0]) == pytest.approx([0.025, 0.5, 0.841345],
                                                                 abs=1e-6)
    with pytest.raises(ValueError):
        nm.gudmundson_rho(-1.0, 10.0)


def test_block_error_waterfall_by_hand():
    # BLER = 1 / (1 + exp(s (x - x0))), x0 = -5 dB, s = 2 / dB
    got = nm.block_error_rate([-5.0, -4.0, -6.0, -5.0 + math.log(9) / 2], -5.0, 2.0)
    want = [0.5, 1 / (1 + math.exp(2)), 1 / (1 + math.exp(-2)), 0.1]
    np.testing.assert_allclose(got, want, rtol=1e-12)
    # far out it is exactly 0 or 1, without overflow
    assert list(nm.block_error_rate([-np.inf, -1e6, 1e6, np.inf], 0.0, 1.0)) == [1, 1, 0, 0]
    with pytest.raises(ValueError, match="slope"):
        nm.block_error_rate(0.0, 0.0, 0.0)


@pytest.mark.parametrize("snr_db", [-25.0, -4.390747, 7.0])
def test_the_auto_curve_puts_its_10_percent_point_at_the_shannon_snr(snr_db):
    # a packet sent at the Shannon rate of its SNR has spectral efficiency log2(1 + snr); the
    # SNR that efficiency needs is the SNR itself, so the curve through its 10 % point there
    # erases 10 % at that SNR, whatever the slope
    eta = math.log2(1 + 10 ** (snr_db / 10))
    x10 = float(nm.required_snr_db(eta))
    assert x10 == pytest.approx(snr_db, abs=1e-9)
    for s in (0.5, 2.0):
        x0 = nm.threshold_for_target_db(x10, s)
        assert x0 == pytest.approx(snr_db - math.log(9) / s)
        assert nm.block_error_rate(snr_db, x0, s) == pytest.approx(0.1, abs=1e-12)


def test_segmenting_and_counting_tries_by_hand():
    np.testing.assert_array_equal(nm.segment_bits(2000, 800, 80), [880, 880, 480])
    np.testing.assert_array_equal(nm.segment_bits(1600, 800), [800, 800])
    np.testing.assert_array_equal(nm.segment_bits(0, 800, 80), [80])
    # packets of 100 / 100 / 50 bit with 2 / 1 / 3 tries at 1000 bit/s: tries start at
    # 0, 0.1 | 0.2 | 0.3, 0.35, 0.4; all done at 0.45 s
    bits, tries = np.array([100, 100, 50]), np.array([2, 1, 3])
    assert nm.tries_on_air(bits, tries, 1000.0, 0.45) == (6, 3)
    assert nm.tries_on_air(bits, tries, 1000.0, 0.32) == (4, 3)  # cut in the 1st try of pkt 2
    assert nm.tries_on_air(bits, tries, 1000.0, 0.2) == (2, 1)  # ended just before packet 1
    assert nm.tries_on_air(bits, tries, 1000.0, 0.0) == (0, 0)
    assert nm.tries_on_air(bits, tries, 0.0, 0.5) == (1, 1)  # no rate: one try, never done
    assert nm.tries_on_air(bits, np.array([np.inf, 1, 1]), 1000.0, 0.45) == (5, 1)


def test_packet_tries_are_geometric_and_use_one_draw_per_packet():
    n, q = 200_000, 0.3
    rng = np.random.default_rng(4)
    tries = nm.packet_tries(rng, q, n)
    # P(tries > k) = q^k: the mean is 1 / (1 - q), the share of first tries erased is q
    assert tries.mean() == pytest.approx(1 / (1 - q), rel=4 * math.sqrt(q) / math.sqrt(n))
    assert np.mean(tries > 1) == pytest.approx(q, abs=4 * math.sqrt(q * (1 - q) / n))
    assert np.mean(tries > 2) == pytest.approx(q * q, abs=4 * math.sqrt(q * q / n))
    # one uniform per packet, whatever the BLER: the next draw is the same
    for bler in (0.0, 0.5, 1.0):
        r = np.random.default_rng(9)
        nm.packet_tries(r, bler, 7)
        assert r.random() == np.random.default_rng(9).random(8)[-1]
    assert list(nm.packet_tries(np.random.default_rng(0), 1.0, 2)) == [np.inf, np.inf]
