"""The learner's hold, as its actors see it: ``learner/hold/<behaviour>`` in the learner's stats.

The model-based learner holds while it owes more model updates than it may (learner/mbrl.py,
``holds``): then the chunks its actors send would only add to what it owes, and the replay ratio
the config sets would become what the machine's speed makes it. It holds its exploration actors
past ``mbrl.max_updates_owed`` and its MPC actors only past ``mbrl.mpc_hold_factor`` times that,
each named in its stats. So ``explore`` waits before its next step while the newest learner
stats say ``learner/hold/explore = true``, and ``mpc`` before its next plan while they say
``learner/hold/mpc = true``::

    hold = LearnerHold(bus, "mpc", *hold_times(config))   # in Behaviour.attach
    ...
    if hold.waiting():   # in Behaviour.ready(): the actor sleeps and polls its weights instead
        return False

A hold lasts ``ttl_s`` from the stats message that said it: the learner says it again in every
stats message (every ``learner.stats_interval_s``, and at once when it changes), so a learner that
dies, is stopped (SIGSTOP) or whose release is lost does not stop its actors for longer than that.
One wait lasts at most ``max_wait_s``; past it the actor plays on (``<behaviour>/hold_timeouts``) until a
stats message releases it. Every stats message is checked where it arrives (``check_stats``,
as the launcher checks stats: its time-stamp attachment, key, decode, kind, the role and id of
its key; then ``learner/hold/<behaviour>`` present and a bool): a bad one is
counted under ``rejected/hold_<reason>`` and ignored. Without TLS anyone on the bus can put a
well-formed hold there; with it, only the learner's certificate may (deploy/security.py).
"""

from __future__ import annotations

import collections
import logging
import time
from typing import Callable

from zforce.common.protocol import HOLD, ProtocolError, check_stats

log = logging.getLogger(__name__)

TTL_STATS = 3   # a hold lasts this many learner stats intervals from the message that said it


def hold_times(config) -> tuple[float, float]:
    """(ttl_s, max_wait_s) of a run's config: 3 learner stats intervals, actor.max_wait_s."""
    return TTL_STATS * config.learner.stats_interval_s, config.actor.max_wait_s


class LearnerHold:
    def __init__(self, bus, behaviour: str, ttl_s: float, max_wait_s: float,
                 clock: Callable[[], float] = time.monotonic):
        self.subscription = bus.subscribe_dropping(bus.topics.stats("learner"), capacity=16)
        self.key = HOLD + behaviour
        self.ttl_s, self.max_wait_s, self.clock = ttl_s, max_wait_s, clock
        self.until = 0.0            # the newest hold's end (clock)
        self.since: float | None = None   # the current wait's start
        self.overridden = False     # a wait ran past max_wait_s: play on until a release
        self.waits = 0
        self.waited_s = 0.0
        self.timeouts = 0
        self.rejected: collections.Counter[str] = collections.Counter()

    def listen(self) -> None:
        """Take in the learner's stats that came (``waiting`` does too): call it where the actor
        does not ask, so the queue (16 deep, the newest dropped when full) stays fresh."""
        for received in self.subscription.drain():
            try:   # the subscription is stats/learner/**: a good message names role learner
                message = check_stats(received.payload, received.key, received.attachment_error)
                hold = message.metrics.get(self.key)   # the mbrl learner says it in all its stats
                if hold is None:
                    raise ProtocolError("missing", f"no {self.key}")
                if type(hold) is not bool:
                    raise ProtocolError("bad_value", f"{self.key} = {hold!r}")
            except ProtocolError as exc:
                self.rejected[f"hold_{exc.reason}"] += 1
                continue
            if hold:
                self.until = self.clock() + self.ttl_s
            else:
                self.until, self.overridden = 0.0, False

    def waiting(self) -> bool:
        """True while the actor should wait for the learner; call it where the actor would go on."""
        self.listen()
        now = self.clock()
        if now >= self.until or self.overridden:
            self._end(now)
            return False
        if self.since is None:
            self.since = now
            self.waits += 1
        elif now - self.since >= self.max_wait_s:
            self.timeouts += 1
            self.overridden = True
            log.warning("the learner's hold lasted past %.0f s (actor.max_wait_s): playing on until it "
                        "releases", self.max_wait_s)
            self._end(now)
            return False
        return True

    def _end(self, now: float) -> None:
        if self.since is not None:
            self.waited_s += now - self.since
            self.since = None

    def metrics(self, prefix: str) -> dict:
        """``<prefix>/hold_waits`` (waits begun), ``_waited_s`` (their total), ``_timeouts``."""
        waited = self.waited_s + (self.clock() - self.since if self.since is not None else 0.0)
        return {f"{prefix}/hold_waits": self.waits, f"{prefix}/hold_waited_s": round(waited, 3),
                f"{prefix}/hold_timeouts": self.timeouts,
                **{f"rejected/{reason}": n for reason, n in self.rejected.items()}}
