"""``cosim run --engine batched``: every episode of a configuration at once through the batched
control round (:class:`cosim.runtime.batched.BatchedRound`), no nodes, no zenoh, no bytes.

It flies the episodes ``cosim run`` flies (the same episode seeds, so the same starts and
wind; the deterministic channel of the same positions) and writes the same ``episodes.csv``,
``messages.parquet`` and ``energy.csv`` (no traces: nothing crossed a transport), with
``transport`` = ``batched`` in both the rows and the manifest. The networks run in the nodes'
own arithmetic (``exact``), so for a deterministic channel every transfer and every episode
column equals ``cosim run --transport direct`` bit for bit (``tests/test_batched_round.py``);
random channels (probabilistic LoS, shadowing) are drawn from a generator of the scenario
seed's own and agree in distribution.
"""

from __future__ import annotations

import time

import numpy as np
import pandas as pd
import torch

from cosim.plant.flight_energy import FlightMeter
from cosim.plant.metrics import summarize
from cosim.runtime.batched import BatchedRound
from cosim.runtime.options import EpisodeResult, compute_energy_j, episode_seed
from cosim.trace.schemas import LINK_FIELDS, LINK_NULLABLE_FLOAT_FIELDS

__all__ = ["fly_batched", "messages_frame", "energy_frame"]

_CHANNEL_STREAM = 1  # as the co-simulation's RadioChannel: SeedSequence([seed, 1])


def fly_batched(scn, policy, episodes: int, on_round=None) -> tuple[list[EpisodeResult],
                                                                     BatchedRound]:
    """Fly episodes ``0..episodes-1`` of ``scn`` at once; their results (``records`` empty:
    :func:`messages_frame` holds the transfers) and the round that flew them.
    ``on_round(done_episodes)`` after every round."""
    seeds = [episode_seed(scn.seed, e) for e in range(episodes)]
    rng = np.random.default_rng(np.random.SeedSequence([int(scn.seed), _CHANNEL_STREAM]))
    rnd = BatchedRound(scn, policy, episodes, exact=True, record=True, channel_rng=rng)
    flight = FlightMeter(rnd.world, scn.energy)  # the co-simulation's meter, on every episode
    compute_s = np.zeros((2, episodes, rnd.N))  # agents', helper's share (run.py's order)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # as the co-simulation's nodes: small ops, no thread hand-offs
    try:
        t0 = time.perf_counter()
        rnd.reset([torch.Generator().manual_seed(s) for s in seeds])
        while not bool(rnd.done.all()):
            _book_compute(rnd, compute_s)
            rnd.step()
            if on_round is not None:
                on_round(int(rnd.done.sum()))
        wall = time.perf_counter() - t0
    finally:
        torch.set_num_threads(threads)
    metrics = rnd.world.metrics()
    stale_ul, stale_dl = rnd.stale_fractions()
    intervals = _intervals(rnd)
    results = []
    for e, seed in enumerate(seeds):
        one = {k: (v[e:e + 1] if isinstance(v, torch.Tensor) and v.dim() else v)
               for k, v in metrics.items()}
        results.append(EpisodeResult(
            index=e, seed=seed, summary=summarize(one), rounds=int(rnd.rounds[e]),
            sim_time_s=float(rnd.world.time_s[e]), wall_s=wall / episodes,
            mean_interval_s=float(np.mean(intervals[e])) if intervals[e] else float("nan"),
            stale_ul_fraction=float(stale_ul[e]), stale_dl_fraction=float(stale_dl[e]),
            energy_j=rnd.link.energy_j[e].copy(), records=[], rounds_log=[],
            lost={"ul": 0, "dl": 0, "act": 0, "att": 0}, drops={}, drop_log=[],
            transit_s=[], flight_energy_j=flight.energy_j[e].numpy().copy(),
            compute_energy_j=compute_energy_j(scn.energy, compute_s[0, e], compute_s[1, e])))
    return results, rnd


def _book_compute(rnd: BatchedRound, compute_s: np.ndarray) -> None:
    """Before a round: the compute seconds it will put on the clock per UAV flying in it (the
    round's own flying mask), as the co-simulation books them (``round._book_compute``): each
    agent's ``compute_agent_s``, and the helper's ``compute_helper_s`` (with a radio) split
    evenly among the flying UAVs."""
    if rnd.compute == "none":
        return
    f = (~rnd.world.done[:, None] & ~rnd.world.arrived).numpy()
    n = f.sum(-1)
    compute_s[0] += np.where(f, rnd.agent_s, 0.0)
    helper_s = rnd.helper_s if rnd.radio else 0.0
    compute_s[1] += np.where(f, helper_s / np.maximum(n, 1)[:, None], 0.0)


def _intervals(rnd: BatchedRound) -> list[list[float]]:
    """Each episode's control intervals, in order (their mean as the co-simulation takes it)."""
    out: list[list[float]] = [[] for _ in range(rnd.E)]
    for _k, live, _ul, _dl, _t_k, _switch, interval in rnd.phases:
        for e in np.flatnonzero(live):
            out[e].append(float(interval[e]))
    return out


def messages_frame(rnd: BatchedRound) -> pd.DataFrame:
    """Every transfer of the recorded rounds, one row each with the /link fields and the
    episode, in the co-simulation's order (episode, round, uplinks then downlinks, UAV)."""
    cols: dict[str, list] = {name: [] for name in (*LINK_FIELDS, "episode")}
    n_rows = 0
    for k, _live, ul, dl, _t_k, switch, _interval in rnd.phases:
        for direction, ph in (("ul", ul), ("dl", dl)):
            if ph is None:
                continue
            e, n = np.nonzero(ph.sent)
            rows = len(e)
            if rows == 0:
                continue
            n_rows += rows
            dl_dir = direction == "dl"
            payload = rnd.dl_payload_bits if dl_dir else rnd.ul_payload_bits
            header = rnd.dl_header_bits if dl_dir else rnd.ul_header_bits
            deliver = ph.t_deliver_s[e, n]
            values = {
                "round": k[e], "direction": np.full(rows, direction), "uav": n,
                "t_send_s": ph.t_send_s[e], "t_start_s": ph.t_send_s[e],
                "t_deliver_s": deliver, "airtime_s": ph.airtime_s[e, n],
                "payload_bits": np.full(rows, payload), "header_bits": np.full(rows, header),
                "timed_bits": np.full(rows, int(ph.timed_bits)),
                "packets": np.ones(rows, dtype=int), "retransmissions": np.zeros(rows, dtype=int),
                "rate_bps": ph.rate_bps[e, n], "bandwidth_hz": _finite(ph.bandwidth_hz[e, n]),
                "pathloss_db": _finite(ph.pathloss_db[e, n]), "snr_db": _finite(ph.snr_db[e, n]),
                "los": ph.los[e, n].astype(bool), "tx_power_dbm": ph.tx_power_dbm[e, n],
                "max_delay_s": np.full(rows, float(rnd.cap_s[direction])),
                "delivered": ph.delivered[e, n].astype(bool), "age_s": ph.age_s[e, n],
                "wall_transport_s": np.full(rows, np.nan),
                "switch_s": switch[e, n] if dl_dir else np.full(rows, np.nan),
                "episode": e,
            }
            for name, v in values.items():
                cols[name].append(np.asarray(v))
    frame = pd.DataFrame({name: (np.concatenate(v) if v else np.array([]))
                          for name, v in cols.items()})
    if n_rows:
        order = np.lexsort((frame["uav"].to_numpy(), (frame["direction"] == "dl").to_numpy(),
                            frame["round"].to_numpy(), frame["episode"].to_numpy()))
        frame = frame.iloc[order].reset_index(drop=True)
    for c in LINK_NULLABLE_FLOAT_FIELDS:
        frame[c] = pd.to_numeric(frame[c], errors="coerce").astype("float64")
    return frame


def _finite(x: np.ndarray) -> np.ndarray:
    return np.where(np.isfinite(x), x, np.nan)


def energy_frame(rnd: BatchedRound, results: list[EpisodeResult]) -> pd.DataFrame:
    """``energy.csv``: joules, transfers and airtime per episode, UAV and direction."""
    airtime = np.zeros((rnd.E, rnd.N, 2))
    count = np.zeros((rnd.E, rnd.N, 2), dtype=int)
    for _k, _live, ul, dl, *_ in rnd.phases:
        for d, ph in enumerate((ul, dl)):
            if ph is not None:
                airtime[..., d] += np.where(ph.sent, ph.airtime_s, 0.0)
                count[..., d] += ph.sent
    rows = []
    for r in results:
        for d, direction in enumerate(("ul", "dl")):
            for u in range(rnd.N):
                rows.append({"episode": r.index, "uav": u, "direction": direction,
                             "energy_j": float(r.energy_j[u, d]),
                             "transfers": int(count[r.index, u, d]),
                             "airtime_s": float(airtime[r.index, u, d])})
    return pd.DataFrame(rows, columns=["episode", "uav", "direction", "energy_j", "transfers",
                                       "airtime_s"])
