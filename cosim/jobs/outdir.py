"""The output folder of a run or a sweep: never written over by accident.

A run or sweep starts only in a folder that does not exist yet or is empty. ``--resume``
continues a sweep in its own folder. ``--force`` replaces a folder that holds an earlier
uav-cosim output as a whole (no stale trace of a longer earlier run is left behind). A folder
that holds anything else is never emptied, with or without ``--force``.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

from cosim.errors import UserError

__all__ = ["claim_output_folder"]

_TOOL_PREFIX = "uav-cosim"


def _tool_of(folder: Path) -> str | None:
    """The ``tool`` a uav-cosim manifest in ``folder`` names, else None."""
    try:
        tool = json.loads((folder / "manifest.json").read_text()).get("tool")
    except (OSError, ValueError, AttributeError):
        return None
    return tool if isinstance(tool, str) and tool.startswith(_TOOL_PREFIX) else None


def _is_sweep(folder: Path) -> bool:
    return (folder / "cells").is_dir() or (_tool_of(folder) or "").endswith("sweep")


def _listing(folder: Path, most: int = 4) -> str:
    names = sorted(p.name for p in folder.iterdir())
    return ", ".join(names[:most]) + (f" and {len(names) - most} more" if len(names) > most else "")


def claim_output_folder(out: str | Path, *, sweep: bool = False, resume: bool = False,
                        force: bool = False) -> Path:
    """Make ``out`` ready for a run (or, ``sweep``, a sweep) and return it; a
    :class:`UserError` naming ``--out`` when that would overwrite something."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise UserError("--out", "is a file, not a folder", str(out))
    if not out.exists() or not any(out.iterdir()):
        out.mkdir(parents=True, exist_ok=True)
        return out
    is_sweep, is_run = _is_sweep(out), _tool_of(out) is not None
    if resume:
        if sweep and is_sweep:
            return out
        raise UserError("--out", "--resume continues a sweep in its own folder; this one holds "
                                 "no sweep", str(out))
    if force and (is_run or is_sweep):
        shutil.rmtree(out)
        out.mkdir(parents=True)
        return out
    if force:
        raise UserError("--out", f"holds files that are not a uav-cosim output ({_listing(out)}); "
                                 "--force replaces only an earlier run or sweep", str(out))
    what = ("an earlier sweep" if is_sweep else
            "an earlier run" if is_run else f"other files ({_listing(out)})")
    hint = "pass --resume to continue it, " if sweep and is_sweep else ""
    raise UserError("--out", f"is not empty: it holds {what}; {hint}pass --force to replace it "
                             "whole, or choose another folder", str(out))
