"""Worker tasks that a signal stops, as a training reports it (they import nothing heavy)."""

import signal
import time


def stop_after(seconds: float, message: str) -> None:
    """A task that ends by itself, as a stopped training does."""
    time.sleep(seconds)
    raise KeyboardInterrupt(message)


def stop_on_signal(seconds: float, message: str, ready: str) -> str:
    """Wait up to ``seconds`` for SIGINT or SIGTERM, as a training's steps do; stop with ``message`` on
    it (after a checkpoint, for a training), else return: no signal reached this worker.
    The file ``ready`` is made once the handler is in place."""
    signalled = []
    for signum in (signal.SIGINT, signal.SIGTERM):  # as a training's StopRequests does
        signal.signal(signum, lambda signum, frame: signalled.append(signum))
    open(ready, "w").close()
    end = time.monotonic() + seconds
    while not signalled and time.monotonic() < end:
        time.sleep(0.01)
    if signalled:
        raise KeyboardInterrupt(message)
    return "no signal"


def report_after_a_slow_stop(seconds: float, message: str, ready: str) -> str:
    """Wait up to ``seconds`` under the process's own SIGINT handler; on ``KeyboardInterrupt``
    take half a second to stop (as a unit saving its last piece does), then report ``message``.
    The file ``ready`` holds this worker's pid."""
    import os

    with open(ready + ".tmp", "w") as f:
        f.write(str(os.getpid()))
    os.replace(ready + ".tmp", ready)
    try:
        time.sleep(seconds)
    except KeyboardInterrupt:
        time.sleep(0.5)  # a copy of the signal that lands here must not lose the report
        raise KeyboardInterrupt(message) from None
    return "no signal"
