"""The `radio` section of the scenario schema (cosim.scenario imports it): the channel (TR 36.777
UMi-AV, LoS model, shadowing, how draws relate across transfers) and the access to the band."""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import Field

from cosim.schema_types import NO_BOOL, Point2, Positive, Section

__all__ = ["LinkDirection", "RadioConfig"]


class LinkDirection(Section):
    power_dbm: Annotated[float, Field(ge=-50.0, le=70.0), NO_BOOL] = Field(
        description="transmit power P_T of this direction"
    )
    max_delay_s: Positive = Field(description="T_max: a transfer longer than this is aborted")


class RadioConfig(Section):
    bandwidth_hz: Positive = Field(
        5e6, description="B: per UAV-helper pair with access orthogonal (the paper); the total "
        "band of a phase with fdma and tdma"
    )
    noise_dbm_per_hz: Annotated[float, Field(ge=-250.0, le=0.0), NO_BOOL] = Field(
        -100.0, description="P_N, noise spectral density"
    )
    carrier_ghz: Annotated[float, Field(ge=0.5, le=100.0), NO_BOOL] = Field(2.0, description="f_c")
    bs_position_m: Point2 = Field((1000.0, 1000.0), description="helper / base station (x, y)")
    bs_height_m: Annotated[float, Field(gt=1.0, le=100.0), NO_BOOL] = Field(
        10.0, description="BS antenna height h_BS (the TR assumes 10 m)"
    )
    los_model: Literal["probabilistic", "los", "nlos", "expected"] = Field(
        "los", description="LoS drawn with P_LoS (per transfer, or per UAV and round with "
        "channel_model reciprocal), fixed LoS/NLoS, or P_LoS-weighted loss"
    )
    shadowing: bool = Field(
        False, description="add TR 36.777 log-normal shadowing (per transfer, or per UAV and "
        "round with channel_model reciprocal)"
    )
    channel_model: Literal["independent", "reciprocal"] = Field(
        "independent", description="independent: LoS state and shadowing drawn anew for every "
        "transfer, UL and DL apart (the earlier behaviour, same draws); reciprocal: one LoS state "
        "and one shadowing per UAV and round, shared by its UL and DL, correlated along its "
        "trajectory as exp(-d/d_corr) in the distance moved (Gudmundson)"
    )
    shadowing_decorr_los_m: Positive = Field(
        10.0, description="reciprocal: shadowing decorrelation distance in LoS (TR 38.901 "
        "Table 7.5-6, UMi street canyon; TR 36.777 gives none for UMi-AV)"
    )
    shadowing_decorr_nlos_m: Positive = Field(
        13.0, description="reciprocal: shadowing decorrelation distance in NLoS (TR 38.901 "
        "Table 7.5-6, UMi street canyon; TR 36.777 gives none for UMi-AV)"
    )
    los_decorr_m: Positive = Field(
        50.0, description="reciprocal: LoS-state decorrelation distance (TR 38.901 Table "
        "7.6.3.1-2, UMi, as clause 7.6.3.3 uses it; TR 36.777 gives none for UMi-AV)"
    )
    access: Literal["orthogonal", "fdma", "tdma"] = Field(
        "orthogonal", description="orthogonal: each UAV-helper pair its own bandwidth_hz (the "
        "paper); fdma: bandwidth_hz split equally among the phase's transfers; tdma: the "
        "phase's transfers on the whole band one after another (order: schedule). Landed UAVs "
        "take no share; max_delay_s counts from the phase start"
    )
    schedule: Literal["round_robin", "shortest_first"] = Field(
        "round_robin", description="tdma order: round_robin (by UAV index, the first UAV "
        "rotating with the round) or shortest_first (by transfer time on the whole band)"
    )
    uplink: LinkDirection = LinkDirection(power_dbm=40.0, max_delay_s=0.5)
    downlink: LinkDirection = LinkDirection(power_dbm=30.0, max_delay_s=0.5)
    timed_bits: Literal["payload+header", "payload"] = Field(
        "payload+header",
        description="what the emulator times: the whole message or the payload only (the paper)",
    )
