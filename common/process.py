"""What every role's process does the same way: stop on a signal, drain before exiting."""

from __future__ import annotations

import signal
import time
from typing import Callable


class StopFlag:
    """Set by SIGINT or SIGTERM; a role's loop checks it and shuts down cleanly."""

    def __init__(self):
        self.stopped = False
        signal.signal(signal.SIGINT, self._on_signal)
        signal.signal(signal.SIGTERM, self._on_signal)

    def _on_signal(self, signum, frame) -> None:
        self.stopped = True

    def __bool__(self) -> bool:
        return self.stopped


def drain_until_quiet(drain: Callable[[], int], quiet_s: float = 0.5) -> None:
    """Call ``drain`` (returns how many messages it took) until nothing arrived for
    ``quiet_s``: what senders that stopped first still had in flight is taken in."""
    quiet_since = time.monotonic()
    while time.monotonic() - quiet_since < quiet_s:
        if drain():
            quiet_since = time.monotonic()
        time.sleep(0.01)
