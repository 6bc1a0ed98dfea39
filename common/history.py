"""An actor's recent trajectory chunks, addressed by seq, for receivers that missed some.

Zenoh's advanced publisher (common/bus.py) already keeps a history that a returning subscriber
recovers from, but its recovery query has a fixed 10 s timeout in eclipse-zenoh 1.10.2, and on
a loaded machine a restarted recorder was seen to lose 490 chunks of one actor that way while
they were still in that actor's cache. Trajectory chunks carry their own identity,
``(actor, seq)``, so the recorder knows exactly which ones it lacks; this is the second way to
get them back, under our own timeouts and retries:

    actor:    history = ChunkHistory(recovery_s, max_bytes); history.add(seq, payload, stamp)
              bus.serve_many(topics.history(name), history.replies)       # ?from=A&to=B
    receiver: seen = SeenChunks(...); seen.add(actor, seq) per chunk that came
              refetch(bus, topics, actor, seen.gaps(actor)) -> the chunks found, as Received

Bounded by age (``bus.recovery_s``) and bytes (``bus.history_mib``), like the Zenoh cache. The
receivers are the recorder (deploy/recorder.py) and the learner (learner/refill.py): both keep a
:class:`SeenChunks`, so each knows the seqs it lacks and counts what no history holds any more.
"""

from __future__ import annotations

import collections
import threading
import time
from typing import TYPE_CHECKING, Iterator

from zforce.common.protocol import ProtocolError, Stats, decode, peek

if TYPE_CHECKING:
    from zforce.common.bus import Bus, Received
    from zforce.common.topics import Topics

MAX_RANGE = 4096  # seqs per request: a query cannot ask an actor to send without bound
MAX_GAPS = 16 * MAX_RANGE  # seqs one gaps() call lists: a forged "published" count cannot make it loop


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


class SeenChunks:
    """Every (actor, seq) a receiver has, and the seqs missing among them.

    Zenoh's miss detection only sees gaps after a publisher's first sample that reached us, so
    a receiver that was stopped before an actor's first chunk arrived would never hear of the
    chunks it missed. An actor numbers its chunks 0, 1, 2, ...: a seq below the highest one
    seen that never came is missing too. Recovered chunks arrive late, so a seq only counts once
    a higher one has been known for ``grace_s`` (``final=True``: at once).
    """

    def __init__(self, initial: set[tuple[str, int]], grace_s: float = 10.0):
        self.grace_s = grace_s
        self._seqs: dict[str, set[int]] = collections.defaultdict(set)
        self._top: dict[str, int] = {}
        self._low: dict[str, int] = collections.defaultdict(int)  # every seq below it is present
        self._marks: dict[str, collections.deque] = collections.defaultdict(collections.deque)
        for actor, seq in initial:
            self.add(actor, seq)

    def __len__(self) -> int:
        return sum(len(seqs) for seqs in self._seqs.values())

    def published(self, actor: str, chunks: int) -> None:
        """An actor's stats say it published ``chunks``: its seqs up to chunks - 1 are due, also
        those after the last one that reached us (a tail no later seq would reveal)."""
        if chunks > 0:
            self._seqs[actor]  # an actor none of whose chunks came is due too
            self._top[actor] = max(chunks - 1, self._top.get(actor, -1))

    def through(self, actor: str, seq: int) -> None:
        """Every seq of ``actor`` up to ``seq`` is accounted for elsewhere (a learner's
        checkpoint resolved them): none of them is missing."""
        if seq >= 0:
            self._seqs[actor]
            self._low[actor] = max(self._low[actor], seq + 1)
            self._top[actor] = max(seq, self._top.get(actor, -1))

    def gaps(self, actor: str, limit: int = MAX_GAPS) -> list[int]:
        """The seqs of ``actor`` below its highest known one that never came (the first ``limit``)."""
        seqs, low = self._seqs.get(actor, set()), self.frontier(actor)
        out = []
        for seq in range(low, self._top.get(actor, -1) + 1):
            if seq not in seqs:
                out.append(seq)
                if len(out) >= limit:
                    break
        return out

    def frontier(self, actor: str) -> int:
        """The lowest seq of ``actor`` not present: every one below it is."""
        seqs, low = self._seqs.get(actor, set()), self._low.get(actor, 0)
        while low in seqs:
            low += 1
        if actor in self._seqs:
            self._low[actor] = low
        return low

    def actors(self) -> list[str]:
        return list(self._seqs)

    def counts(self) -> dict[str, int]:
        """Actor -> distinct chunks recorded (an actor's stop waits for its own to reach its seq)."""
        return {actor: len(seqs) for actor, seqs in self._seqs.items()}

    def add(self, actor: str, seq: int) -> bool:
        """False when (actor, seq) came before (or lies below a ``through``)."""
        seqs = self._seqs[actor]
        if seq in seqs or seq < self._low[actor]:
            return False
        seqs.add(seq)
        self._top[actor] = max(seq, self._top.get(actor, -1))
        return True

    def missing(self, final: bool = False) -> dict[str, int]:
        """Actor -> seqs below its settled highest seq that never came."""
        now = time.monotonic()
        out = {}
        for actor, seqs in self._seqs.items():
            marks = self._marks[actor]
            marks.append((now, self._top[actor]))
            while len(marks) > 1 and marks[1][0] <= now - self.grace_s:
                marks.popleft()  # keep the newest mark that is old enough, and younger ones
            settled = self._top[actor] if final else (marks[0][1] if marks[0][0] <= now - self.grace_s else -1)
            low = self.frontier(actor)
            if settled >= low:
                out[actor] = settled - low + 1 - sum(1 for seq in seqs if low < seq <= settled)
        return out


def published_count(topics: "Topics", received: "Received") -> tuple[str, int, bool] | None:
    """(actor, its ``actor/chunks_published``, whether it is the actor's final stats message)
    from an actor's stats sample on that actor's own key (``SeenChunks.published`` takes the
    first two); None for anything else or a count out of range."""
    try:
        message = decode(received.payload)
    except ProtocolError:
        return None
    if not isinstance(message, Stats) or message.role != "actor" or received.key != topics.stats("actor", message.id):
        return None
    chunks = message.metrics.get("actor/chunks_published")
    if type(chunks) is not int or not 0 <= chunks < 1 << 53:
        return None
    return message.id, chunks, message.metrics.get("actor/final") is True


REFETCH_TIMEOUT_S = 5.0  # one request; an actor answers at once with what its history holds
REFETCH_RANGES = 16      # requests per actor per round (a long run of gaps is one request)


def refetch(bus: "Bus", topics: "Topics", actor: str, seqs: list[int], timeout_s: float = REFETCH_TIMEOUT_S,
            max_requests: int = REFETCH_RANGES) -> tuple[list["Received"], int]:
    """Ask ``actor``'s chunk history for ``seqs``: the chunks that came back, as Received on the
    actor's traj key with their original time stamps, and how many replies were refused (not
    that actor's chunk, or no seq). Stops at the first request nothing answers (out of its
    history, or a hung actor: one wait per round, not one per range)."""
    from zforce.common.bus import Received

    found, bad = [], 0
    for first, last in ranges(seqs)[:max_requests]:
        replies = bus.query(f"{topics.history(actor)}?from={first};to={last}", timeout_s=timeout_s,
                            every_reply=True)
        if not replies:
            break
        for received in replies:
            header = peek(received.payload)
            if header is None or header.actor != actor or header.seq is None:
                bad += 1
            elif first <= header.seq <= last:
                found.append(Received(topics.traj(actor), received.payload, received.publish_time_ns,
                                      received.receive_time_ns, received.attachment_error))
    return found, bad
