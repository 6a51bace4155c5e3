"""How a training command ends: Ctrl-C and SIGTERM (a checkpoint, then one line) and write
errors (one line naming the file).

:func:`run_script` is each script's ``__main__``: SIGTERM stops a run as Ctrl-C does; the
routines then write a checkpoint and raise :class:`Interrupted`, which ends the command with one
line (``interrupted at 12,345 steps; checkpoint written to ...; continue with --resume``) and
status 130 (SIGINT) or 143 (SIGTERM); a :class:`WriteError` (a full disk) ends it with one line
naming the file and the cause, status 1. :class:`StopOnSignal` (an SB3 callback) makes a signal
stop training between two env steps, never inside a numba kernel.
"""

from __future__ import annotations

import signal
import threading
from collections.abc import Callable
from typing import Any

from stable_baselines3.common.callbacks import BaseCallback

from rhpc_env.lab.training.args import say
from rhpc_env.lab.training.writes import WriteError


class Interrupted(KeyboardInterrupt):
    """A run stopped by Ctrl-C (SIGINT) or SIGTERM (:func:`run_script` turns SIGTERM into
    it); ``str()`` is the line :func:`run_script` says, ``signum`` the signal."""

    def __init__(self, signum: int = signal.SIGINT, message: str | None = None) -> None:
        super().__init__(message)
        self.signum = int(signum)
        self.message = message

    @classmethod
    def of(cls, cause: KeyboardInterrupt, message: str) -> Interrupted:
        """``message`` for the interrupt ``cause`` (a plain KeyboardInterrupt is Ctrl-C's)."""
        return cls(getattr(cause, "signum", signal.SIGINT), message)

    def __str__(self) -> str:
        return self.message or (f"interrupted ({signal.Signals(self.signum).name}) before it "
                                f"could write a checkpoint of the moment; --resume continues "
                                f"from the run's last checkpoint, if it has one")


def run_script(main: Callable[[list[str] | None], int], argv: list[str] | None = None) -> int:
    """Run a training script's ``main(argv)`` as a command (its ``__main__``): SIGTERM stops it
    as Ctrl-C does, and an interrupt (:class:`Interrupted`: the routines write a checkpoint
    first) or a :class:`WriteError` ends it with one line on stderr instead of a traceback.
    Returns the exit status: ``main``'s, 128 + the signal's number (130 for Ctrl-C, 143 for
    SIGTERM), or 1 for a write error."""
    previous = signal.signal(signal.SIGTERM, _terminate)
    try:
        return main(argv)
    except (KeyboardInterrupt, SystemError) as err:
        cause = err if isinstance(err, KeyboardInterrupt) else err.__cause__ or err.__context__
        if not isinstance(cause, KeyboardInterrupt):  # a SystemError of its own
            raise
        stop = cause if isinstance(cause, Interrupted) else Interrupted()
        say(str(stop))
        return 128 + stop.signum
    except WriteError as err:
        say(f"error: {err}")
        return 1
    finally:
        signal.signal(signal.SIGTERM, previous)


def _terminate(signum: int, frame: object) -> None:
    raise Interrupted(signum)


class StopOnSignal(BaseCallback):
    """Inside ``with``, a SIGINT or SIGTERM stops training between two env steps (this callback
    raises :class:`Interrupted` there, or on leaving the block if training ended first): Python
    would raise Ctrl-C's KeyboardInterrupt wherever it lands, and one inside a numba kernel
    surfaces as a SystemError. A second signal raises at once; an ignored signal stays
    ignored; outside the main thread it changes nothing."""

    def __init__(self) -> None:
        super().__init__()
        self.pending: int | None = None
        self._previous: dict[int, Any] = {}

    def __enter__(self) -> StopOnSignal:
        if threading.current_thread() is threading.main_thread():
            for signum in (signal.SIGINT, signal.SIGTERM):
                if signal.getsignal(signum) is not signal.SIG_IGN:
                    self._previous[signum] = signal.signal(signum, self._note)
        return self

    def __exit__(self, kind: type | None, *exc: object) -> None:
        for signum, handler in self._previous.items():
            signal.signal(signum, handler)
        if kind is None and self.pending is not None:
            raise Interrupted(self.pending)

    def _note(self, signum: int, frame: object) -> None:
        if self.pending is not None:
            raise Interrupted(signum)
        self.pending = signum

    def _on_step(self) -> bool:
        if self.pending is not None:
            raise Interrupted(self.pending)
        return True
