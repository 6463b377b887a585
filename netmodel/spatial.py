"""Spatially consistent large-scale channel variables: shadowing and LoS state along a trajectory.

Each UAV carries unit-variance Gaussian variables updated, whenever the channel is sampled, by the
Gudmundson (1991) first-order autoregression in the distance d it moved since the last sample:

    z_new = rho * z_old + sqrt(1 - rho^2) * w,   rho = exp(-d / d_corr),   w ~ N(0, 1)

so two samples d metres apart have correlation exp(-d / d_corr) (the exponential
autocorrelation of log-normal shadowing). Shadowing in dB is sigma * z. The LoS state is a
correlated Gaussian g thresholded at the LoS probability: LoS where Phi(g) < P_LoS, so its
marginal is exactly P_LoS while it changes only as the UAV moves (TR 38.901 clause 7.6.3.3: a
spatially consistent uniform variable compared with P_LoS).

Decorrelation distances (TR 36.777 gives none for UMi-AV, so TR 38.901's UMi street canyon):
- shadowing: 10 m in LoS, 13 m in NLoS (TR 38.901 Table 7.5-6 Part-1, SF correlation distance);
- LoS state: 50 m (TR 38.901 Table 7.6.3.1-2, the LoS/NLoS state row, used by clause 7.6.3.3).
"""

from __future__ import annotations

import math

import numpy as np

SHADOW_DECORR_LOS_M = 10.0
SHADOW_DECORR_NLOS_M = 13.0
LOS_DECORR_M = 50.0

__all__ = ["LOS_DECORR_M", "SHADOW_DECORR_LOS_M", "SHADOW_DECORR_NLOS_M", "SpatialProcess",
           "gudmundson_rho", "normal_cdf"]


def gudmundson_rho(distance_m, decorr_m):
    """Correlation exp(-d / d_corr) of two samples `distance_m` apart."""
    d = np.asarray(distance_m, dtype=float)
    if np.any(d < 0) or np.any(np.asarray(decorr_m, dtype=float) <= 0):
        raise ValueError("distance_m must be >= 0 and decorr_m > 0")
    return np.exp(-d / np.asarray(decorr_m, dtype=float))


def normal_cdf(x):
    """Standard normal CDF, elementwise."""
    x = np.asarray(x, dtype=float)
    return np.vectorize(lambda v: 0.5 * (1.0 + math.erf(v / math.sqrt(2.0))), otypes=[float])(x)


class SpatialProcess:
    """K unit-variance Gaussian variables per UAV, each exponentially correlated in the distance
    moved with its own decorrelation distance (one per row of `decorr_m`).

    :meth:`step` takes the UAVs' positions, updates every variable of every UAV (one draw of
    shape (K, N) from `rng` per step, whatever the distances) and returns the (K, N) values.
    The first step draws them from the stationary N(0, 1)."""

    def __init__(self, decorr_m, rng: np.random.Generator):
        self.decorr_m = np.asarray(decorr_m, dtype=float).reshape(-1, 1)
        if np.any(self.decorr_m <= 0) or not np.all(np.isfinite(self.decorr_m)):
            raise ValueError(f"decorrelation distances must be finite and > 0 (got {decorr_m})")
        self.rng = rng
        self.values: np.ndarray | None = None
        self._last: np.ndarray | None = None

    def step(self, positions_m) -> np.ndarray:
        pos = np.asarray(positions_m, dtype=float)
        w = self.rng.standard_normal((len(self.decorr_m), len(pos)))
        if self.values is None:
            self.values = w
        else:
            if pos.shape != self._last.shape:
                raise ValueError("the number of UAVs changed between steps")
            rho = gudmundson_rho(np.linalg.norm(pos - self._last, axis=-1), self.decorr_m)
            self.values = rho * self.values + np.sqrt(1.0 - rho**2) * w
        self._last = pos.copy()
        return self.values
