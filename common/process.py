"""What every role's process does the same way: stop on a signal, drain before exiting."""

from __future__ import annotations

import logging
import signal
import time
from typing import Callable

log = logging.getLogger(__name__)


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


def drain_until_quiet(drain: Callable[[], int], quiet_s: float = 0.5, max_s: float = 10.0) -> bool:
    """Call ``drain`` (returns how many messages it took) until nothing arrived for
    ``quiet_s``: what senders that stopped first still had in flight is taken in. At most
    ``max_s``: a sender that never stops (one outside the run, or a flood) cannot hold a
    stopping process on the bus until it is killed. Returns whether the bus went quiet."""
    start = quiet_since = time.monotonic()
    taken = 0
    while time.monotonic() - quiet_since < quiet_s:
        if time.monotonic() - start >= max_s:
            log.warning("still receiving after %.0f s of draining (%d messages): stopping anyway; "
                        "is a process outside the run still publishing on its keys?", max_s, taken)
            return False
        if got := drain():
            taken += got
            quiet_since = time.monotonic()
        time.sleep(0.01)
    return True
