"""What the launcher reads off the bus, validated: stats per incarnation, episode summaries, losses.

The launcher decides when a run stops and what its exit code says from these messages, and
anyone on the bus can publish them, so nothing here trusts a payload:

- a stats message must decode (``protocol.decode``), carry a good time-stamp attachment, and
  name the role and id of the key it came on (``stats/<role>/<id>``);
- every metric the launcher reads has a declared type and range (:data:`READ`); one bad value
  rejects the whole message, which is counted under ``launcher/rejected_stats/<reason>`` and
  ignored (the previous good one stays);
- only the incarnations the launcher started count: the learner and recorder by their current
  ``--instance`` id, actors by the names the launcher gave them. Anything else is counted as
  ``launcher/ignored_stats`` and ignored (a forged ``learner/done`` on ``stats/learner/0``
  stops nothing);
- ``lost/<what>`` metrics (data gone beyond recovery, ints >= 0) are each incarnation's current
  count: the latest value of each key counts (a recorder's count can fall again when a late
  recovery fills a gap it had counted), and a later message without a key does not drop it.
"""

from __future__ import annotations

import dataclasses
import math
from collections import Counter
from typing import Callable

from zforce.common.bus import Received
from zforce.common.protocol import ProtocolError, Stats, check_episode, decode
from zforce.common.topics import split

MAX_COUNT = 1 << 53      # the largest count a float still holds exactly; above it a value is junk
MAX_RATE = 1e12
MAX_TEXT = 256


def _count(value) -> bool:
    return type(value) is int and 0 <= value <= MAX_COUNT


def _rate(value) -> bool:
    return type(value) in (int, float) and math.isfinite(value) and 0 <= value <= MAX_RATE


def _flag(value) -> bool:
    return type(value) is bool


def _text(value) -> bool:
    return isinstance(value, str) and len(value) <= MAX_TEXT


def _finite_or_none(value) -> bool:
    return value is None or (type(value) in (int, float) and math.isfinite(value) and abs(value) <= MAX_RATE)


# Every metric the launcher reads, and what a good value is. Metrics not listed are kept for
# summary.json as received but never computed with.
READ: dict[str, Callable[[object], bool]] = {
    "actor/env_steps": _count, "actor/episodes": _count, "actor/chunks_published": _count,
    "actor/final": _flag, "rate/env_steps_per_s": _rate,
    "learner/received_steps": _count, "learner/updates": _count, "learner/version": _count,
    "learner/rejected": _count, "learner/dropped": _count, "learner/done": _flag,
    "learner/final": _flag, "learner/budget": _text,
    "recorder/messages": _count, "recorder/final": _flag,
    # The model-based loop's progress (mpc behaviour, mbrl learner): shown, never acted on.
    "mpc/plan_ms_p50": _finite_or_none, "mpc/segment_return_gap": _finite_or_none,
    "loss/neg_elbo_per_step": _finite_or_none,
}
LOST = "lost/"
RECORDED = "recorder/chunks/"   # recorder/chunks/<actor>: distinct chunks of that actor in the log
ROLES = ("actor", "learner", "recorder")


@dataclasses.dataclass
class Source:
    """The latest good stats of one incarnation, and the latest value of each ``lost/*`` key it reported."""

    role: str
    id: str
    metrics: dict = dataclasses.field(default_factory=dict)
    lost: dict = dataclasses.field(default_factory=dict)
    received: int = 0
    last_monotonic: float | None = None


class RunView:
    """Validated state of a run as the launcher sees it. The launcher names the incarnations it
    started (:meth:`expect`) and feeds every received sample to :meth:`take_stats` or
    :meth:`take_episode`."""

    def __init__(self, clock: Callable[[], float]):
        self.clock = clock
        self.sources: dict[tuple[str, str], Source] = {}   # (role, id) of incarnations we started
        self.current: dict[str, str] = {}                  # "learner"/"recorder" -> its current id
        self.rejected: Counter = Counter()                 # stats, by reason
        self.rejected_episodes: Counter = Counter()
        self.ignored = 0
        self.returns: list[float] = []
        self.returns_by: dict[str, list[float]] = {}    # the same, per behaviour (mpc, explore, ...)
        self.episodes = 0

    # ------------------------------------------------------------------ who counts
    def expect(self, role: str, id: str) -> Source:
        """Start counting stats from ``stats/<role>/<id>``; for the learner and recorder this
        incarnation replaces the previous one."""
        source = self.sources.setdefault((role, id), Source(role, id))
        if role != "actor":
            self.current[role] = id
        return source

    def stats_of(self, role: str, id: str | None = None) -> dict:
        """The latest good metrics of an incarnation (the current one for learner/recorder)."""
        id = self.current.get(role) if id is None else id
        source = self.sources.get((role, id)) if id is not None else None
        return source.metrics if source else {}

    def actors(self) -> dict[str, dict]:
        return {id: s.metrics for (role, id), s in self.sources.items() if role == "actor"}

    # ------------------------------------------------------------------ intake
    def take_stats(self, received: Received) -> None:
        reason = self._stats_error(received)
        if reason:
            self.rejected[reason] += 1

    def _stats_error(self, received: Received) -> str:
        if received.attachment_error:
            return received.attachment_error
        parts = split(received.key)
        if parts is None or parts[1] != "stats" or len(parts[2]) != 2:
            return "bad_key"
        role, id = parts[2]
        try:
            message = decode(received.payload)
        except ProtocolError as exc:
            return exc.reason
        if not isinstance(message, Stats):
            return "wrong_kind"
        if message.role != role or message.id != id:
            return "wrong_identity"   # the body must name the key it came on
        source = self.sources.get((role, id))
        if source is None or (role != "actor" and self.current.get(role) != id):
            self.ignored += 1         # not an incarnation this launcher started (or not its current one)
            return ""
        for key, value in message.metrics.items():
            if key in READ and not READ[key](value):
                return "bad_value"
            if (key.startswith(LOST) or key.startswith(RECORDED)) and not _count(value):
                return "bad_value"
        for key, value in message.metrics.items():
            if key.startswith(LOST):
                source.lost[key] = value
        source.metrics = message.metrics
        source.received += 1
        source.last_monotonic = self.clock()
        return ""

    def take_episode(self, received: Received) -> None:
        reason = self._episode_error(received)
        if reason:
            self.rejected_episodes[reason] += 1

    def _episode_error(self, received: Received) -> str:
        try:  # the learner's checks: attachment, decoding, kind, the sender its key names
            message = check_episode(received.payload, received.key, received.attachment_error)
        except ProtocolError as exc:
            return exc.reason
        self.returns = (self.returns + [message.episode_return])[-100:]
        if message.behaviour in self.returns_by or len(self.returns_by) < 16:
            by = self.returns_by.setdefault(message.behaviour, [])
            by.append(message.episode_return)
            del by[:-100]
        self.episodes += 1
        return ""

    # ------------------------------------------------------------------ what the run cost
    def lost(self) -> dict[str, int]:
        """``lost/*`` summed over the current learner and recorder incarnations and every actor
        incarnation this launcher started."""
        total: Counter = Counter()
        for (role, id), source in self.sources.items():
            if role == "actor" or self.current.get(role) == id:
                total.update(source.lost)
        for key, count in self.unrecorded().items():  # what the recorder could not know it lacks
            total[key] = max(total[key], count)
        return dict(sorted(total.items()))

    def unrecorded(self) -> dict[str, int]:
        """Chunks an actor incarnation says it published that the recorder's final word does not
        have (``lost/recorder/traj/<actor>``). A recorder only sees a gap below a seq it has; the
        tail of an actor whose last chunks and stats it never got is visible only here. Checked
        only against a recorder's final stats (mid-run counts lag behind)."""
        recorder = self.stats_of("recorder")
        if not recorder.get("recorder/final"):
            return {}
        out = {}
        for actor, metrics in self.actors().items():
            published = metrics.get("actor/chunks_published", 0)
            recorded = recorder.get(RECORDED + actor, 0)
            if published > recorded:
                out[f"lost/recorder/traj/{actor}"] = published - recorded
        return out

    def counters(self) -> dict[str, int]:
        out = {"launcher/rejected_stats": sum(self.rejected.values()),
               "launcher/ignored_stats": self.ignored,
               "launcher/rejected_episodes": sum(self.rejected_episodes.values())}
        out.update({f"launcher/rejected_stats/{k}": v for k, v in sorted(self.rejected.items())})
        out.update({f"launcher/rejected_episodes/{k}": v for k, v in sorted(self.rejected_episodes.items())})
        return out
