"""3GPP TR 36.777 UMi-AV radio link model (numpy only; imports nothing of the project)."""

from .link import (
    LOS_MODELS,
    airtime_energy_j,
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

__all__ = [
    "AERIAL_MAX_D2D_M",
    "LOS_MODELS",
    "MIN_D2D_M",
    "airtime_energy_j",
    "dbm_to_w",
    "link_pathloss_db",
    "los_probability",
    "noise_power_dbm",
    "pathloss_db",
    "rate_bps",
    "shadowing_std_db",
    "snr_db",
    "transfer_time_s",
]
