"""The chunks a learner lacks, fetched again: from the actors' history, then from the MCAP log.

A learner's trajectory subscription recovers what it missed from Zenoh's publisher history
(``common/bus.py``), but that recovery gives up after a fixed 10 s query timeout, and it only
sees a gap after a publisher's first sample that reached it. A learner restarted after a hang
(``--resume``) re-reads the log up to what the recorder had flushed, then subscribes; chunks
published in between that Zenoh's recovery did not bring were lost without a count (CI saw it:
the SIGSTOP-learner test's ledger lacked chunks of one actor, and the run exited 0).

So the learner keeps the recorder's (actor, seq) bookkeeping (``common/history.py:
SeenChunks``): a seq below the highest one seen (or below an actor's ``actor/chunks_published``)
that never came is missing. Each round (every ``REFILL_EVERY_S``) it asks each live actor's
chunk history for the seqs missing a round ago too (``history.refetch``), and a seq still
missing ``LOG_AFTER_S`` later is looked for in the run's MCAP log (the recorder has it, or it
is gone), at most once per ``LOG_EVERY_S``. At the stop, every seq still missing is looked for
in the log once more, and what is not there is counted: ``lost/learner/traj/<actor>`` in the
learner's stats, which the launcher sums into the run's losses (its exit code says so).

A read of the log during the run starts from a time, so that it costs the log files since the
gaps, not the whole log (a long run's log is many 1 GiB files, and a full read every
``LOG_EVERY_S`` would stall the learner): an actor publishes its chunks in seq order, so the
publish time of a chunk below the actor's first gap bounds every missing one from below, and the
read starts ``LOG_SLACK_S`` before the earliest such bound of the actors it looks for (the
recorder's clock may differ from the actor's). An actor with no such bound yet (nothing of it
came live) makes the read a whole one. The stop's read stays whole: it also looks for the tails
of actors that sent no final stats, which nothing bounds.

Whatever is found goes through the method's own intake (``offer``), like live data: the same
checks, identity and duplicates included.
"""

from __future__ import annotations

import logging
import time
from pathlib import Path
from typing import Callable

import zenoh

from zforce.common.bus import Bus, Received
from zforce.common.history import SeenChunks, published_count, refetch
from zforce.common.protocol import peek
from zforce.common.recording import read_log

log = logging.getLogger(__name__)

REFILL_EVERY_S = 2.0   # a refetch round
LOG_AFTER_S = 6.0      # missing this long (three rounds of asking the actor): look in the log
LOG_EVERY_S = 10.0     # at most one log read per this long (the log can be large)
GRACE_S = 20.0         # a seq counts as lost once a higher one has been known this long
LOG_SLACK_S = 300.0    # a read from the log starts this long before its bound (clocks of two hosts)


class Refill:
    """Gap bookkeeping and refetching for one learner; ``note`` every traj sample that arrives."""

    def __init__(self, bus: Bus, run_dir: Path, offer: Callable[[Received], None],
                 booked: dict[str, set[int]], resolved_before: dict[str, int]):
        self.bus = bus
        self.topics = bus.topics
        self.run_dir = Path(run_dir)
        self.offer = offer
        self.seen = SeenChunks({(a, s) for a, seqs in booked.items() for s in seqs}, grace_s=GRACE_S)
        for actor, seq in resolved_before.items():
            self.seen.through(actor, seq)
        self.stats = bus.subscribe_dropping(self.topics.stats("actor"), capacity=1024)
        self.liveliness = bus.watch_liveliness(self.topics.alive("actor"))
        self.live: set[str] = set()
        self.finished: set[str] = set()   # actors whose final stats came: their count is their whole tail
        self.waiting: dict[str, set[int]] = {}          # per actor, the seqs missing at the last round
        self.missing_since: dict[tuple[str, int], float] = {}
        self.looked_in_log: set[tuple[str, int]] = set()  # not there then: only looked for again at the stop
        self.counts = {"refetched": 0, "from_log": 0, "bad_refetch": 0}
        self._last_round = self._last_log = time.monotonic()
        self._prefix = self.topics.traj("")
        self._reported: dict[str, int] = {}
        self.bound_ns: dict[str, int] = {}  # per actor: a publish time no missing chunk of it precedes

    # -------------------------------------------------------------------------- what came
    def note(self, received: Received) -> None:
        """A traj sample that arrived: its (actor, seq) is no longer missing. Only a chunk on its
        own actor's key counts (a forged one is refused by the intake, not booked here)."""
        header = peek(received.payload)
        if header is not None and header.actor is not None and header.seq is not None \
                and received.key == self._prefix + header.actor:
            if self.seen.add(header.actor, header.seq) and header.seq < self.seen.frontier(header.actor):
                # Below the first gap: every missing seq was published after this one. Its stamp
                # is the sender's; it cannot lie past its arrival here.
                stamp = min(received.publish_time_ns, received.receive_time_ns)
                if stamp > self.bound_ns.get(header.actor, 0):
                    self.bound_ns[header.actor] = stamp

    def _take_in(self) -> None:
        for received in self.stats.drain(1024):  # stats are not ours to validate: the launcher counts them
            if (published := published_count(self.topics, received)) is not None:
                actor, chunks, final = published
                self.seen.published(actor, chunks)
                if final:
                    self.finished.add(actor)
        while (sample := self.liveliness.try_recv()) is not None:
            name = str(sample.key_expr).rsplit("/", 1)[-1]
            if sample.kind == zenoh.SampleKind.PUT:
                self.live.add(name)
            else:
                self.live.discard(name)

    def _give(self, received: Received) -> bool:
        header = peek(received.payload)
        if header is None or header.actor is None or header.seq is None:
            return False
        if not self.seen.add(header.actor, header.seq):
            return False  # it came another way meanwhile
        self.offer(received)
        return True

    # -------------------------------------------------------------------------- asking again
    def round(self, now: float | None = None) -> int:
        """Every ``REFILL_EVERY_S``: refetch from live actors, then (rarely) read the log. How many came."""
        now = time.monotonic() if now is None else now
        if now - self._last_round < REFILL_EVERY_S:
            return 0
        self._last_round = now
        self._take_in()
        got = 0
        overdue: dict[str, set[int]] = {}
        for actor in self.seen.actors():
            gaps = set(self.seen.gaps(actor))
            due, self.waiting[actor] = sorted(gaps & self.waiting.get(actor, set())), gaps
            for seq in gaps:
                since = self.missing_since.setdefault((actor, seq), now)
                if now - since >= LOG_AFTER_S and (actor, seq) not in self.looked_in_log:
                    overdue.setdefault(actor, set()).add(seq)
            if due and actor in self.live:
                log.info("learner: asking %s's history for %d missing chunks (seq %d..%d)", actor, len(due),
                         due[0], due[-1])
                found, bad = refetch(self.bus, self.topics, actor, due)
                self.counts["bad_refetch"] += bad
                n = sum(self._give(received) for received in found)
                self.counts["refetched"] += n
                got += n
        self.missing_since = {key: t for key, t in self.missing_since.items()
                              if key[1] in self.waiting.get(key[0], ())}
        if overdue and now - self._last_log >= LOG_EVERY_S:
            self._last_log = now
            got += self.from_log(overdue, start_ns=self.scan_start(overdue))
        return got

    def scan_start(self, actors) -> int | None:
        """Where a log read for ``actors``' missing chunks may start (log time, ns); None: the start."""
        bounds = [self.bound_ns.get(actor) for actor in actors]
        if not bounds or None in bounds:
            return None
        return max(0, min(bounds) - int(LOG_SLACK_S * 1e9))

    def from_log(self, wanted: dict[str, set[int]], tails: bool = False, start_ns: int | None = None) -> int:
        """Offer every chunk of ``wanted`` (actor -> seqs) the run's MCAP log holds (logged at
        or after ``start_ns``, if given); with ``tails``, also every chunk this learner lacks of
        an actor whose final stats never came (one killed or cut off: the chunks it published
        last reveal themselves to nothing else)."""
        files = sorted(self.run_dir.glob("log-*.mcap"))
        if not files or not (wanted or tails):
            return 0
        self.looked_in_log.update((actor, seq) for actor, seqs in wanted.items() for seq in seqs)
        found = 0
        for message in read_log(files, topics=[self.topics.traj()], start_ns=start_ns):
            header = peek(message.payload)
            if header is None or (header.seq not in wanted.get(header.actor, ())
                                  and not (tails and header.actor not in self.finished)):
                continue
            if self._give(Received(message.key, message.payload, message.publish_time_ns, message.log_time_ns)):
                found += 1
        self.counts["from_log"] += found
        log.info("learner: %d of %d missing chunks found in the log", found, sum(map(len, wanted.values())))
        return found

    def final(self) -> int:
        """At the stop, from the log: what the actors' stats say they published and never came,
        and the tails of actors that ended without final stats (a chunk the recorder got from an
        actor killed right after publishing it, which never reached this learner: CI saw one)."""
        self._take_in()
        wanted = {actor: set(gaps) for actor in self.seen.actors() if (gaps := self.seen.gaps(actor))}
        return self.from_log(wanted, tails=bool(set(self.seen.actors()) - self.finished))

    # -------------------------------------------------------------------------- reporting
    def lost(self, final: bool = False) -> dict[str, int]:
        """``lost/learner/traj/<actor>``: seqs missing past the grace (``final``: all of them)."""
        out = {}
        for actor, n in self.seen.missing(final).items():
            if n:
                out[f"lost/learner/traj/{actor}"] = n
            if n != self._reported.get(actor, 0):
                log.warning("learner: %d chunks of %s never reached the learner (not in its history nor in the log)",
                            n, actor)
                self._reported[actor] = n
        return out

    def metrics(self) -> dict[str, int]:
        return {f"learner/refill/{name}": n for name, n in self.counts.items()}


__all__ = ["Refill"]
