"""Sweeps: expand a scenario's `sweep:` block into cells and run them, locally or on Ray.

Every cell runs exactly like a single-configuration `cosim run` (see `cosim.jobs.run`), in a worker
(a local process, or a Ray task on any machine of a cluster). A worker writes the cell's outputs
in a private temporary folder and returns them as bytes, so the driver needs no shared
filesystem; the driver then places them atomically in `DIR/cells/<cell id>/` (a folder rename).
A cell folder either is complete or does not exist: `--resume` skips the complete ones, and an
interrupted sweep loses no finished cell. `results.parquet` (one row per episode, every swept
key as a column) and `manifest.json` are written at the end.
"""

from __future__ import annotations

import hashlib
import json
import os
import queue
import shutil
import tempfile
import time
import traceback
from collections.abc import Callable, Iterable
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from dataclasses import dataclass
from multiprocessing import get_context
from pathlib import Path
from typing import Any

import pandas as pd

from cosim import scenario as scn_mod
from cosim.atomic import write_json_atomic, write_parquet_atomic, write_text_atomic
from cosim.dotted import parse_assignment
from cosim.errors import UserError
from cosim.jobs.manifest import sweep_manifest
from cosim.jobs.outdir import claim_output_folder

CELL_MARKER = "cell.json"


@dataclass(frozen=True)
class Cell:
    index: int
    overrides: dict[str, Any]
    scenario: scn_mod.Scenario

    @property
    def cell_id(self) -> str:
        """A readable, stable folder name: the swept values plus a short hash."""
        if not self.overrides:
            return "base"
        parts = [f"{'.'.join(k.split('.')[-2:])}={v}" for k, v in self.overrides.items()]
        digest = hashlib.sha256(
            json.dumps(self.overrides, sort_keys=True, default=str).encode()
        ).hexdigest()[:6]
        slug = ",".join(parts).replace("/", "_").replace(" ", "")
        return f"{self.index:03d}_{slug}_{digest}"


def parse_only(filters: Iterable[str]) -> dict[str, list[Any]]:
    """`--only KEY=VALUE` (repeatable; several values of one key are alternatives)."""
    out: dict[str, list[Any]] = {}
    for text in filters:
        key, value = parse_assignment(text, "--only")
        out.setdefault(key, []).append(value)
    return out


def plan(scn: scn_mod.Scenario, only: Iterable[str] = (), no_sweep: bool = False) -> list[Cell]:
    """The cells of `scn`, in file order, filtered by `--only`."""
    if no_sweep:
        base = scn.model_copy(update={"sweep": {}})
        return [Cell(0, {}, base)]
    cells = [Cell(i, ov, s) for i, (ov, s) in enumerate(scn_mod.expand(scn))]
    filters = parse_only(only)
    for key in filters:
        if key not in scn.sweep:
            swept = ", ".join(scn.sweep) or "none"
            raise UserError(f"--only {key}", f"not a swept key (swept: {swept})")
    kept = [
        c for c in cells
        if all(_same(c.overrides[k], vals) for k, vals in filters.items())
    ]
    if not kept:
        raise UserError("--only", "matches no cell", " ".join(only))
    return kept


def _same(value: Any, wanted: list[Any]) -> bool:
    return any(value == w or str(value) == str(w) for w in wanted)


# ---------------------------------------------------------------------------- one cell
def run_cell_payload(payload: dict[str, Any], progress: Any = None) -> dict[str, Any]:
    """Run one cell in this process; return its files as bytes (or the error).

    `payload` is plain data (picklable for processes, serialisable for Ray): the cell's
    scenario as a dict, its id, the episodes, policy and trace choices, and the
    `RuntimeOptions` fields. `progress` is a queue that receives the cell id once per finished
    episode, when given.
    """
    from cosim.jobs.run import run_scenario  # heavy imports (torch, zenoh) only in workers
    from cosim.runtime import RuntimeOptions

    scn = scn_mod.Scenario.model_validate(payload["scenario"])
    work = Path(tempfile.mkdtemp(prefix="cosim-cell-"))
    started = time.time()
    cell_id = payload["cell_id"]
    policy = payload.get("policy")
    if payload.get("policy_dir"):  # one trained policy per method: <dir>/<method>.pt
        policy = str(Path(payload["policy_dir"]) / f"{scn.method}.pt")

    def on_round(info):
        if info.done and progress is not None:
            progress.put(cell_id)

    try:
        run_scenario(
            scn, work, episodes=payload.get("episodes"), policy_path=policy,
            options=RuntimeOptions(**payload.get("runtime", {})), trace=payload.get("trace", True),
            command=payload.get("command"), progress=False, source=payload.get("source", ""),
            on_round=on_round,
        )
        files = {
            str(p.relative_to(work)): p.read_bytes() for p in sorted(work.rglob("*")) if p.is_file()
        }
        return {"cell_id": cell_id, "ok": True, "files": files, "wall_s": time.time() - started}
    except Exception as exc:  # a failing cell is reported, the others go on
        return {"cell_id": cell_id, "ok": False, "error": f"{type(exc).__name__}: {exc}",
                "traceback": traceback.format_exc(), "wall_s": time.time() - started}
    finally:
        shutil.rmtree(work, ignore_errors=True)


def _store_cell(out: Path, cell: Cell, result: dict[str, Any]) -> None:
    """Place a finished cell's files atomically: write a temp folder, then rename it."""
    cells = out / "cells"
    cells.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{cell.cell_id}.tmp-", dir=cells))
    try:
        for rel, data in result["files"].items():
            path = tmp / rel
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_bytes(data)
        marker = {"cell_id": cell.cell_id, "index": cell.index, "overrides": cell.overrides,
                  "wall_s": result["wall_s"], "finished_at": time.strftime("%Y-%m-%dT%H:%M:%S")}
        (tmp / CELL_MARKER).write_text(json.dumps(marker, indent=2, default=str))
        final = cells / cell.cell_id
        if final.exists():  # an unfinished leftover (no marker): replace it
            shutil.rmtree(final)
        os.replace(tmp, final)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def is_finished(out: Path, cell: Cell) -> bool:
    return (out / "cells" / cell.cell_id / CELL_MARKER).exists()


# ---------------------------------------------------------------------------- backends
class _LocalBackend:
    def __init__(self, jobs: int):
        ctx = get_context("spawn")  # torch and zenoh threads do not survive fork
        self.pool = ProcessPoolExecutor(max_workers=jobs, mp_context=ctx)
        self.manager = ctx.Manager()
        self.progress = self.manager.Queue()

    def submit(self, payload):
        return self.pool.submit(run_cell_payload, payload, self.progress)

    def wait_any(self, pending, timeout_s):
        done, _ = wait(pending, timeout=timeout_s, return_when=FIRST_COMPLETED)
        return [(f, f.result()) for f in done]

    def close(self, cancel: bool = False):
        self.pool.shutdown(wait=not cancel, cancel_futures=cancel)
        self.manager.shutdown()


class _RayBackend:
    def __init__(self, jobs: int, address: str | None):
        try:
            import ray
            from ray.util.queue import Queue as RayQueue
        except ImportError:
            raise UserError("--backend", "Ray is not installed (pip install 'uav-cosim[ray]')",
                            "ray") from None
        self.ray = ray
        if not ray.is_initialized():
            if address:
                ray.init(address=address, log_to_driver=False)
            else:
                ray.init(num_cpus=jobs, include_dashboard=False, log_to_driver=False)
        self._task = ray.remote(num_cpus=1)(run_cell_payload)
        self.progress = RayQueue()

    def submit(self, payload):
        return self._task.remote(payload, self.progress)

    def wait_any(self, pending, timeout_s):
        done, _ = self.ray.wait(list(pending), num_returns=1, timeout=timeout_s)
        return [(ref, self.ray.get(ref)) for ref in done]

    def close(self, cancel: bool = False):
        self.progress.shutdown()
        self.ray.shutdown()


# ---------------------------------------------------------------------------- the sweep
@dataclass
class SweepOutcome:
    cells: list[Cell]
    ran: list[str]
    skipped: list[str]
    failed: dict[str, str]
    results_path: Path | None
    wall_s: float


def run_sweep(
    scn: scn_mod.Scenario,
    out: str | Path,
    *,
    options: dict[str, Any],
    jobs: int = 1,
    backend: str = "local",
    address: str | None = None,
    resume: bool = False,
    force: bool = False,
    only: Iterable[str] = (),
    no_sweep: bool = False,
    progress: Callable[..., Any] | None = None,
    command: list[str] | None = None,
) -> SweepOutcome:
    """Run every cell of `scn` into `out`.

    `options` (plain data) go to every cell: `episodes`, `policy` (one file) or `policy_dir`
    (`<method>.pt` per method; default: the shipped policies), `trace`, `runtime` (the
    `RuntimeOptions` fields), `source`, `command`."""
    out = Path(out)
    cells = plan(scn, only, no_sweep)
    claim_output_folder(out, sweep=True, resume=resume, force=force)
    todo = [c for c in cells if not is_finished(out, c)]
    skipped = [c.cell_id for c in cells if c not in todo]
    episodes_per_cell = options.get("episodes") or scn.evaluation.episodes
    failed: dict[str, str] = {}
    ran: list[str] = []
    t0 = time.time()
    if progress is not None:
        progress("start", cells=len(cells), todo=len(todo), episodes=len(todo) * episodes_per_cell)
    if todo:
        jobs = max(1, min(jobs, len(todo)))
        be = _RayBackend(jobs, address) if backend == "ray" else _LocalBackend(jobs)
        _run_cells(be, out, todo, options, progress, ran, failed)
    results_path = combine(out, cells)
    cell_list = [{"cell_id": c.cell_id, "overrides": c.overrides,
                  "finished": is_finished(out, c)} for c in cells]
    write_json_atomic(out / "manifest.json", sweep_manifest(
        scn, cell_list, failed=failed, options=options, backend=backend, jobs=jobs,
        command=command, wall_s=time.time() - t0))
    return SweepOutcome(cells, ran, skipped, failed, results_path, time.time() - t0)


def _run_cells(be, out: Path, todo: list[Cell], options: dict[str, Any],
               progress: Callable[..., Any] | None, ran: list[str],
               failed: dict[str, str]) -> None:
    """Submit every cell of `todo` to the backend `be` and store each as it finishes (into
    `ran`, or `failed` with its error); Ctrl-C or an error cancels the cells not started."""
    by_id = {c.cell_id: c for c in todo}
    pending = {}
    cancel = True
    try:
        for c in todo:
            payload = {**options, "cell_id": c.cell_id,
                       "scenario": c.scenario.model_dump(mode="json")}
            pending[be.submit(payload)] = c.cell_id
        while pending:
            for handle, result in be.wait_any(pending, 0.2):
                pending.pop(handle)
                cell = by_id[result["cell_id"]]
                if result["ok"]:
                    _store_cell(out, cell, result)
                    ran.append(cell.cell_id)
                else:
                    failed[cell.cell_id] = result["error"]
                    _write_failure(out, cell, result)
                if progress is not None:
                    progress("cell", cell_id=cell.cell_id, ok=result["ok"],
                             error=result.get("error"))
            _drain_progress(be.progress, progress)
        cancel = False
    finally:
        be.close(cancel=cancel)


def _drain_progress(q, progress) -> None:
    while True:
        try:
            cell_id = q.get(block=False)
        except (queue.Empty, EOFError, OSError):
            return
        except Exception:  # Ray's queue raises its own Empty
            return
        if progress is not None:
            progress("episode", cell_id=cell_id)


def _write_failure(out: Path, cell: Cell, result: dict[str, Any]) -> None:
    failures = out / "failures"
    failures.mkdir(parents=True, exist_ok=True)
    write_text_atomic(
        failures / f"{cell.cell_id}.txt",
        f"cell {cell.cell_id}\noverrides {cell.overrides}\n\n{result.get('traceback', '')}",
    )


def combine(out: Path, cells: list[Cell]) -> Path | None:
    """`results.parquet`: every finished cell's episodes, with every swept key as a column."""
    frames = []
    for c in cells:
        path = out / "cells" / c.cell_id / "episodes.csv"
        if not (is_finished(out, c) and path.exists()):
            continue
        df = pd.read_csv(path)
        df.insert(0, "cell_id", c.cell_id)
        for key, value in c.overrides.items():
            # a swept key that names an episode column (seed) keeps both: sweep.<key>
            df[f"sweep.{key}" if key in df.columns else key] = value
        frames.append(df)
    if not frames:
        return None
    table = pd.concat(frames, ignore_index=True)
    path = out / "results.parquet"
    write_parquet_atomic(table, path)
    return path
