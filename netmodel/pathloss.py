"""3GPP TR 36.777 Annex B UMi-AV path loss and LoS probability, vectorised with numpy.

Units are in the names: metres, GHz, dB. Every function accepts scalars or arrays (broadcast
together) and returns a numpy float (or bool) for scalar inputs and an array otherwise.

Regimes (TR 36.777 Table B-1 / B-2, UMi-AV):
- 22.5 m < h_UT <= 300 m, d2D <= 4 km: the aerial formulas.
- 1.5 m <= h_UT <= 22.5 m: the TR prescribes the terrestrial TR 38.901 UMi street-canyon model
  (d2D <= 5 km). P_LoS jumps at 22.5 m; the TR defines it so.
Outside these ranges a ValueError is raised; nothing is extrapolated.

Minimum distance: TR 38.901 UMi is specified from d2D = 10 m. Horizontal distances below
MIN_D2D_M are clamped up to it (for the aerial regime too, where d3D >= h_UT - h_BS keeps the
formulas finite anyway); the clamp is applied before d3D is formed.
"""

from __future__ import annotations

import numpy as np

MIN_D2D_M = 10.0
AERIAL_MIN_H_M = 22.5
MAX_H_M = 300.0
MIN_H_M = 1.5
AERIAL_MAX_D2D_M = 4000.0
TERRESTRIAL_MAX_D2D_M = 5000.0
SPEED_OF_LIGHT_MPS = 299_792_458.0


def _out(x):
    """Return a numpy scalar for 0-d results, the array otherwise."""
    x = np.asarray(x)
    return x[()] if x.ndim == 0 else x


def _check_ranges(d2d_m, h_uav_m):
    d2d = np.asarray(d2d_m, dtype=float)
    h = np.asarray(h_uav_m, dtype=float)
    if not (np.all(np.isfinite(d2d)) and np.all(np.isfinite(h))):
        raise ValueError("d2d_m and h_uav_m must be finite")
    if np.any(d2d < 0):
        raise ValueError(f"d2d_m must be >= 0 m (got min {d2d.min():g})")
    if np.any(h > MAX_H_M):
        raise ValueError(
            f"h_uav_m above {MAX_H_M:g} m is outside UMi-AV validity (got {h.max():g})"
        )
    if np.any(h < MIN_H_M):
        raise ValueError(f"h_uav_m below {MIN_H_M:g} m is outside UMi validity (got {h.min():g})")
    aerial = h > AERIAL_MIN_H_M
    d2d_b, aerial_b = np.broadcast_arrays(d2d, aerial)
    if np.any(d2d_b[aerial_b] > AERIAL_MAX_D2D_M):
        raise ValueError(
            f"d2d_m beyond {AERIAL_MAX_D2D_M:g} m is outside UMi-AV validity "
            f"(got {d2d_b[aerial_b].max():g})"
        )
    if np.any(d2d_b[~aerial_b] > TERRESTRIAL_MAX_D2D_M):
        raise ValueError(
            f"d2d_m beyond {TERRESTRIAL_MAX_D2D_M:g} m is outside UMi validity "
            f"(got {d2d_b[~aerial_b].max():g})"
        )
    return np.maximum(d2d, MIN_D2D_M), h


def los_probability(d2d_m, h_uav_m):
    """P_LoS for a UAV at height h_uav_m and horizontal distance d2d_m from the BS."""
    d2d, h = _check_ranges(d2d_m, h_uav_m)
    log_h = np.log10(np.maximum(h, AERIAL_MIN_H_M))
    # Aerial (TR 36.777 Table B-1, UMi-AV).
    p1 = 233.98 * log_h - 0.95
    d1 = np.maximum(294.05 * log_h - 432.94, 18.0)
    p_aerial = np.where(d2d <= d1, 1.0, d1 / d2d + np.exp(-d2d / p1) * (1.0 - d1 / d2d))
    # Terrestrial fallback (TR 38.901 Table 7.4.2-1, UMi street canyon).
    p_ground = np.where(d2d <= 18.0, 1.0, 18.0 / d2d + np.exp(-d2d / 36.0) * (1.0 - 18.0 / d2d))
    return _out(np.where(h > AERIAL_MIN_H_M, p_aerial, p_ground))


def _d3d(d2d, h, h_bs_m):
    return np.sqrt(d2d**2 + (h - h_bs_m) ** 2)


def _aerial_los_db(d3d, h, fc_ghz):
    fspl = 32.45 + 20.0 * np.log10(d3d) + 20.0 * np.log10(fc_ghz)
    umi_av = 30.9 + (22.25 - 0.5 * np.log10(h)) * np.log10(d3d) + 20.0 * np.log10(fc_ghz)
    return np.maximum(fspl, umi_av)


def _aerial_nlos_db(d3d, h, fc_ghz):
    nlos = 32.4 + (43.2 - 7.6 * np.log10(h)) * np.log10(d3d) + 20.0 * np.log10(fc_ghz)
    return np.maximum(_aerial_los_db(d3d, h, fc_ghz), nlos)


def _ground_los_db(d2d, d3d, h, h_bs_m, fc_ghz):
    # Breakpoint with an effective environment height of 1 m (38.901 Note 1 of Table 7.4.1-1).
    d_bp = 4.0 * (h_bs_m - 1.0) * (h - 1.0) * fc_ghz * 1e9 / SPEED_OF_LIGHT_MPS
    pl1 = 32.4 + 21.0 * np.log10(d3d) + 20.0 * np.log10(fc_ghz)
    pl2 = (
        32.4
        + 40.0 * np.log10(d3d)
        + 20.0 * np.log10(fc_ghz)
        - 9.5 * np.log10(d_bp**2 + (h_bs_m - h) ** 2)
    )
    return np.where(d2d <= d_bp, pl1, pl2)


def _ground_nlos_db(d2d, d3d, h, h_bs_m, fc_ghz):
    nlos = 35.3 * np.log10(d3d) + 22.4 + 21.3 * np.log10(fc_ghz) - 0.3 * (h - 1.5)
    return np.maximum(_ground_los_db(d2d, d3d, h, h_bs_m, fc_ghz), nlos)


def shadowing_std_db(h_uav_m, los):
    """Log-normal shadowing standard deviation (dB) of the regime and LoS state."""
    h = np.asarray(h_uav_m, dtype=float)
    los = np.asarray(los, dtype=bool)
    aerial = np.where(los, np.maximum(5.0 * np.exp(-0.01 * h), 2.0), 8.0)
    ground = np.where(los, 4.0, 7.82)
    return _out(np.where(h > AERIAL_MIN_H_M, aerial, ground))


def pathloss_db(
    d2d_m,
    h_uav_m,
    h_bs_m=10.0,
    fc_ghz=2.0,
    los=True,
    *,
    shadowing: bool = False,
    rng: np.random.Generator | None = None,
):
    """UMi-AV path loss in dB (LoS where `los` is true, NLoS elsewhere).

    LoS = max(free space, UMi-AV LoS formula); NLoS = max(LoS, UMi-AV NLoS formula); at or
    below 22.5 m the TR 38.901 UMi street-canyon formulas. With `shadowing`, a zero-mean
    Gaussian in dB with the TR's standard deviation is added, drawn from `rng` (required, so
    that results are reproducible).
    """
    d2d, h = _check_ranges(d2d_m, h_uav_m)
    if not (0.5 <= float(np.min(fc_ghz)) and float(np.max(fc_ghz)) <= 100.0):
        raise ValueError(f"fc_ghz must lie in [0.5, 100] GHz (got {fc_ghz})")
    h_bs = np.asarray(h_bs_m, dtype=float)
    if np.any(h_bs <= 1.0) or not np.all(np.isfinite(h_bs)):
        raise ValueError(f"h_bs_m must be finite and above 1 m (got {h_bs_m})")
    los = np.asarray(los, dtype=bool)
    d3d = _d3d(d2d, h, h_bs)
    h_air = np.maximum(h, AERIAL_MIN_H_M)  # only used where h is aerial
    aerial = np.where(los, _aerial_los_db(d3d, h_air, fc_ghz), _aerial_nlos_db(d3d, h_air, fc_ghz))
    ground = np.where(
        los,
        _ground_los_db(d2d, d3d, h, h_bs, fc_ghz),
        _ground_nlos_db(d2d, d3d, h, h_bs, fc_ghz),
    )
    pl = np.where(h > AERIAL_MIN_H_M, aerial, ground)
    if shadowing:
        if rng is None:
            raise ValueError("shadowing=True needs a seeded numpy Generator as rng")
        pl = pl + rng.standard_normal(np.shape(pl)) * shadowing_std_db(h, los)
    return _out(pl)
