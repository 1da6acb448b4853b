"""A worker task that a signal stopped, as a training reports it (imports nothing heavy)."""

import time


def stop_after(seconds: float, message: str) -> None:
    time.sleep(seconds)
    raise KeyboardInterrupt(message)
