"""Atomic output helpers: a file either appears complete at its final path or not at all.

Every writer in the project goes through these. The pattern is the usual one: write to a
temporary file in the *same directory* as the target (so the final rename never crosses a
filesystem), flush and ``fsync`` it, then ``os.replace`` it onto the target. An exception in
between -- including ``KeyboardInterrupt`` -- removes the temporary file and leaves whatever was
at the target before untouched.

    with atomic_path("results/run/summary.csv") as tmp:
        df.to_csv(tmp, index=False)

Temporary names look like ``.<name>.tmp-<pid>-<random>`` (hidden, and recognisable, so a crash
that kills the process outright -- SIGKILL, power loss -- leaves a file that is obviously
debris; :func:`stale_temp_files` lists them).

The parent directory is not created: a missing directory raises ``FileNotFoundError`` as any
``open`` would.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import secrets
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any

__all__ = [
    "atomic_path",
    "commit_temp",
    "discard_temp",
    "stale_temp_files",
    "temp_path_for",
    "to_jsonable",
    "write_bytes_atomic",
    "write_csv_atomic",
    "write_json_atomic",
    "write_parquet_atomic",
    "write_text_atomic",
]

_TMP_MARK = ".tmp-"


def temp_path_for(path: str | os.PathLike[str]) -> Path:
    """A fresh temporary path next to ``path``: ``<dir>/.<name>.tmp-<pid>-<8 hex>``.

    The file is not created."""
    p = Path(path)
    return p.with_name(f".{p.name}{_TMP_MARK}{os.getpid()}-{secrets.token_hex(4)}")


def stale_temp_files(path: str | os.PathLike[str]) -> list[Path]:
    """Temporary files left next to ``path`` by writers of it that died (any pid)."""
    p = Path(path)
    prefix = f".{p.name}{_TMP_MARK}"
    parent = p.parent
    if not parent.is_dir():
        return []
    return sorted(q for q in parent.iterdir() if q.name.startswith(prefix))


def _fsync_file(path: Path) -> None:
    # "r+b" rather than O_RDONLY so that fsync also works where a read-only handle cannot
    # be synced (Windows).
    with open(path, "r+b") as fh:
        os.fsync(fh.fileno())


def _fsync_dir(directory: Path) -> None:
    """Make the rename itself durable (POSIX); a no-op where directories cannot be opened."""
    if os.name != "posix":
        return
    try:
        fd = os.open(directory, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def commit_temp(tmp: str | os.PathLike[str], final: str | os.PathLike[str], *,
                fsync: bool = True) -> Path:
    """fsync ``tmp`` and ``os.replace`` it onto ``final``; returns ``final`` as a Path."""
    tmp_p, final_p = Path(tmp), Path(final)
    if fsync:
        _fsync_file(tmp_p)
    os.replace(tmp_p, final_p)
    if fsync:
        _fsync_dir(final_p.parent if str(final_p.parent) else Path("."))
    return final_p


def discard_temp(tmp: str | os.PathLike[str]) -> None:
    """Remove ``tmp`` if it exists; never raises for a missing file."""
    with contextlib.suppress(FileNotFoundError):
        os.unlink(tmp)


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike[str], *, fsync: bool = True) -> Iterator[Path]:
    """Yield a temporary path next to ``path``; on normal exit move it onto ``path``.

    The body must create the file at the yielded path. On any exception (``BaseException``,
    so ``KeyboardInterrupt`` and ``SystemExit`` too) the temporary file is removed, the target
    is left as it was, and the exception propagates.
    """
    tmp = temp_path_for(path)
    try:
        yield tmp
        commit_temp(tmp, path, fsync=fsync)
    except BaseException:
        discard_temp(tmp)
        raise


def write_bytes_atomic(path: str | os.PathLike[str], data: bytes) -> Path:
    """Atomically write ``data`` to ``path``."""
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as fh:
            fh.write(data)
    return Path(path)


def write_text_atomic(path: str | os.PathLike[str], text: str, *,
                      encoding: str = "utf-8") -> Path:
    """Atomically write ``text`` to ``path``, byte for byte (no newline translation)."""
    with atomic_path(path) as tmp:
        with open(tmp, "w", encoding=encoding, newline="") as fh:
            fh.write(text)
    return Path(path)


def to_jsonable(obj: Any, *, nan_as_null: bool = True) -> Any:
    """Convert numpy scalars/arrays, tuples, sets, Paths and mappings into plain JSON types.

    Non-finite floats become ``None`` when ``nan_as_null`` (strict JSON has no NaN/Infinity).
    Objects of unknown type are returned unchanged (``json`` then decides: a ``default`` hook
    or a ``TypeError``)."""
    if obj is None or isinstance(obj, (str, bool, int)):
        return obj
    if isinstance(obj, float):
        if nan_as_null and not math.isfinite(obj):
            return None
        return obj
    if isinstance(obj, Mapping):
        return {str(k) if not isinstance(k, str) else k: to_jsonable(v, nan_as_null=nan_as_null)
                for k, v in obj.items()}
    if isinstance(obj, (list, tuple, set, frozenset)):
        return [to_jsonable(v, nan_as_null=nan_as_null) for v in obj]
    if isinstance(obj, os.PathLike):
        return os.fspath(obj)
    # numpy without importing it: arrays and scalars both have .tolist()
    tolist = getattr(obj, "tolist", None)
    if callable(tolist) and type(obj).__module__ == "numpy":
        return to_jsonable(tolist(), nan_as_null=nan_as_null)
    return obj


def write_json_atomic(path: str | os.PathLike[str], obj: Any, *, indent: int | None = 2,
                      sort_keys: bool = False, nan_as_null: bool = True,
                      default: Any = None) -> Path:
    """Atomically write ``obj`` as JSON (UTF-8, ``indent`` spaces, trailing newline).

    numpy values are converted; NaN/Infinity become ``null`` unless ``nan_as_null=False``
    (then they raise ``ValueError``: the output is always strict JSON)."""
    data = to_jsonable(obj, nan_as_null=nan_as_null)
    with atomic_path(path) as tmp:
        with open(tmp, "w", encoding="utf-8", newline="\n") as fh:
            json.dump(data, fh, indent=indent, sort_keys=sort_keys, allow_nan=False,
                      ensure_ascii=False, default=default)
            fh.write("\n")
    return Path(path)


def _as_frame(df_or_rows: Any):
    import pandas as pd

    if isinstance(df_or_rows, pd.DataFrame):
        return df_or_rows
    if isinstance(df_or_rows, Sequence) and not isinstance(df_or_rows, (str, bytes)):
        return pd.DataFrame(list(df_or_rows))
    raise TypeError(
        f"expected a pandas DataFrame or a list of dicts, got {type(df_or_rows).__name__}")


def write_csv_atomic(df_or_rows: Any, path: str | os.PathLike[str], **to_csv_kwargs: Any) -> Path:
    """Atomically write a DataFrame (or a list of dicts, one per row) as CSV.

    ``index=False`` unless given; other keyword arguments go to ``DataFrame.to_csv``."""
    df = _as_frame(df_or_rows)
    to_csv_kwargs.setdefault("index", False)
    with atomic_path(path) as tmp:
        df.to_csv(tmp, **to_csv_kwargs)
    return Path(path)


def write_parquet_atomic(df: Any, path: str | os.PathLike[str], **to_parquet_kwargs: Any) -> Path:
    """Atomically write a DataFrame (or a list of dicts) as Parquet (pyarrow engine)."""
    frame = _as_frame(df)
    to_parquet_kwargs.setdefault("engine", "pyarrow")
    with atomic_path(path) as tmp:
        frame.to_parquet(tmp, **to_parquet_kwargs)
    return Path(path)
