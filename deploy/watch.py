"""What the launcher reads off the bus, validated (:class:`RunView`); the progress line it prints
(:func:`progress_line`); and ``zforce watch`` (:func:`run_watch`), which prints that line from
any machine that may read the run's bus.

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

``zforce watch`` started none of the run's processes, so it counts the incarnations whose
liveliness tokens it sees (``alive/<role>/<id>``): each token that appears is expected, the
newest learner's and recorder's token makes that one current. It is a client that only
subscribes: it declares no publisher, token or queryable, and its subscriptions are rings, so a
slow or stopped watcher can never hold up a sender.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import sys
import time
from collections import Counter
from typing import Callable

import zenoh

from zforce.common.bus import Bus, Received
from zforce.common.config import BusConfig
from zforce.common.process import StopFlag
from zforce.common.protocol import HOLD, ProtocolError, check_episode, check_stats, is_count as _count
from zforce.common.topics import ANY_RUN, Topics, split

log = logging.getLogger(__name__)

MAX_RATE = 1e12
MAX_TEXT = 256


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
    "learner/rejected": _count, "learner/duplicates": _count, "learner/dropped": _count, "learner/done": _flag,
    "learner/final": _flag, "learner/budget": _text,
    "recorder/messages": _count, "recorder/final": _flag,
    # The model-based loop's progress (mpc behaviour, mbrl learner): shown, never acted on.
    "mpc/plan_ms_p50": _finite_or_none, "mpc/segment_return_gap": _finite_or_none,
    "loss/neg_elbo_per_step": _finite_or_none,
    "mbrl/updates_owed": _count, "mbrl/updates_per_chunk": _rate,  # the replay ratio: also the end-of-run line
    HOLD + "explore": _flag, HOLD + "mpc": _flag,      # which behaviours' actors the learner holds
    # PPO's policy lag (in versions) and losses: shown in the progress line, never acted on.
    "lag/mean": _finite_or_none, "lag/max": _finite_or_none,
    "loss/policy": _finite_or_none, "loss/value": _finite_or_none,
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
        try:   # the body must name the key it came on
            message = check_stats(received.payload, received.key, received.attachment_error)
        except ProtocolError as exc:
            return exc.reason
        role, id = message.role, message.id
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


# ---------------------------------------------------------------------------------- the progress line
def progress_line(view: RunView, elapsed: float, live_actors: set[str], expected_actors: int | None = None) -> str:
    """One line of a run's progress: ``zforce launch`` prints it every ``launch.progress_interval_s``,
    ``zforce watch`` every ``--interval``. ``live_actors``: the actor incarnations running now
    (their rates add up; every incarnation's steps count); ``expected_actors``: how many the
    launcher runs (None where nobody knows: a cluster scales them)."""
    actors = view.actors()
    steps = sum(s.get("actor/env_steps", 0) for s in actors.values())
    rate = sum(s.get("rate/env_steps_per_s", 0) for name, s in actors.items() if name in live_actors)
    ls = view.stats_of("learner")
    returns = view.returns
    mean_return = sum(returns) / len(returns) if returns else float("nan")
    count = f"{len(live_actors)}/{expected_actors}" if expected_actors else f"{len(live_actors)}"
    lost = sum(view.lost().values())
    return (f"[{elapsed:7.1f}s] env steps {steps:,} ({rate:,.0f}/s) | learner received "
            f"{ls.get('learner/received_steps', 0):,} | episodes {view.episodes} | return "
            f"{mean_return:.2f} | updates {ls.get('learner/updates', 0)} | weights v{ls.get('learner/version', 0)}"
            + _lag_and_losses(ls)
            + f" | rejected {ls.get('learner/rejected', 0)} duplicates {ls.get('learner/duplicates', 0)}"
            f" dropped {ls.get('learner/dropped', 0)}"
            f" | actors {count} | recorded {view.stats_of('recorder').get('recorder/messages', 0)} | lost {lost:,}"
            + _model_based_progress(view, actors, ls))


def _lag_and_losses(ls: dict) -> str:
    """PPO's policy lag over the last batch (versions behind) and its losses, once it trained."""
    out = ""
    if ls.get("lag/mean") is not None and ls.get("lag/max") is not None:
        out += f" | lag {ls['lag/mean']:.2f} max {ls['lag/max']:.0f}"
    if ls.get("loss/policy") is not None and ls.get("loss/value") is not None:
        out += f" | loss policy {ls['loss/policy']:.4f} value {ls['loss/value']:.4f}"
    return out


def _model_based_progress(view: RunView, actors: dict, ls: dict) -> str:
    """The model-based loop's part of the progress line: returns per behaviour, the model's
    loss (and the model updates the learner owes its chunks, where it owes any, and which
    behaviours' actors it holds for them), plan latency and the planner's predicted-vs-real
    return gap (its honesty)."""
    if len(view.returns_by) < 2 and "loss/neg_elbo_per_step" not in ls:
        return ""
    parts = [" ".join(f"{name} {sum(r) / len(r):.2f}" for name, r in sorted(view.returns_by.items()) if r)]
    if ls.get("loss/neg_elbo_per_step") is not None:
        owed = ls.get("mbrl/updates_owed", 0)  # a count (READ)
        held = [key[len(HOLD):] for key in READ if key.startswith(HOLD) and ls.get(key) is True]   # flags (READ)
        parts.append(f"model -elbo/step {ls['loss/neg_elbo_per_step']:.3f}" + (f" owed {owed:.0f}" if owed else "")
                     + (f" holding {'+'.join(held)}" if held else ""))
    planning = [s for s in actors.values() if s.get("mpc/plan_ms_p50") is not None]
    if planning:
        parts.append(f"plan {max(s['mpc/plan_ms_p50'] for s in planning):.0f} ms")
        gaps = [s["mpc/segment_return_gap"] for s in planning if s.get("mpc/segment_return_gap") is not None]
        if gaps:
            parts.append(f"gap {sum(gaps) / len(gaps):.3f}")
    return " | returns " + " | ".join(p for p in parts if p)


# ---------------------------------------------------------------------------------- zforce watch
class WatchError(Exception):
    """Why ``zforce watch`` cannot show a run (no bus, no run, several runs); one line for the user."""


class Watcher:
    """A run seen from outside: a :class:`RunView` fed from subscriptions only, counting the
    incarnations whose liveliness tokens are (or were) on the bus."""

    def __init__(self, bus: Bus, run: str):
        self.topics = Topics(run)
        self.view = RunView(time.monotonic)
        self.live: set[tuple[str, str]] = set()   # (role, id) whose token is there now
        # Rings: a watcher that falls behind loses its own oldest samples, never slows a sender.
        self.stats_sub = bus.subscribe(self.topics.stats(), capacity=4096, ring=True)
        self.episode_sub = bus.subscribe(self.topics.episodes(), capacity=65536, ring=True)
        self.alive_sub = bus.watch_liveliness(self.topics.alive())

    def poll(self) -> None:
        # Tokens first: a new incarnation's first stats in the same poll then count.
        while (sample := self.alive_sub.try_recv()) is not None:
            self.take_token(str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT)
        for received in self.stats_sub.drain(10_000):
            self.view.take_stats(received)
        for received in self.episode_sub.drain(10_000):
            self.view.take_episode(received)

    def take_token(self, key: str, present: bool) -> None:
        parts = split(key)
        if parts is None or parts[1] != "alive" or len(parts[2]) != 2 or parts[2][0] not in ROLES:
            return  # not a role's token (a router's, a test's): nothing to count
        role, id = parts[2]
        if present:
            self.view.expect(role, id)  # the newest learner/recorder token becomes the current one
            self.live.add((role, id))
        else:
            self.live.discard((role, id))

    def heard(self) -> bool:
        return bool(self.live) or any(s.received for s in self.view.sources.values())

    def line(self, elapsed: float) -> str:
        return progress_line(self.view, elapsed, {id for role, id in self.live if role == "actor"})


def find_run(bus: Bus, deadline: float | None, stop: StopFlag) -> str | None:
    """The one run whose processes hold tokens on this bus; None when stopped or past
    ``deadline`` with none seen; :class:`WatchError` when there are several."""
    while not stop:
        runs = sorted({parts[0] for key in bus.alive(ANY_RUN.alive(), timeout_s=1.0)
                       if (parts := split(key)) is not None and parts[1] == "alive"})
        if len(runs) > 1:
            raise WatchError(f"several runs on this bus ({', '.join(runs)}): choose one with --run")
        if runs:
            return runs[0]
        if deadline is not None and time.monotonic() >= deadline:
            return None
        time.sleep(0.5)
    return None


def run_watch(connect: list[str], run: str | None = None, interval_s: float = 2.0,
              for_s: float | None = None, once: bool = False, tls_dir: str = "") -> int:
    """``zforce watch``: print the run's progress line every ``interval_s`` (``once``: one line
    after ``interval_s`` of listening; ``for_s``: for that long), as a read-only client of
    ``connect``. 0 when it heard the run, 1 when it heard nothing of it or could not connect."""
    # A bus that cannot be joined raises BusOpenError: the CLI says "cannot join ..." and exits 1.
    bus = Bus(BusConfig(mode="client", connect=list(connect), tls_dir=tls_dir,
                        tls_role="recorder" if tls_dir else ""), run or "*")
    stop = StopFlag()
    started = time.monotonic()
    end = started + (interval_s if once else for_s) if once or for_s else None
    try:
        if run is None:
            run = find_run(bus, end, stop)
            if run is None:
                print(f"zforce watch: no run on {', '.join(connect)} (no process of a run holds a "
                      f"liveliness token there)", file=sys.stderr)
                return 1
        watcher = Watcher(bus, run)
        print(f"zforce watch: run {run} on {', '.join(connect)}", flush=True)
        if once:
            end = time.monotonic() + interval_s  # a full interval of listening once the run is found
        last = time.monotonic()
        printed = False
        while not stop and (end is None or time.monotonic() < end):
            time.sleep(min(0.1, interval_s))
            watcher.poll()
            if not once and time.monotonic() - last >= interval_s:
                print(watcher.line(time.monotonic() - started), flush=True)
                last, printed = time.monotonic(), True
        watcher.poll()
        if not watcher.heard():
            print(f"zforce watch: heard nothing of run {run} on {', '.join(connect)}", file=sys.stderr)
            return 1
        if not printed or time.monotonic() - last > min(0.5, interval_s / 2):
            print(watcher.line(time.monotonic() - started), flush=True)  # where the run stands at the end
        return 0
    except WatchError as exc:
        print(f"zforce watch: {exc}", file=sys.stderr)
        return 1
    finally:
        bus.close()
