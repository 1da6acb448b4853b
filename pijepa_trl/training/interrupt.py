"""Ctrl-C and SIGTERM during a training: stop between two steps, with a checkpoint.

Python raises ``KeyboardInterrupt`` wherever the signal lands, inside the optimiser's
step as well, where a checkpoint could hold a half-updated model: so no checkpoint was
written then, and only the last ``ckpt_every`` one survived. :class:`StopRequests`
turns the first signal into a flag the training loop reads after each step; the loop
then writes its checkpoint at that step and raises :class:`TrainingInterrupted`.

Under ``torchrun`` the terminal's Ctrl-C reaches every worker, and the agent forwards
the same signal to them once more: a signal within ``REPEAT_WINDOW_S`` of the first is
that copy and is ignored. A later one (the user pressing Ctrl-C again while the
checkpoint is written) stops at once, as Python's own handler would.
"""

from __future__ import annotations

import signal
import threading
import time

#: Seconds after the first signal during which a second one counts as its copy.
REPEAT_WINDOW_S = 1.0

_SIGNALS = (signal.SIGINT, signal.SIGTERM)


def _install(handler) -> dict[int, object]:
    """``handler`` for SIGINT and SIGTERM; returns the handlers it replaced.

    An ignored signal stays ignored: a shell starts its background jobs with SIGINT
    ignored, so that a Ctrl-C meant for the script spares them.
    """
    return {
        signum: signal.signal(signum, handler)
        for signum in _SIGNALS
        if signal.getsignal(signum) is not signal.SIG_IGN
    }


class TrainingInterrupted(KeyboardInterrupt):
    """A training stopped by a signal, after writing its checkpoint at the step it reached."""


class StopRequests:
    """Within ``with``: SIGINT and SIGTERM set :attr:`requested` instead of stopping.

    Outside the main thread (where Python cannot install handlers) it does nothing, and
    a signal behaves as it always does; so does a signal this process ignores.
    """

    def __init__(self) -> None:
        self.first_at: float | None = None
        self.signal: int | None = None
        self._previous: dict[int, object] = {}

    @property
    def requested(self) -> bool:
        """True once a stop signal arrived."""
        return self.first_at is not None

    def _handle(self, signum: int, frame) -> None:
        now = time.monotonic()
        if self.first_at is None:
            self.first_at, self.signal = now, signum
        elif now - self.first_at > REPEAT_WINDOW_S:
            self._restore()
            raise KeyboardInterrupt

    def _restore(self) -> None:
        for signum, handler in self._previous.items():
            # None: a handler installed from C, which Python cannot put back
            signal.signal(signum, signal.SIG_DFL if handler is None else handler)
        self._previous.clear()

    def __enter__(self) -> StopRequests:
        if threading.current_thread() is threading.main_thread():
            self._previous = _install(self._handle)
        return self

    def __exit__(self, *exc) -> None:
        self._restore()


class _InterruptOnce:
    """A handler that raises ``KeyboardInterrupt`` on a stop signal, except on the copy of
    one that arrives within ``REPEAT_WINDOW_S`` of it."""

    def __init__(self) -> None:
        self.last: float | None = None

    def __call__(self, signum: int, frame) -> None:
        now = time.monotonic()
        if self.last is not None and now - self.last <= REPEAT_WINDOW_S:
            return
        self.last = now
        raise KeyboardInterrupt


def interrupt_once_per_stop() -> None:
    """In a worker process: SIGINT and SIGTERM raise ``KeyboardInterrupt``, and a copy of the
    signal within ``REPEAT_WINDOW_S`` is ignored.

    A terminal's Ctrl-C reaches a worker directly and again through the main process, which
    passes on what it gets; with Python's own handler the copy lands while the worker reports
    the first (its exception being pickled for the main process) and the report is lost. A
    signal the process was started ignoring stays ignored. A training's
    :class:`StopRequests` puts this handler back when it ends.
    """
    _install(_InterruptOnce())


__all__ = ["REPEAT_WINDOW_S", "StopRequests", "TrainingInterrupted", "interrupt_once_per_stop"]
