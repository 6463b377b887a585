"""`cosim report DIR`: tables and the paper's figures from a run or sweep folder.

Reads what `cosim run` writes (episodes.csv, messages.parquet per cell, results.parquet of a
sweep), plus the training logs of the shipped policies (or a given training folder), and
writes report.md, a self-contained report.html and PNG figures into DIR/report/:
- fig6_vs_<param>.png: travel time, collision risk and communication energy versus the
  base-station power (and bandwidth when swept), one line per method, 95% bands over seeds;
- fig4_training.png: reward and collision risk versus training episode per method;
- fig5_trajectories.png: one clustered-start episode per method with attention arrows;
- fig3_attention.png: attention heatmaps of MHA_3 and ISHA_3 for one agent;
- latency_cdf.png: per-message latency CDFs (UL, DL) per method and power;
- staleness.png: stale fraction and age of information versus power.
"""

from __future__ import annotations

import base64
import math
import re
from dataclasses import dataclass, field
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402

from .atomic import atomic_path, write_text_atomic  # noqa: E402

METHOD_ORDER = ["isha3", "isha1", "mha3", "vanilla"]
METHOD_LABEL = {"vanilla": "Vanilla", "mha3": "MHA$_3$", "isha3": "ISHA$_3$", "isha1": "ISHA$_1$"}
METHOD_STYLE = {
    "isha3": dict(color="tab:red", marker="o"),
    "isha1": dict(color="tab:orange", marker="s"),
    "mha3": dict(color="tab:blue", marker="^"),
    "vanilla": dict(color="tab:gray", marker="v"),
}
SWEEP_AXES = {  # episode column -> (axis label, scenario key)
    "dl_power_dbm": ("base-station (DL) transmit power (dBm)", "radio.downlink.power_dbm"),
    "bandwidth_hz": ("bandwidth (MHz)", "radio.bandwidth_hz"),
}


def _label(method: str) -> str:
    m = re.fullmatch(r"(mha|isha)(\d+)", method)
    if method in METHOD_LABEL:
        return METHOD_LABEL[method]
    return f"{m.group(1).upper()}$_{{{m.group(2)}}}$" if m else method


def _style(method: str) -> dict:
    return METHOD_STYLE.get(method, {})


def _ordered(methods) -> list[str]:
    """The paper's method order first, then any others in the order given."""
    present = list(dict.fromkeys(methods))
    return [m for m in METHOD_ORDER if m in present] + [m for m in present if m not in METHOD_ORDER]


def _methods(df: pd.DataFrame) -> list[str]:
    return _ordered(df["method"])


# ---------------------------------------------------------------------------- loading
@dataclass
class RunData:
    root: Path
    episodes: pd.DataFrame
    messages: pd.DataFrame
    swept: list[str] = field(default_factory=list)


def load_run(root: str | Path) -> RunData:
    """Episodes and messages of a run folder or a sweep folder (cells/*)."""
    root = Path(root)
    if not root.is_dir():
        raise ValueError(f"{root}: not a run or sweep folder")
    cells = sorted(p for p in (root / "cells").glob("*") if (p / "episodes.csv").exists())
    folders = cells or ([root] if (root / "episodes.csv").exists() else [])
    if not folders:
        raise ValueError(f"{root}: no episodes.csv here or in {root / 'cells'}/*")
    episodes, messages = [], []
    for folder in folders:
        ep = pd.read_csv(folder / "episodes.csv")
        ep["cell"] = folder.name
        episodes.append(ep)
        mp = folder / "messages.parquet"
        if mp.exists():
            msg = pd.read_parquet(mp)
            keep = ["method", "dl_power_dbm", "ul_power_dbm", "bandwidth_hz", "seed"]
            first = ep.iloc[0]
            for col in keep:
                if col in ep.columns and col not in msg.columns:
                    msg[col] = first[col]
            msg["cell"] = folder.name
            messages.append(msg)
    ep_all = pd.concat(episodes, ignore_index=True)
    msg_all = pd.concat(messages, ignore_index=True) if messages else pd.DataFrame()
    swept = [c for c in SWEEP_AXES if c in ep_all.columns and ep_all[c].nunique() > 1]
    return RunData(root, ep_all, msg_all, swept)


# ---------------------------------------------------------------------------- rollouts
def clustered_rollout(scn, policy, seed: int = 0) -> dict:
    """One perfect-channel episode (fixed training interval) from the clustered start, as the
    paper's trajectory figure: positions per round and the policy helper's attention scores.

    The snapshot is taken halfway to the first arrival, when the UAVs still fly together."""
    import torch

    from .world import World, WorldParams

    params = WorldParams.from_config(scn.world.model_copy(
        update={"start": scn.world.start.model_copy(update={"mode": "clustered"})}))
    gen = torch.Generator().manual_seed(int(seed))
    world = World(params, n_envs=1)
    obs = world.reset(gen)
    dt = float(scn.control.training_interval_s)
    positions, scores, times = [world.position[0].clone()], [], []
    with torch.no_grad():
        while not bool(world.done.all()):
            x = policy.agents.actor_embed(obs)
            m, att = policy.helper("policy", x, ~world.done[:, None] & ~world.arrived)
            a, _ = policy.agents.act(x, m, deterministic=True)
            times.append(float(world.time_s[0]))
            scores.append(None if att is None else att[0].clone())
            obs, _, _ = world.step(a, dt, gen)
            positions.append(world.position[0].clone())
    pos = torch.stack(positions).numpy()
    first = np.nanmin(world.arrival_time_s[0].numpy()) if bool(world.arrived.any()) else times[-1]
    idx = int(np.clip(np.searchsorted(times, first / 2.0), 0, len(times) - 1))
    snap = None
    if scores[idx] is not None:
        att = scores[idx].numpy()  # (N, H, N)
        snap = {"index": idx, "t_s": times[idx], "agent": 0, "scores": att[0],
                "weights": att.max(axis=1)}  # (N, N): strongest head/iteration per pair
    return {"positions": pos, "snapshot": snap, "method": policy.method}


# ---------------------------------------------------------------------------- statistics
def seed_bands(df: pd.DataFrame, x: str, y: str) -> pd.DataFrame:
    """Per (method, x): mean over scenario seeds of the per-seed mean of y, and a 95%
    t-interval over those seeds (`scenario_seed`; `seed` where that column is absent)."""
    seed = "scenario_seed" if "scenario_seed" in df.columns else "seed"
    per_seed = df.groupby(["method", x, seed], as_index=False)[y].mean().rename(
        columns={seed: "seed"})
    rows = []
    for (method, xv), g in per_seed.groupby(["method", x]):
        vals = g[y].to_numpy(dtype=float)
        vals = vals[np.isfinite(vals)]
        n = len(vals)
        mean = float(vals.mean()) if n else math.nan
        half = float(_t95(n - 1) * vals.std(ddof=1) / math.sqrt(n)) if n > 1 else 0.0
        rows.append({"method": method, x: xv, "mean": mean, "lo": mean - half,
                     "hi": mean + half, "seeds": n})
    return pd.DataFrame(rows)


def _t95(dof: int) -> float:
    """Two-sided 95% Student t quantile (table for small dof, normal beyond)."""
    table = {1: 12.706, 2: 4.303, 3: 3.182, 4: 2.776, 5: 2.571, 6: 2.447, 7: 2.365, 8: 2.306,
             9: 2.262, 10: 2.228, 15: 2.131, 20: 2.086, 30: 2.042}
    if dof <= 0:
        return 0.0
    for k in sorted(table):
        if dof <= k:
            return table[k]
    return 1.96


# ---------------------------------------------------------------------------- figures
def _save(fig, path: Path) -> Path:
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=130, bbox_inches="tight", format="png")
    plt.close(fig)
    return path


def fig_versus(ep: pd.DataFrame, x: str, path: Path) -> Path:
    """The paper's Fig. 6: travel time, collision risk and energy versus x, per method."""
    ep = ep.copy()
    ep["energy_total_j"] = ep["energy_ul_j"] + ep["energy_dl_j"]
    panels = [("travel_time_mean_s", "average travel time (s)"),
              ("collision_risk", "collision risk"),
              ("energy_total_j", "comm. energy per mission (J)")]
    xlabel, _ = SWEEP_AXES[x]
    scale = 1e-6 if x == "bandwidth_hz" else 1.0
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.8))
    for ax, (col, ylabel) in zip(axes, panels, strict=True):
        bands = seed_bands(ep, x, col)
        for method in _methods(ep):
            b = bands[bands["method"] == method].sort_values(x)
            xs = b[x].to_numpy() * scale
            ax.plot(xs, b["mean"], label=_label(method), **_style(method))
            ax.fill_between(xs, b["lo"], b["hi"], alpha=0.2, color=_style(method).get("color"))
        ax.set_xlabel(xlabel)
        ax.set_ylabel(ylabel)
        ax.grid(alpha=0.3)
    axes[2].set_yscale("log")
    axes[0].legend()
    n_seeds = ep["scenario_seed" if "scenario_seed" in ep.columns else "seed"].nunique()
    fig.suptitle(f"versus {xlabel} (mean over {n_seeds} seed(s); band: 95% over seeds)")
    return _save(fig, path)


def fig_latency_cdf(msg: pd.DataFrame, path: Path) -> Path:
    """Per-message latency CDFs; aborted transfers never arrive, so a CDF tops out below 1."""
    fig, axes = plt.subplots(1, 2, figsize=(11, 3.8), sharey=True)
    powers = sorted(msg["dl_power_dbm"].unique()) if "dl_power_dbm" in msg else [None]
    shown = powers if len(powers) <= 3 else [powers[0], powers[len(powers) // 2], powers[-1]]
    dashes = ["-", "--", ":"]
    for ax, direction in zip(axes, ("ul", "dl"), strict=True):
        d = msg[msg["direction"] == direction]
        for method in _methods(d) if len(d) else []:
            for ls, p in zip(dashes, shown, strict=False):
                g = d[d["method"] == method]
                if p is not None:
                    g = g[g["dl_power_dbm"] == p]
                if not len(g):
                    continue
                lat = np.where(g["delivered"], g["t_deliver_s"] - g["t_send_s"], np.inf)
                lat = np.sort(lat)
                ys = np.arange(1, len(lat) + 1) / len(lat)
                finite = np.isfinite(lat)
                lbl = f"{_label(method)}" + (f", {p:g} dBm" if p is not None else "")
                ax.step(lat[finite], ys[finite], where="post", ls=ls, label=lbl,
                        color=_style(method).get("color"))
        ax.set_xscale("log")
        ax.set_xlabel(f"{direction.upper()} latency per message (s)")
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("fraction delivered within")
    axes[1].legend(fontsize=7, ncol=2)
    fig.suptitle("per-message latency CDF (aborted transfers never reach 1)")
    return _save(fig, path)


def fig_staleness(msg: pd.DataFrame, path: Path) -> Path:
    """Stale (aborted) fraction and mean age of information versus DL power, per method."""
    fig, axes = plt.subplots(1, 2, figsize=(11, 3.8))
    for direction, ls in (("ul", "--"), ("dl", "-")):
        d = msg[msg["direction"] == direction]
        for method in _methods(d) if len(d) else []:
            g = d[d["method"] == method].groupby("dl_power_dbm")
            stale = 1.0 - g["delivered"].mean()
            age = g["age_s"].mean()
            style = dict(color=_style(method).get("color"), marker=_style(method).get("marker"))
            axes[0].plot(stale.index, stale.values, ls=ls, label=f"{_label(method)} {direction}",
                         **style)
            axes[1].plot(age.index, age.values, ls=ls, **style)
    axes[0].set_ylabel("stale fraction (aborted transfers)")
    axes[1].set_ylabel("mean age of information used (s)")
    for ax in axes:
        ax.set_xlabel("base-station (DL) transmit power (dBm)")
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7, ncol=2)
    return _save(fig, path)


def fig_training(logs: dict[str, pd.DataFrame], path: Path, window: int = 20) -> Path:
    """The paper's Fig. 4: reward and collision risk versus training episode, plus the arrival
    rate (the reward alone falls once UAVs learn to arrive: a landed UAV earns nothing more)."""
    fig, axes = plt.subplots(1, 3, figsize=(15, 3.8))
    for method in _ordered(logs):
        log = logs[method]
        for ax, col in zip(axes, ("reward", "collision_risk", "arrived_fraction"), strict=True):
            if col not in log:
                continue
            smooth = log[col].rolling(window, min_periods=1).mean()
            ax.plot(log["episode"], smooth, label=_label(method), color=_style(method).get("color"))
    axes[0].set_ylabel(f"episode reward (rolling mean of {window})")
    axes[1].set_ylabel("collision risk")
    axes[2].set_ylabel("arrived fraction")
    for ax in axes:
        ax.set_xlabel("training episode")
        ax.grid(alpha=0.3)
    axes[0].legend()
    return _save(fig, path)


def fig_trajectories(rollouts: dict, scenario, path: Path) -> Path:
    """The paper's Fig. 5: trajectories from a clustered start; arrows from one UAV to those
    its helper message attends to at a snapshot (darker = more weight)."""
    methods = _ordered(rollouts)
    fig, axes = plt.subplots(1, len(methods), figsize=(4.2 * len(methods), 4.2), squeeze=False)
    dest = scenario.world.destination_m
    for ax, method in zip(axes[0], methods, strict=True):
        r = rollouts[method]
        pos = r["positions"]  # (T, N, 2)
        for n in range(pos.shape[1]):
            ax.plot(pos[:, n, 0], pos[:, n, 1], lw=1.2, label=f"UAV {n + 1}")
            ax.plot(*pos[0, n], "k.", ms=4)
        ax.plot(*dest, marker="*", color="gold", ms=14, mec="k")
        snap = r.get("snapshot")
        if snap is not None:
            p = pos[snap["index"]]
            for n, row in enumerate(snap["weights"]):  # arrows from each UAV n to m
                for m, w in enumerate(row):
                    if m == n or w <= 0.05:
                        continue
                    ax.annotate("", xy=p[m], xytext=p[n], arrowprops=dict(
                        arrowstyle="->", color=str(0.9 * (1 - min(1.0, float(w)))), lw=1.2))
            ax.plot(p[:, 0], p[:, 1], "ro", ms=4)
            ax.set_title(f"{_label(method)}  (attention at t = {snap['t_s']:.0f} s)")
        else:
            ax.set_title(_label(method))
        ax.set_xlabel("x (m)")
        ax.set_aspect("equal", adjustable="datalim")
        ax.grid(alpha=0.3)
    axes[0][0].set_ylabel("y (m)")
    axes[0][0].legend(fontsize=7)
    return _save(fig, path)


def fig_attention(rollouts: dict, path: Path) -> Path | None:
    """The paper's Fig. 3: attention scores of one agent, heads (MHA) or iterations (ISHA)."""
    methods = [m for m in ("mha3", "isha3") if m in rollouts and rollouts[m].get("snapshot")]
    if not methods:
        return None
    fig, axes = plt.subplots(1, len(methods), figsize=(5.5 * len(methods), 3.2), squeeze=False)
    fig.subplots_adjust(wspace=0.6)
    for ax, method in zip(axes[0], methods, strict=True):
        snap = rollouts[method]["snapshot"]
        scores = np.asarray(snap["scores"])  # (H, N)
        im = ax.imshow(scores, cmap="viridis", vmin=0, vmax=1)
        ax.set_xticks(range(scores.shape[1]), [f"UAV {m + 1}" for m in range(scores.shape[1])])
        kind = "head" if method.startswith("mha") else "iteration"
        ax.set_yticks(range(scores.shape[0]), [f"{kind} {h + 1}" for h in range(scores.shape[0])])
        for (h, m), v in np.ndenumerate(scores):
            ax.text(m, h, f"{v:.2f}", ha="center", va="center",
                    color="w" if v < 0.6 else "k", fontsize=8)
        ax.set_title(f"{_label(method)}: UAV {snap['agent'] + 1}, t = {snap['t_s']:.0f} s")
        fig.colorbar(im, ax=ax, fraction=0.046)
    return _save(fig, path)


# ---------------------------------------------------------------------------- tables
def headline_table(ep: pd.DataFrame, by: list[str]) -> pd.DataFrame:
    ep = ep.copy()
    ep["energy_total_j"] = ep["energy_ul_j"] + ep["energy_dl_j"]
    cols = {
        "travel_time_mean_s": "travel time mean (s)",
        "travel_time_max_s": "travel time max (s)",
        "arrived_fraction": "arrived",
        "collision_risk": "collision risk",
        "collision_events": "collision events",
        "mean_interval_s": "control interval (s)",
        "stale_ul_fraction": "stale UL",
        "stale_dl_fraction": "stale DL",
        "energy_total_j": "energy (J)",
    }
    present = [c for c in cols if c in ep.columns]
    table = ep.groupby(by)[present].mean().rename(columns=cols)
    table.insert(0, "episodes", ep.groupby(by).size())
    return table.reset_index()


def _md_table(df: pd.DataFrame) -> str:
    def fmt(v):
        if isinstance(v, float):
            return f"{v:.4g}"
        return str(v)

    header = "| " + " | ".join(map(str, df.columns)) + " |"
    sep = "|" + "---|" * len(df.columns)
    rows = ["| " + " | ".join(fmt(v) for v in row) + " |" for row in df.itertuples(index=False)]
    return "\n".join([header, sep, *rows])


# ---------------------------------------------------------------------------- the report
def write_report(
    root: str | Path,
    *,
    training_logs: dict[str, pd.DataFrame] | None = None,
    rollouts: dict | None = None,
    scenario=None,
    table1: dict | None = None,
) -> Path:
    """Write DIR/report.md, DIR/report.html and DIR/report/*.png; return the .md path."""
    data = load_run(root)
    figdir = data.root / "report"
    figdir.mkdir(exist_ok=True)
    figures: list[tuple[str, Path]] = []
    ep = data.episodes
    for x in data.swept:
        figures.append((f"Fig. 6 — versus {SWEEP_AXES[x][0]}",
                        fig_versus(ep, x, figdir / f"fig6_vs_{x}.png")))
    if training_logs:
        figures.append(("Fig. 4 — training curves", fig_training(training_logs,
                                                                  figdir / "fig4_training.png")))
    if rollouts and scenario is not None:
        figures.append(("Fig. 5 — trajectories from a clustered start",
                        fig_trajectories(rollouts, scenario, figdir / "fig5_trajectories.png")))
        att = fig_attention(rollouts, figdir / "fig3_attention.png")
        if att is not None:
            figures.append(("Fig. 3 — attention scores of one agent", att))
    if len(data.messages):
        figures.append(("Per-message latency CDF", fig_latency_cdf(data.messages,
                                                                  figdir / "latency_cdf.png")))
        if "dl_power_dbm" in data.messages:
            figures.append(("Staleness and age of information",
                            fig_staleness(data.messages, figdir / "staleness.png")))
    by = ["method"] + [x for x in data.swept]
    head = headline_table(ep, by)
    md = [f"# uav-cosim report: {data.root.name}", "",
          f"{len(ep)} episodes in {ep['cell'].nunique()} cell(s); methods: "
          f"{', '.join(_methods(ep))}.", "", "## Headline", "", _md_table(head), ""]
    if table1:
        rows = [{"method": m, "agent params": v["agent_params"],
                 "helper params": v["helper_params"], "UL bits/round": v["agent_bits_per_round"],
                 "DL bits/round": v["helper_bits_per_round"]} for m, v in table1.items()]
        md += ["## Table 1 (model size, bits per round)", "", _md_table(pd.DataFrame(rows)), ""]
    md += ["## Figures", ""]
    for title, path in figures:
        md += [f"### {title}", "", f"![{title}](report/{path.name})", ""]
    text = "\n".join(md)
    md_path = data.root / "report.md"
    write_text_atomic(md_path, text)
    write_text_atomic(data.root / "report.html", _html(text, data.root))
    return md_path


def _html(markdown: str, root: Path) -> str:
    """A self-contained HTML rendering (images inlined as base64)."""
    out, in_table = [], False
    for line in markdown.splitlines():
        img = re.fullmatch(r"!\[(.*)\]\((.*)\)", line)
        if line.startswith("|"):
            cells = [c.strip() for c in line.strip("|").split("|")]
            if set(line) <= {"|", "-"}:
                continue
            tag = "th" if not in_table else "td"
            if not in_table:
                out.append("<table>")
                in_table = True
            out.append("<tr>" + "".join(f"<{tag}>{c}</{tag}>" for c in cells) + "</tr>")
            continue
        if in_table:
            out.append("</table>")
            in_table = False
        if img:
            data = base64.b64encode((root / img.group(2)).read_bytes()).decode()
            out.append(f'<img alt="{img.group(1)}" src="data:image/png;base64,{data}">')
        elif line.startswith("#"):
            level = len(line) - len(line.lstrip("#"))
            out.append(f"<h{level}>{line.lstrip('#').strip()}</h{level}>")
        elif line.strip():
            out.append(f"<p>{line}</p>")
    if in_table:
        out.append("</table>")
    style = ("body{font-family:sans-serif;max-width:1200px;margin:2em auto}"
             "table{border-collapse:collapse}td,th{border:1px solid #ccc;padding:2px 6px}"
             "img{max-width:100%}")
    return (f"<!doctype html><html><head><meta charset='utf-8'><title>uav-cosim report</title>"
            f"<style>{style}</style></head><body>{''.join(out)}</body></html>\n")


# ---------------------------------------------------------------------------- assembling
def load_training_logs(folder: str | Path) -> dict[str, pd.DataFrame]:
    """Training logs under `folder`: every `episodes.csv` beside a `manifest.json` naming its
    method (a `cosim train --out` folder), and `<method>_episodes.csv` files (shipped logs)."""
    import json

    folder = Path(folder)
    logs: dict[str, pd.DataFrame] = {}
    for manifest in sorted(folder.glob("**/manifest.json")):
        log = manifest.parent / "episodes.csv"
        try:
            method = json.loads(manifest.read_text()).get("method")
        except (OSError, ValueError):
            continue
        if method and log.exists() and "reward" in pd.read_csv(log, nrows=1).columns:
            logs[method] = pd.read_csv(log)
    for log in sorted(folder.glob("*_episodes.csv")):
        logs.setdefault(log.name.removesuffix("_episodes.csv"), pd.read_csv(log))
    return logs


def build_report(root: str | Path, training: str | Path | None = None,
                 rollouts: bool = True) -> Path:
    """Everything `cosim report DIR` shows: the run's tables and figures, the training curves
    (of `training`, else of the shipped policies), and clustered-start rollouts of the
    shipped policies of the run's methods (when they fit the run's scenario)."""
    import json

    from . import policy as policy_mod
    from . import scenario as scn_mod
    from .table import table1

    root = Path(root)
    data = load_run(root)
    manifest = root / "manifest.json"
    scenario = None
    if manifest.exists():
        raw = json.loads(manifest.read_text()).get("scenario")
        if raw:
            scenario = scn_mod.Scenario.model_validate({**raw, "sweep": {}})
    methods = _methods(data.episodes)
    scn_name = scenario.name if scenario is not None else None
    logs = load_training_logs(training) if training else load_training_logs(
        policy_mod.shipped_path("vanilla", scn_name).parent)
    runs = {}
    if rollouts and scenario is not None:
        for method in methods:
            if method not in policy_mod.shipped_methods(scn_name):
                continue
            pol = policy_mod.load_shipped(method, scn_name)
            if pol.num_uavs == scenario.world.num_uavs:
                runs[method] = clustered_rollout(scenario, pol, seed=scenario.seed)
    n = scenario.world.num_uavs if scenario is not None else 4
    return write_report(root, training_logs={m: logs[m] for m in logs if m in methods} or logs,
                        rollouts=runs, scenario=scenario, table1=table1(methods, n))
