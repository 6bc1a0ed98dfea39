"""Intake: validate incoming chunks, track every (actor, seq), keep a bounded queue.

Every chunk that reaches the learner ends in exactly one ledger entry:
  ``consumed``  used in an update
  ``stale``     dropped because its policy was more than ``max_policy_lag`` updates behind
  ``overflow``  dropped because the queue was full (oldest first)
  ``pending``   still queued when the learner stopped
and every payload that fails decoding or validation is counted under ``rejected`` by reason,
among them ``impersonation`` (a chunk whose ``actor`` is not the one its key names, checked
before the duplicate check so that a forged chunk cannot make the real one a duplicate) and the
bus's attachment errors (``missing_attachment``, ``bad_attachment``, ``bad_publish_time``).
A ``duplicate`` (a seq already booked: after a restart the refill from the log and the actors'
history both bring some chunks twice) is refused the same way, but the stats count it apart
(``learner/duplicates``) from ``learner/rejected``, which is what was bad.
The ledger also keeps the outcomes booked since the journal last took them
(``take_fresh``, ``learner/journal.py``), so that they outlive the process, and each checkpoint
records which seqs it booked (``Booked``), so that a resumed learner takes again exactly the rest.
"""

from __future__ import annotations

import bisect
import collections
import logging

import numpy as np

from zforce.common.envs import EnvSpec
from zforce.common.protocol import (MAX_TRAJ_BYTES, ProtocolError, TrajectoryChunk, check_chunk_against_space,
                                    decode_from_actor)

log = logging.getLogger(__name__)


def rejected_totals(rejected: collections.Counter) -> dict[str, int]:
    """``learner/rejected``: payloads refused as bad; ``learner/duplicates``: copies of a chunk
    already booked (refused too, but expected after a restart, so an operator reads them apart)."""
    duplicates = rejected.get("duplicate", 0)
    return {"learner/rejected": sum(rejected.values()) - duplicates, "learner/duplicates": duplicates}


class Ledger:
    """Per actor: which sequence numbers ended where."""

    OUTCOMES = ("consumed", "stale", "overflow", "pending")

    def __init__(self):
        self.actors: dict[str, dict[str, list[int]]] = {}
        self.seen: dict[str, set[int]] = {}
        self._fresh: list[tuple[str, int, str]] = []

    def mark(self, chunk: TrajectoryChunk, outcome: str) -> None:
        self.actors.setdefault(chunk.actor, {o: [] for o in self.OUTCOMES})[outcome].append(chunk.seq)
        self._fresh.append((chunk.actor, chunk.seq, outcome))

    def take_fresh(self) -> list[tuple[str, int, str]]:
        """The (actor, seq, outcome) booked since the last call: what the journal writes next."""
        fresh, self._fresh = self._fresh, []
        return fresh

    def booked(self) -> dict[str, list[int]]:
        """Per actor, every seq booked here (under any outcome); a chunk still queued is not."""
        return {actor: [seq for seqs in outcomes.values() for seq in seqs] for actor, outcomes in self.actors.items()}

    def seen_before(self, booked: Booked) -> None:
        """Mark seen what an earlier incarnation booked above its through-seq, so that a copy is
        a duplicate and the refill (which starts from ``seen``) does not ask for it again."""
        for actor, spans in booked.above().items():
            self.seen.setdefault(actor, set()).update(seq for first, last in spans for seq in range(first, last + 1))

    def to_json(self) -> dict:
        return {actor: {k: sorted(v) for k, v in outcomes.items()} for actor, outcomes in self.actors.items()}


class Booked:
    """Per actor, the seqs a run's learners have booked, as sorted spans [first, last]: what a
    checkpoint records, and what the learner resumed from it takes as booked before it.

    A checkpoint says it in two fields: ``last_seq``, per actor the seq through which every seq
    is booked (the refill's gap bookkeeping starts above it), and ``booked_above``, the spans
    booked above that, past a gap still open when it was written (a chunk not arrived, or not
    refetched, yet). The highest seq alone passed a gap's chunks off as booked: the resumed
    learner then neither took them from the log nor missed them. Spans keep a gap that never
    closes (a chunk lost for good) from costing the checkpoint a seq per chunk after it."""

    def __init__(self, spans: dict[str, list[list[int]]] | None = None):
        self.spans: dict[str, list[list[int]]] = {}
        for actor, actor_spans in (spans or {}).items():
            merged: list[list[int]] = []
            for first, last in sorted(actor_spans):
                if merged and first <= merged[-1][1] + 1:
                    merged[-1][1] = max(merged[-1][1], last)
                else:
                    merged.append([first, last])
            if merged:
                self.spans[actor] = merged

    @classmethod
    def from_checkpoint(cls, meta: dict) -> Booked:
        """The ``last_seq`` and ``booked_above`` a checkpoint's metadata holds (an older
        checkpoint has no ``booked_above``: its ``last_seq`` is taken as it was written)."""
        spans = {actor: [[0, seq]] for actor, seq in meta.get("last_seq", {}).items() if seq >= 0}
        for actor, above in meta.get("booked_above", {}).items():
            spans.setdefault(actor, []).extend(above)
        return cls(spans)

    def union(self, booked: dict[str, list[int]]) -> Booked:
        """These spans and the seqs ``booked`` per actor (a ledger's ``booked()``)."""
        spans = {actor: [list(span) for span in actor_spans] for actor, actor_spans in self.spans.items()}
        for actor, seqs in booked.items():
            # Runs of consecutive seqs in numpy: a long run's ledger holds 10^5 seqs per actor,
            # and every checkpoint takes the union.
            seqs = np.unique(np.asarray(seqs, dtype=np.int64))
            if len(seqs):
                cuts = np.flatnonzero(np.diff(seqs) != 1)
                firsts, lasts = np.append(seqs[0], seqs[cuts + 1]), np.append(seqs[cuts], seqs[-1])
                spans.setdefault(actor, []).extend([int(a), int(b)] for a, b in zip(firsts, lasts))
        return Booked(spans)

    def __contains__(self, item: tuple[str, int]) -> bool:
        actor, seq = item
        spans = self.spans.get(actor, [])
        i = bisect.bisect_right(spans, seq, key=lambda span: span[0]) - 1
        return i >= 0 and seq <= spans[i][1]

    def through(self) -> dict[str, int]:
        """Per actor with seq 0 booked, the seq through which every one is."""
        return {actor: spans[0][1] for actor, spans in self.spans.items() if spans[0][0] == 0}

    def above(self) -> dict[str, list[list[int]]]:
        """Per actor, the spans booked above its through-seq (past its first gap)."""
        above = {actor: spans[1:] if spans[0][0] == 0 else spans for actor, spans in self.spans.items()}
        return {actor: spans for actor, spans in above.items() if spans}

    def checkpoint(self) -> dict:
        return {"last_seq": self.through(), "booked_above": self.above()}


class VersionMap:
    """The PPO update each policy version stands for, so that staleness counts updates.

    Versions rise by one per update and never repeat, across restarts too: a resumed learner
    publishes its checkpoint's weights as the version after the highest any learner of the run
    published (learner/learner.py), so the versions a killed learner published after its last
    checkpoint are skipped. ``segments`` lists, per learner incarnation, the versions it
    published: [first, last (None while it publishes), the update count at first]. A skipped
    version stands for the update the next segment starts from: its weights were trained on from
    the same checkpoint, by updates that were lost with the killed learner."""

    def __init__(self, segments: list | None = None):
        self.segments = [list(segment) for segment in segments] if segments else [[0, None, 0]]

    def update_of(self, version: int) -> int:
        for first, last, update in self.segments:
            if version < first:
                return update
            if last is None or version <= last:
                return update + version - first
        return self.segments[-1][2]  # unreachable while the last segment is open

    def skipped(self, version: int) -> bool:
        """A version published by a learner that died before checkpointing past it."""
        return any(a[1] is not None and a[1] < version < b[0] for a, b in zip(self.segments, self.segments[1:]))

    def resume(self, checkpoint_version: int, next_version: int) -> None:
        """Close the open segment at the checkpoint's version; open one at ``next_version``."""
        first, _, update = self.segments[-1]
        self.segments[-1][1] = checkpoint_version
        self.segments.append([next_version, None, update + checkpoint_version - first])


class Intake:
    def __init__(self, spec: EnvSpec, max_policy_lag: int, capacity_steps: int, need_logp: bool = True):
        self.spec = spec
        self.versions = VersionMap()
        self.max_policy_lag = max_policy_lag
        self.capacity_steps = capacity_steps
        self.need_logp = need_logp
        self.queue: collections.deque[TrajectoryChunk] = collections.deque()
        self.queued_steps = 0
        self.ledger = Ledger()
        self.rejected: collections.Counter[str] = collections.Counter()
        self.received_steps = 0
        self.received_chunks = 0
        self.counts = collections.Counter()
        self._stale_checked_version = -1
        # What earlier incarnations of this run's learner booked (a restored checkpoint's):
        # a copy of one of those chunks is a duplicate too (resume_after).
        self.before = Booked()

    def offer(self, payload: bytes, current_version: int, key: str | None = None,
              attachment_error: str = "") -> TrajectoryChunk | None:
        """Decode, validate and queue one payload; never raises for bad input. ``key`` is the
        key it arrived on (live or in the log): its chunk must be the actor's the key names;
        ``attachment_error`` is the bus's verdict on its time-stamp attachment."""
        message = self.validate(payload, key, attachment_error)
        if message is None:
            return None
        if self.versions.skipped(message.policy_version):
            # Made by weights a killed learner published after its last checkpoint: the PPO
            # ratio is taken against the chunk's own log-probs, so the data is still usable.
            self.counts["skipped_version_chunks"] += 1
        elif message.policy_version > current_version:
            self.counts["future_version_chunks"] += 1  # no learner of this run made it yet
        self.queued_steps += message.steps
        if self.behind(current_version, message.policy_version) > self.max_policy_lag:
            self._drop(message, "stale")  # stale on arrival: drop_stale only rescans per version
            return message
        self.queue.append(message)
        while self.queued_steps > self.capacity_steps:
            self._drop(self.queue.popleft(), "overflow")
        return message

    def check(self, payload: bytes, key: str | None = None, attachment_error: str = "") -> TrajectoryChunk:
        """Every check a chunk passes (sender, decoding, shapes, env, logp where needed, not
        seen before), counting and marking nothing; ProtocolError with the reason otherwise."""
        message = decode_from_actor(payload, key, attachment_error, TrajectoryChunk, "traj", MAX_TRAJ_BYTES)
        check_chunk_against_space(message, self.spec.obs_shape, self.spec.act_shape, self.spec.act_n,
                                  self.spec.sim_sizes)
        if message.env_id != self.spec.env_id:
            raise ProtocolError("wrong_env", f"{message.env_id} != {self.spec.env_id}")
        if self.need_logp and message.logp is None:
            # PPO's ratio needs the behaviour's log-probabilities (a random actor's
            # chunks have none): refused and counted, not queued.
            raise ProtocolError("missing_logp", f"{message.behaviour} chunk without logp; PPO needs it")
        if message.seq in self.ledger.seen.get(message.actor, ()) or (message.actor, message.seq) in self.before:
            raise ProtocolError("duplicate", f"{message.actor} seq {message.seq}")
        return message

    def resume_after(self, booked: Booked) -> None:
        """Take as booked what a restored checkpoint booked: a later copy of any of those chunks
        is refused as a duplicate. A resumed learner joins late, so the actors' publisher
        history replays their recent chunks to it, and those at or below the checkpoint's
        ``last_seq`` are in no ``seen`` set (the log's copies are skipped, not read, and the
        log may lack one). The spans above ``last_seq`` are marked seen as well, for the gap
        bookkeeping that starts from ``seen`` (learner/refill.py)."""
        self.before = booked
        self.ledger.seen_before(booked)

    def validate(self, payload: bytes, key: str | None = None, attachment_error: str = "") -> TrajectoryChunk | None:
        """The checks of :meth:`offer` without its queue (for a method that keeps its own, as
        mbrl's replay buffer): a valid chunk is marked seen and counted as received; a bad
        payload is counted under ``rejected`` by reason and gives None."""
        try:
            message = self.check(payload, key, attachment_error)
        except ProtocolError as exc:
            self.rejected[exc.reason] += 1
            if sum(self.rejected.values()) <= 20 or self.rejected[exc.reason] == 1:
                log.warning("rejected trajectory payload: %s", exc)
            return None
        self.ledger.seen.setdefault(message.actor, set()).add(message.seq)
        self.received_steps += message.steps
        self.received_chunks += 1
        return message

    def _drop(self, chunk: TrajectoryChunk, outcome: str) -> None:
        self.queued_steps -= chunk.steps
        self.ledger.mark(chunk, outcome)
        self.counts[f"dropped_{outcome}"] += 1
        self.counts[f"dropped_{outcome}_steps"] += chunk.steps

    def behind(self, current_version: int, policy_version: int) -> int:
        """How many updates a chunk's policy is behind the current one (negative: ahead)."""
        return self.versions.update_of(current_version) - self.versions.update_of(policy_version)

    def drop_stale(self, current_version: int) -> None:
        # Nothing can turn stale until the version moves: scan once per version, not per loop.
        if current_version == self._stale_checked_version:
            return
        self._stale_checked_version = current_version
        fresh = collections.deque()
        for chunk in self.queue:
            if self.behind(current_version, chunk.policy_version) > self.max_policy_lag:
                self._drop(chunk, "stale")
            else:
                fresh.append(chunk)
        self.queue = fresh

    def ready_steps(self) -> int:
        return self.queued_steps

    def take(self, steps: int) -> list[TrajectoryChunk]:
        """Pop chunks (oldest first) until at least ``steps`` env steps are taken."""
        out, total = [], 0
        while self.queue and total < steps:
            chunk = self.queue.popleft()
            self.queued_steps -= chunk.steps
            total += chunk.steps
            out.append(chunk)
        return out

    def consumed(self, chunks: list[TrajectoryChunk]) -> None:
        for chunk in chunks:
            self.ledger.mark(chunk, "consumed")
        self.counts["consumed_chunks"] += len(chunks)
        self.counts["consumed_steps"] += sum(c.steps for c in chunks)

    def metrics(self, budget_steps: int) -> dict:
        """The intake's part of a learner's stats: what arrived, what was refused and why,
        the counters, and the budget it is measured against."""
        return {
            "learner/received_steps": self.received_steps,
            "learner/received_chunks": self.received_chunks,
            **rejected_totals(self.rejected),
            "learner/budget": f"{budget_steps:,} env steps received",
            **{f"rejected/{k}": v for k, v in self.rejected.items()},
            **{f"count/{k}": v for k, v in self.counts.items()},
        }

    def close(self) -> None:
        for chunk in self.queue:
            self.ledger.mark(chunk, "pending")
        self.counts["pending_chunks"] += len(self.queue)
        self.queue.clear()
        self.queued_steps = 0
