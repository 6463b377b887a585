"""How a command ends when it does not succeed: SIGTERM the way Ctrl-C does, an OSError as
one line.

A scheduler, ``timeout`` or ``kill`` ends a process with SIGTERM; Python's default for it is to
die at once, leaving a sweep's workers running and no partial outputs. Here SIGTERM raises
:class:`Terminated`, a ``KeyboardInterrupt``, so every clean stop written for Ctrl-C (a run's
partial outputs, a sweep's finished cells, a training checkpoint) serves it too; the signal
number it carries gives the exit status 128 + signum that shells expect. An OSError (a
read-only folder, a full disk) is the system's answer, not a bug of this tool: one line naming
the path suffices.
"""

from __future__ import annotations

import contextlib
import errno
import signal
import threading
from collections.abc import Iterator
from typing import Any

__all__ = ["HardAbort", "Terminated", "exit_status", "install_stop_handlers", "os_error_line",
           "restore_handlers", "sigterm_as_interrupt", "stop_exception", "stop_line"]


class Terminated(KeyboardInterrupt):
    """A stop signal other than SIGINT, raised as a KeyboardInterrupt."""

    def __init__(self, signum: int = signal.SIGTERM):
        self.signum = int(signum)
        super().__init__(signal.Signals(self.signum).name)


def stop_exception(signum: int | None) -> KeyboardInterrupt:
    """What to raise for a stop asked by ``signum`` (None or SIGINT: a plain Ctrl-C)."""
    return KeyboardInterrupt() if signum in (None, signal.SIGINT) else Terminated(signum)


def exit_status(exc: BaseException) -> int:
    """128 + the signal that stopped the command (130 for Ctrl-C, 143 for SIGTERM)."""
    return 128 + getattr(exc, "signum", int(signal.SIGINT))


def stop_line(exc: KeyboardInterrupt, out: str | None = None) -> str:
    """What a stopped command says: interrupted or stopped by the signal, and where what it
    finished is (the command wrote it on its way out)."""
    why = "interrupted" if exit_status(exc) == 130 else f"stopped by {exc}"
    return why + (f"; what finished is kept in {out}" if out else "")


def _raise_terminated(signum: int, frame: Any) -> None:
    raise Terminated(signum)


@contextlib.contextmanager
def sigterm_as_interrupt() -> Iterator[None]:
    """Inside: SIGTERM raises :class:`Terminated` in the main thread (elsewhere nothing
    changes: only the main thread may set handlers); the previous handler comes back after."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    old = signal.signal(signal.SIGTERM, _raise_terminated)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, old)


def os_error_line(exc: OSError, out: str | None = None) -> str:
    """``<path>: <reason> (<ERRNO>)``; the output folder ``out`` stands in for the path when
    the error names none (a full disk is seen at a write, not at an open)."""
    where = exc.filename if exc.filename is not None else (
        f"writing to --out {out}" if out and exc.errno is not None else None)
    what = exc.strerror or str(exc) or type(exc).__name__
    code = f" ({errno.errorcode[exc.errno]})" if exc.errno in errno.errorcode else ""
    return f"{where}: {what}{code}" if where else f"{what}{code}"


# ---------------------------------------------------------------------------- training stops
class HardAbort(KeyboardInterrupt):
    """A second Ctrl-C (or SIGTERM): abort now, without a checkpoint."""


_STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)


def install_stop_handlers(trainer) -> dict[int, Any] | None:
    """A training's stops: the first Ctrl-C or SIGTERM asks ``trainer`` to stop cleanly at the
    end of its env step (``trainer.request_stop``); a second aborts at once."""
    if threading.current_thread() is not threading.main_thread():
        return None

    def handler(signum: int, frame: Any) -> None:
        if trainer._stop:
            raise HardAbort
        trainer.request_stop(signum)

    return {sig: signal.signal(sig, handler) for sig in _STOP_SIGNALS}


def restore_handlers(old: dict[int, Any] | None) -> None:
    for sig, handler in (old or {}).items():
        with contextlib.suppress(ValueError, TypeError):
            signal.signal(sig, handler)
