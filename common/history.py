"""An actor's recent trajectory chunks, addressed by seq, for receivers that missed some.

Zenoh's advanced publisher (common/bus.py) already keeps a history that a returning subscriber
recovers from, but its recovery query has a fixed 10 s timeout in eclipse-zenoh 1.10.2, and on
a loaded machine a restarted recorder was seen to lose 490 chunks of one actor that way while
they were still in that actor's cache. Trajectory chunks carry their own identity,
``(actor, seq)``, so the recorder knows exactly which ones it lacks; this is the second way to
get them back, under our own timeouts and retries:

    actor:    history = ChunkHistory(recovery_s, max_bytes); history.add(seq, payload, stamp)
              bus.serve_many(topics.history(name), history.replies)       # ?from=A&to=B
    recorder: fetch(bus, topics.history(name), missing_seqs) -> replies (payload + stamp)

Bounded by age (``bus.recovery_s``) and bytes (``bus.history_mib``), like the Zenoh cache.
"""

from __future__ import annotations

import collections
import threading
import time
from typing import Iterator

MAX_RANGE = 4096  # seqs per request: a query cannot ask an actor to send without bound


class ChunkHistory:
    """The chunks an actor published in the last ``max_age_s``, at most ``max_bytes`` of them."""

    def __init__(self, max_age_s: float, max_bytes: int):
        self.max_age_s = max_age_s
        self.max_bytes = max_bytes
        self._chunks: collections.deque[tuple[float, int, bytes, bytes]] = collections.deque()
        self._bytes = 0
        self._lock = threading.Lock()   # replies run in Zenoh's threads

    def add(self, seq: int, payload: bytes, stamp: bytes) -> None:
        now = time.monotonic()
        with self._lock:
            self._chunks.append((now, seq, payload, stamp))
            self._bytes += len(payload)
            while self._chunks and (self._bytes > self.max_bytes or self._chunks[0][0] < now - self.max_age_s):
                self._bytes -= len(self._chunks.popleft()[2])

    def __len__(self) -> int:
        return len(self._chunks)

    def replies(self, parameters: str) -> Iterator[tuple[bytes, bytes]]:
        """(payload, stamp) of every held chunk with ``from <= seq <= to`` (query parameters
        ``from=A;to=B``; at most :data:`MAX_RANGE` seqs); nothing for a malformed query."""
        bounds = parse_range(parameters)
        if bounds is None:
            return iter(())
        low, high = bounds
        with self._lock:
            found = [(payload, stamp) for _, seq, payload, stamp in self._chunks if low <= seq <= high]
        return iter(found)


def parse_range(parameters: str) -> tuple[int, int] | None:
    values = {}
    for part in parameters.replace("&", ";").split(";"):
        name, _, value = part.partition("=")
        values[name.strip()] = value.strip()
    try:
        low, high = int(values["from"]), int(values["to"])
    except (KeyError, ValueError):
        return None
    if low < 0 or high < low or high - low >= MAX_RANGE:
        return None
    return low, high


def ranges(seqs: list[int], limit: int = MAX_RANGE) -> list[tuple[int, int]]:
    """Sorted seqs as (first, last) runs, each at most ``limit`` long."""
    out: list[tuple[int, int]] = []
    for seq in sorted(seqs):
        if out and seq == out[-1][1] + 1 and seq - out[-1][0] < limit:
            out[-1] = (out[-1][0], seq)
        else:
            out.append((seq, seq))
    return out
