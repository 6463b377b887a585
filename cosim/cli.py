"""The `cosim` command line. Each subcommand is a thin layer over a module of the package.

Errors a user can fix (bad scenario keys, bad values, unknown methods) exit with code 2 and a
one-line message naming the offending key and value; no traceback.
"""

from __future__ import annotations

import argparse
import json
import os
import sys

from rich.console import Console
from rich.table import Table

from cosim import scenario as scn_mod
from helper.method import Method

EXIT_USAGE = 2


class UsageError(Exception):
    """A user error: printed without traceback, exit code 2."""


def _load_scenario(path: str | None, overrides: list[str] | None = None) -> scn_mod.Scenario:
    """The scenario at `path` (the embedded paper scenario when None), overrides applied."""
    return scn_mod.load(path or scn_mod.builtin_path("paper"), overrides)


# ---------------------------------------------------------------------------- validate
def cmd_validate(args) -> int:
    scn = _load_scenario(args.scenario, args.set)
    console = Console()
    w, r = scn.world, scn.radio
    table = Table(title=f"scenario {scn.name!r} ({args.scenario})", show_header=False)
    table.add_column("key", style="bold")
    table.add_column("value")
    table.add_row("method / seed", f"{scn.method} / {scn.seed}")
    table.add_row(
        "world",
        f"{w.num_uavs} UAVs, {w.area_m[0]:g} x {w.area_m[1]:g} m at {w.altitude_m:g} m, "
        f"destination {tuple(w.destination_m)}, start {w.start.mode}, horizon {w.horizon_s:g} s",
    )
    table.add_row(
        "kinematics",
        f"v_max {w.max_speed_mps:g} m/s, a_max {w.max_accel_mps2:g} m/s^2, "
        f"wind {w.wind.model} ({w.wind.std_mps:g} m/s)",
    )
    table.add_row(
        "radio",
        f"B {r.bandwidth_hz / 1e6:g} MHz, P_N {r.noise_dbm_per_hz:g} dBm/Hz, "
        f"fc {r.carrier_ghz:g} GHz, BS {tuple(r.bs_position_m)} at {r.bs_height_m:g} m, "
        f"LoS model {r.los_model}",
    )
    table.add_row(
        "links",
        f"UL {r.uplink.power_dbm:g} dBm / cap {r.uplink.max_delay_s:g} s, "
        f"DL {r.downlink.power_dbm:g} dBm / cap {r.downlink.max_delay_s:g} s, "
        f"timed bits: {r.timed_bits}, dtype {scn.message.dtype}",
    )
    table.add_row("control", f"T_min {scn.control.min_interval_s:g} s")
    n_cells = scn_mod.cell_count(scn)
    if scn.sweep:
        sweep = "; ".join(f"{k} = {v}" for k, v in scn.sweep.items())
        table.add_row("sweep", f"{sweep}\n-> {n_cells} cells")
    else:
        table.add_row("sweep", "none (1 cell)")
    console.print(table)
    console.print(f"[green]ok[/green]: {n_cells} cell(s), configuration hash {scn.short_hash()}")
    return 0


# ---------------------------------------------------------------------------- schema
def cmd_schema(args) -> int:
    if args.markdown:
        print(scn_mod.reference_markdown(), end="")
    else:
        print(json.dumps(scn_mod.json_schema(), indent=2))
    return 0


# ---------------------------------------------------------------------------- table
def cmd_table(args) -> int:
    from cosim.jobs import table

    return table.run(args)


# ---------------------------------------------------------------------------- train
def cmd_train(args) -> int:
    from cosim.jobs import train as train_mod

    scn = _load_scenario(args.scenario, args.set)
    method = _check_method(args.method or scn.method, scn)
    summary = train_mod.train(
        scn, method, args.out, episodes=args.episodes, seed=args.seed, resume=args.resume,
        threads=args.threads, command=["cosim", *sys.argv[1:]],
        time_budget_min=args.time_budget,
    )
    why = " (time budget reached)" if summary.get("stopped_by") == "time budget" else ""
    Console(stderr=True).print(
        f"[green]done[/green]{why}: {summary['episodes']} episodes, {summary['updates']} "
        f"updates, {summary['wall_s']:.0f} s; policy in "
        f"{os.path.join(args.out, train_mod.POLICY)}",
        highlight=False, soft_wrap=True,
    )
    return 0


# ---------------------------------------------------------------------------- evaluate
def cmd_evaluate(args) -> int:
    from cosim.jobs import evaluate as eval_mod
    from cosim.jobs.train import set_threads

    scn = _load_scenario(args.scenario, args.set)
    method = _check_method(args.method or scn.method, scn)
    set_threads(args.threads)
    messages = args.messages or scn.message.ablation
    result = eval_mod.evaluate(
        scn, method, policy_path=args.policy, episodes=args.episodes, seed=args.seed,
        messages=messages, compare=args.compare,
    )
    if args.json:
        print(json.dumps(result))
        return 0
    table = Table(title=f"{method} on {scn.name!r}: perfect channel, {messages} messages, "
                        f"{result['episodes']} held-out starts, deterministic actions")
    table.add_column("metric", style="bold")
    table.add_column("value", justify="right")
    table.add_column("95 % interval", justify="right")

    def ci(key: str, fmt: str) -> str:
        lo, hi = result[f"{key}_ci95"]
        return f"[{lo:{fmt}}, {hi:{fmt}}]"

    table.add_row("arrived fraction", f"{result['arrived_fraction']:.3f}",
                  ci("arrived_fraction", ".3f"))
    table.add_row("collision risk", f"{result['collision_risk']:.4f}", ci("collision_risk", ".4f"))
    table.add_row("collision events", f"{result['collision_events']}", "")
    table.add_row("travel time, mean over UAVs (s)", f"{result['travel_time_mean_s']:.2f}",
                  ci("travel_time_mean", ".2f"))
    table.add_row("travel time, max over UAVs (s)", f"{result['travel_time_max_s']:.2f}", "")
    if "paired" in result:
        pr = result["paired"]
        for key, label, fmt in (("collision_risk", "collision risk", ".4f"),
                                ("arrived_fraction", "arrived fraction", ".3f"),
                                ("travel_time_mean", "travel time, mean (s)", ".2f")):
            lo, hi = pr[f"{key}_ci95"]
            table.add_row(f"Δ {label} vs {pr['against']}", f"{pr[key]:+{fmt}}",
                          f"[{lo:+{fmt}}, {hi:+{fmt}}]")
    Console().print(table)
    return 0


def _check_method(method: str, scn: scn_mod.Scenario) -> str:
    if not Method.is_name(method):
        raise UsageError(
            f"--method: must be none, vanilla, mhaK or ishaK (e.g. mha3), got {method!r}"
        )
    if Method.parse(method).agents_problem(scn.world.num_uavs) is not None:
        raise UsageError(
            f"--method: {method} needs K <= world.num_uavs - 1 = {scn.world.num_uavs - 1}"
        )
    return method


def _add_train_parsers(sub) -> None:
    p = sub.add_parser("train", help="train a method with multi-agent SAC (perfect channel)")
    p.add_argument("scenario", metavar="SCENARIO", help="scenario YAML file")
    p.add_argument("--method", default=None, metavar="M",
                   help="none, vanilla, mhaK or ishaK (default: the scenario's method)")
    p.add_argument("--out", required=True, metavar="DIR", help="output directory")
    p.add_argument("--episodes", type=int, default=None, metavar="E",
                   help="total episodes (default: training.episodes)")
    p.add_argument("--seed", type=int, default=None, metavar="S",
                   help="seed (default: the scenario's seed)")
    p.add_argument("--resume", action="store_true", help="continue from DIR/checkpoint.pt")
    p.add_argument("--threads", type=int, default=None, metavar="T",
                   help="torch threads (default: training.threads; 0 = all cores)")
    p.add_argument("--time-budget", type=float, default=None, metavar="MINUTES",
                   help="stop cleanly once training has run this long (wall time, counting "
                        "resumed runs); the checkpoint and policy_best.pt are kept")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override a dotted scenario key (repeatable)")
    p.set_defaults(func=cmd_train)

    p = sub.add_parser("evaluate", help="evaluate a policy under a perfect channel")
    p.add_argument("scenario", metavar="SCENARIO", help="scenario YAML file")
    p.add_argument("--method", default=None, metavar="M",
                   help="none, vanilla, mhaK or ishaK (default: the scenario's method)")
    p.add_argument("--policy", default=None, metavar="PATH",
                   help="policy file (default: the shipped policy of the scenario and method)")
    p.add_argument("--messages", default=None, choices=("perfect", "zero", "frozen", "shuffled"),
                   help="what the heads read in place of the helper's message (default: "
                        "message.ablation of the scenario, normally perfect)")
    p.add_argument("--compare", default=None, choices=("perfect", "zero", "frozen", "shuffled"),
                   metavar="ABLATION",
                   help="also fly the same starts with this ablation and print the paired "
                        "differences with 95 %% intervals")
    p.add_argument("--episodes", type=int, default=None, metavar="K",
                   help="held-out start configurations (default: evaluation.episodes)")
    p.add_argument("--seed", type=int, default=None, metavar="S",
                   help="seed of the held-out starts (default: the scenario's seed)")
    p.add_argument("--threads", type=int, default=1, metavar="T", help="torch threads (1)")
    p.add_argument("--json", action="store_true", help="print the metrics as one JSON object")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override a dotted scenario key (repeatable)")
    p.set_defaults(func=cmd_evaluate)


# ---------------------------------------------------------------------------- run
def cmd_run(args) -> int:
    from cosim.jobs import run as run_mod

    return run_mod.run_command(args)


def _add_run_parser(sub) -> None:
    p = sub.add_parser(
        "run", help="fly a scenario over the emulated links (nodes on zenoh) and write traces",
        description="Fly a scenario with the shipped policy of its method (or --policy): "
                    "agents and helper as zenoh nodes, every transfer timed by the SimPy link "
                    "emulator. A sweep block is expanded into cells (run --jobs at a time, "
                    "locally or on Ray) written to DIR/cells/*, combined in "
                    "DIR/results.parquet and reported in DIR/report.md; --no-sweep runs the "
                    "base configuration alone. Each configuration writes episodes.csv, "
                    "messages.parquet, energy.csv, traces/*.mcap, manifest.json and report.md. "
                    "Without SCENARIO: the paper's power sweep.")
    p.add_argument("scenario", metavar="SCENARIO", nargs="?", default=None,
                   help="scenario YAML file (default: the embedded paper scenario)")
    p.add_argument("--out", default=None, metavar="DIR",
                   help="output directory (default: results/<scenario>-<date>-<time>)")
    p.add_argument("--episodes", type=int, default=None, metavar="K",
                   help="episodes (default: evaluation.episodes)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override a dotted key (repeatable), e.g. --set method=isha1")
    p.add_argument("--no-sweep", action="store_true",
                   help="run the base configuration only, not the cells of the sweep block")
    p.add_argument("--jobs", type=int, default=max(1, (os.cpu_count() or 2)), metavar="J",
                   help="sweep cells run in parallel (default: the number of CPUs)")
    p.add_argument("--backend", choices=("local", "ray"), default="local",
                   help="sweep cells as local processes or as Ray tasks")
    p.add_argument("--address", default=None, metavar="ADDR",
                   help="Ray cluster address (default: start a local Ray)")
    p.add_argument("--resume", action="store_true",
                   help="continue a sweep in DIR: skip finished cells, rerun unfinished ones")
    p.add_argument("--only", action="append", default=[], metavar="KEY=VALUE",
                   help="keep only the sweep cells with this value (repeatable)")
    p.add_argument("--policy-dir", default=None, metavar="DIR",
                   help="sweep: <method>.pt policy files to use instead of the shipped ones")
    p.add_argument("--no-report", action="store_true",
                   help="sweep: do not write report.md / report.html at the end")
    p.add_argument("--processes", action="store_true",
                   help="agent and helper nodes as separate OS processes")
    p.add_argument("--listen", action="append", default=[], metavar="ENDPOINT",
                   help="also listen on ENDPOINT (e.g. tcp/0.0.0.0:7447) so an outside zenoh "
                        "client can observe the run; loopback only unless given")
    p.add_argument("--policy", default=None, metavar="PATH",
                   help="policy file (default: the shipped policy of the scenario's method)")
    p.add_argument("--no-trace", action="store_true", help="do not write MCAP traces")
    p.add_argument("--transport", choices=("zenoh", "direct"), default="zenoh",
                   help="direct: call the nodes without zenoh (same physics; for comparisons)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_run)


# ---------------------------------------------------------------------------- report
def cmd_report(args) -> int:
    from cosim.jobs.report import build_report

    if args.value_episodes is not None and args.value_episodes < 0:
        raise UsageError(f"--value-episodes: must be >= 0, got {args.value_episodes}")
    md = build_report(args.dir, training=args.training, rollouts=not args.no_rollouts,
                      value_episodes=args.value_episodes, policy_dir=args.policy_dir)
    print(f"cosim report: {md} and {md.with_suffix('.html')} (figures in {md.parent / 'report'})")
    return 0


def add_report_parser(sub) -> None:
    p = sub.add_parser("report", help="tables and the paper's figures from a run or sweep folder")
    p.add_argument("dir", metavar="DIR", help="a `cosim run` output folder (single run or sweep)")
    p.add_argument("--training", metavar="DIR", default=None,
                   help="training folder(s) for Fig. 4 (default: the shipped policies' logs)")
    p.add_argument("--no-rollouts", action="store_true",
                   help="skip Fig. 5 / Fig. 3 and the value of communication (episodes of the "
                        "shipped policies)")
    p.add_argument("--value-episodes", type=int, default=None, metavar="K",
                   help="held-out starts per method and message ablation in the value of "
                        "communication section (default 100; 0 skips it)")
    p.add_argument("--policy-dir", default=None, metavar="DIR",
                   help="policy files <method>.pt for the rollouts and the value of "
                        "communication (default: those the run used, else the shipped ones)")
    p.set_defaults(func=cmd_report)


# ---------------------------------------------------------------------------- parser
def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="cosim",
        description=(
            "uav-cosim: communication-control co-simulation of multi-UAV path planning "
            "(Vanilla, MHA and ISHA helpers over emulated 3GPP UMi-AV links)."
        ),
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")

    p = sub.add_parser("validate", help="check a scenario file and summarise it")
    p.add_argument("scenario", metavar="SCENARIO", help="scenario YAML file")
    p.add_argument(
        "--set", action="append", default=[], metavar="KEY=VALUE",
        help="override a dotted key (repeatable), e.g. --set radio.downlink.power_dbm=30",
    )
    p.set_defaults(func=cmd_validate)

    p = sub.add_parser("schema", help="print the JSON Schema of scenario files")
    p.add_argument("--markdown", action="store_true", help="the key reference as Markdown")
    p.set_defaults(func=cmd_schema)

    p = sub.add_parser("table", help="the paper's Table 1 from instantiated models")
    p.add_argument("--json", action="store_true", help="print JSON instead of a table")
    p.add_argument("--num-uavs", type=int, default=4, metavar="N", help="number of UAVs (4)")
    p.add_argument(
        "--methods", nargs="+", default=None, metavar="M",
        help="methods (default: vanilla mha3 isha3 isha1; any mhaK / ishaK)",
    )
    p.set_defaults(func=cmd_table)
    _add_run_parser(sub)

    _add_train_parsers(sub)
    add_report_parser(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 0
    try:
        return int(args.func(args) or 0)
    except (UsageError, scn_mod.ScenarioError, ValueError) as exc:
        if os.environ.get("COSIM_DEBUG"):
            raise
        print(f"cosim: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print("cosim: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
