"""3GPP TR 36.777 UMi-AV radio link model (numpy only; imports nothing of the project)."""

from .link import (
    LOS_MODELS,
    airtime_energy_j,
    consistent_pathloss_db,
    dbm_to_w,
    link_pathloss_db,
    noise_power_dbm,
    rate_bps,
    snr_db,
    transfer_time_s,
)
from .pathloss import (
    AERIAL_MAX_D2D_M,
    MIN_D2D_M,
    los_probability,
    pathloss_db,
    shadowing_std_db,
)
from .spatial import (
    LOS_DECORR_M,
    SHADOW_DECORR_LOS_M,
    SHADOW_DECORR_NLOS_M,
    SpatialProcess,
    gudmundson_rho,
    normal_cdf,
)

__all__ = [
    "AERIAL_MAX_D2D_M",
    "LOS_DECORR_M",
    "LOS_MODELS",
    "MIN_D2D_M",
    "SHADOW_DECORR_LOS_M",
    "SHADOW_DECORR_NLOS_M",
    "SpatialProcess",
    "airtime_energy_j",
    "consistent_pathloss_db",
    "dbm_to_w",
    "gudmundson_rho",
    "link_pathloss_db",
    "los_probability",
    "noise_power_dbm",
    "normal_cdf",
    "pathloss_db",
    "rate_bps",
    "shadowing_std_db",
    "snr_db",
    "transfer_time_s",
]
