"""Progress reporting for long jobs: a tqdm bar on a terminal, periodic lines in a log.

:func:`progress_bar` takes tqdm's constructor arguments. When its stream
(stderr by default) is a terminal it returns a ``tqdm`` bar. Otherwise (a job
whose stderr goes to a log file or a pipe) it returns a :class:`LineProgress`.
That object has the same ``update`` / ``set_postfix`` / ``close`` methods. It
prints one line at most every ``interval`` seconds (and one when it closes),
never carriage-return bars: a long job's log stays a few lines per minute.

Two environment variables change this:

* ``PIJEPA_PROGRESS=bar`` or ``lines`` forces one style whatever the stream;
* ``PIJEPA_PROGRESS_INTERVAL`` (seconds, default 5) sets the spacing of lines.

Example:
    >>> import io
    >>> out = io.StringIO()
    >>> bar = progress_bar(total=4, desc="demo", unit="ep", file=out, interval=0)
    >>> for _ in range(4):
    ...     bar.update(1)
    >>> bar.close()
    >>> out.getvalue().splitlines()[-1].startswith("[demo] 4/4 ep (100%)")
    True
"""

from __future__ import annotations

import os
import sys
import time
from typing import Any, TextIO

from tqdm.auto import tqdm

#: Seconds between two lines of a :class:`LineProgress` (``PIJEPA_PROGRESS_INTERVAL``).
DEFAULT_INTERVAL = 5.0


def _interval() -> float:
    raw = os.environ.get("PIJEPA_PROGRESS_INTERVAL")
    if raw is None:
        return DEFAULT_INTERVAL
    try:
        return max(0.0, float(raw))
    except ValueError:
        raise ValueError(
            f"PIJEPA_PROGRESS_INTERVAL: expected a number of seconds, found {raw!r}"
        ) from None


def _is_terminal(stream: TextIO) -> bool:
    try:
        return bool(stream.isatty())
    except (AttributeError, ValueError):  # closed or not a file
        return False


def _clock(seconds: float) -> str:
    seconds = int(max(0.0, seconds))
    h, rest = divmod(seconds, 3600)
    m, s = divmod(rest, 60)
    return f"{h}:{m:02d}:{s:02d}" if h else f"{m}:{s:02d}"


def _number(value: float) -> str:
    return str(int(value)) if float(value).is_integer() else f"{value:.1f}"


class LineProgress:
    """A progress reporter that prints a line every ``interval`` seconds, for logs.

    Accepts tqdm's constructor arguments (those that make no sense without a
    terminal, e.g. ``bar_format``, ``dynamic_ncols``, ``position``, ``leave``, are ignored).

    Args:
        total: expected count (None: unknown).
        desc: label printed in brackets at the start of each line.
        unit: name of the counted unit.
        initial: count to start from (a resumed job).
        disable: print nothing.
        file: stream to print to (default ``sys.stderr``).
        interval: seconds between lines (default ``PIJEPA_PROGRESS_INTERVAL`` or 5).
    """

    def __init__(
        self,
        iterable=None,
        *,
        total: float | None = None,
        desc: str | None = None,
        unit: str = "it",
        initial: float = 0,
        disable: bool = False,
        file: TextIO | None = None,
        interval: float | None = None,
        **_ignored: Any,
    ):
        self.iterable = iterable
        if total is None and iterable is not None and hasattr(iterable, "__len__"):
            total = len(iterable)
        self.total = total
        self.desc = desc or ""
        self.unit = unit
        self.n = initial
        self._initial = initial
        self.disable = bool(disable)
        self.file = file
        self.interval = _interval() if interval is None else float(interval)
        self.postfix = ""
        self._start = time.monotonic()
        self._last = self._start
        self._closed = False

    # tqdm-compatible API -------------------------------------------------------------
    def __iter__(self):
        for item in self.iterable:
            yield item
            self.update(1)
        self.close()

    def __enter__(self) -> LineProgress:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def update(self, n: float = 1) -> None:
        """Add ``n`` to the count; print a line if ``interval`` seconds passed since the last."""
        self.n += n
        now = time.monotonic()
        if now - self._last >= self.interval:
            self._last = now
            self._print(now)

    def set_postfix(self, ordered_dict: dict | None = None, refresh: bool = True, **kwargs) -> None:
        """Extra ``key=value`` fields at the end of the next lines."""
        items = {**(ordered_dict or {}), **kwargs}
        self.postfix = ", ".join(f"{k}={v}" for k, v in items.items())

    def set_postfix_str(self, s: str = "", refresh: bool = True) -> None:
        """Extra text at the end of the next lines."""
        self.postfix = str(s)

    def set_description(self, desc: str | None = None, refresh: bool = True) -> None:
        """Change the label."""
        self.desc = desc or ""

    def refresh(self) -> None:
        """Nothing to redraw (lines are printed by :meth:`update`)."""

    def close(self) -> None:
        """Print the final line (once)."""
        if self._closed:
            return
        self._closed = True
        if self.n != self._initial or self.total:
            self._print(time.monotonic(), final=True)

    # ---------------------------------------------------------------------------------
    def line(self, now: float | None = None) -> str:
        """The current progress line."""
        now = time.monotonic() if now is None else now
        elapsed = now - self._start
        done = self.n - self._initial
        rate = done / elapsed if elapsed > 0 else 0.0
        parts = [f"[{self.desc}] " if self.desc else ""]
        if self.total:
            parts.append(
                f"{_number(self.n)}/{_number(self.total)} {self.unit} "
                f"({100.0 * self.n / self.total:.0f}%)"
            )
        else:
            parts.append(f"{_number(self.n)} {self.unit}")
        parts.append(f", {rate:.3g} {self.unit}/s, elapsed {_clock(elapsed)}")
        if self.total and rate > 0 and self.n < self.total:
            parts.append(f", eta {_clock((self.total - self.n) / rate)}")
        if self.postfix:
            parts.append(f", {self.postfix}")
        return "".join(parts)

    def _print(self, now: float, final: bool = False) -> None:
        if self.disable:
            return
        stream = self.file if self.file is not None else sys.stderr
        try:
            line = self.line(now)
            if final and not line.endswith("done"):
                line += " done"
            print(line, file=stream, flush=True)
        except (BrokenPipeError, ValueError):  # the reader went away (`| head`) or stream closed
            self.disable = True


def progress_bar(*args, **kwargs):
    """A tqdm bar when the output stream is a terminal, else a :class:`LineProgress`.

    Takes tqdm's arguments (``total``, ``desc``, ``unit``, ``initial``,
    ``disable``, ``file``, ``leave``...); ``interval`` (seconds between lines)
    applies to the line style only. ``PIJEPA_PROGRESS=bar|lines`` forces a style.
    """
    interval = kwargs.pop("interval", None)
    style = os.environ.get("PIJEPA_PROGRESS", "").strip().lower()
    if style not in ("", "bar", "lines"):
        raise ValueError(f"PIJEPA_PROGRESS: expected 'bar' or 'lines', found {style!r}")
    stream = kwargs.get("file") or sys.stderr
    if style == "bar" or (style == "" and _is_terminal(stream)):
        return tqdm(*args, **kwargs)
    return LineProgress(*args, interval=interval, **kwargs)


__all__ = ["DEFAULT_INTERVAL", "LineProgress", "progress_bar"]
