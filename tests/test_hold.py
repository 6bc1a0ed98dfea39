"""The learner's hold as actors see it (actors/hold.py): ``learner/hold/mpc`` in the learner's
stats makes the ``mpc`` behaviour wait before its next plan, ``learner/hold/explore`` makes
``explore`` wait before its next step; each reads its own; a hold ends with a release, after its
time to live (a learner that vanished), or after the longest wait; every bad stats message is
counted and ignored."""

from __future__ import annotations

import numpy as np
import pytest

from zforce.actors.behaviours.explore import ExploreBehaviour
from zforce.actors.behaviours.policy import PolicyBehaviour
from zforce.actors.hold import LearnerHold, hold_times
from zforce.common.bus import Received
from zforce.common.config import EnvConfig, resolve
from zforce.common.envs import EnvPool
from zforce.common.policy import GaussianPolicy
from zforce.common.protocol import EpisodeSummary, Stats, encode
from zforce.common.topics import Topics
from tests.test_mpc_behaviour import build, config

TOPICS = Topics("t")
TTL, MAX_WAIT = 1.5, 10.0


class Clock:
    def __init__(self):
        self.now = 100.0

    def __call__(self) -> float:
        return self.now


class FakeSubscription:
    def __init__(self):
        self.items: list[Received] = []

    def drain(self, limit=None):
        items, self.items = self.items, []
        return items


class FakeBus:
    """subscribe_dropping on the learner's stats (the hold), subscribe on starts (explore)."""

    topics = TOPICS

    def __init__(self):
        self.stats, self.starts = FakeSubscription(), FakeSubscription()

    def subscribe_dropping(self, key, capacity):
        assert key == TOPICS.stats("learner")
        return self.stats

    def subscribe(self, key, capacity, ring=False, recover=False):
        assert key == TOPICS.starts()
        return self.starts

    def say(self, hold, id: str = "0", role: str = "learner", key: str | None = None,
            attachment_error: str = "", payload: bytes | None = None, **others) -> None:
        """A learner's stats saying ``hold`` for both behaviours, or ``others`` for the one named."""
        if payload is None:
            holds = {f"learner/hold/{b}": others.get(b, hold) for b in ("mpc", "explore")}
            payload = encode(Stats(role=role, id=id, metrics={**holds, "learner/updates": 3}))
        self.stats.items.append(Received(key or TOPICS.stats("learner", id), payload, 1, 1, attachment_error))


def make_hold(behaviour: str = "mpc") -> tuple[LearnerHold, FakeBus, Clock]:
    bus, clock = FakeBus(), Clock()
    return LearnerHold(bus, behaviour, TTL, MAX_WAIT, clock=clock), bus, clock


def test_a_hold_lasts_until_the_learner_releases_it_and_the_wait_is_counted():
    hold, bus, clock = make_hold()
    assert not hold.waiting()                   # no word from the learner: play on
    bus.say(False)
    assert not hold.waiting()
    bus.say(True)
    assert hold.waiting()
    for _ in range(3):                          # said again in every stats message: still held
        clock.now += 1.0
        bus.say(True)
        assert hold.waiting()
    clock.now += 0.5
    bus.say(False)
    assert not hold.waiting()
    m = hold.metrics("mpc")
    assert m["mpc/hold_waits"] == 1 and m["mpc/hold_waited_s"] == pytest.approx(3.5) and m["mpc/hold_timeouts"] == 0
    bus.say(True)
    assert hold.waiting() and hold.metrics("mpc")["mpc/hold_waits"] == 2


@pytest.mark.parametrize("behaviour, other", [("mpc", "explore"), ("explore", "mpc")])
def test_each_behaviour_waits_on_its_own_hold_alone(behaviour, other):
    """The learner holds exploration first and the planners only past a higher level: an actor
    reads the key of its own behaviour, whatever the other says."""
    hold, bus, clock = make_hold(behaviour)
    bus.say(False, **{other: True})
    assert not hold.waiting()
    bus.say(True, **{other: False})
    assert hold.waiting()
    bus.say(False, **{other: True})
    assert not hold.waiting() and hold.metrics("x")["x/hold_waits"] == 1


def test_a_hold_no_stats_message_renews_ends_after_its_time_to_live():
    """A learner that dies, is SIGSTOPped, or whose release was lost holds nobody for long."""
    hold, bus, clock = make_hold()
    bus.say(True)
    assert hold.waiting()
    clock.now += TTL - 0.01
    assert hold.waiting()
    clock.now += 0.02
    assert not hold.waiting()
    assert hold.metrics("x")["x/hold_waited_s"] == pytest.approx(TTL + 0.01)
    assert hold_times(resolve({}, ["learner.stats_interval_s=0.5", "actor.max_wait_s=7"])) == (1.5, 7.0)


def test_a_wait_past_the_longest_plays_on_until_a_release():
    hold, bus, clock = make_hold()
    bus.say(True)
    assert hold.waiting()
    while clock.now < 100.0 + MAX_WAIT - 1.0:
        clock.now += 1.0
        bus.say(True)
        assert hold.waiting()
    clock.now += 1.0
    bus.say(True)
    assert not hold.waiting()                   # the longest wait: play on, counted
    clock.now += 1.0
    bus.say(True)
    assert not hold.waiting()                   # still on, though the learner still holds
    assert hold.metrics("x")["x/hold_timeouts"] == 1
    bus.say(False)
    bus.say(True)                               # after a release a hold holds again
    assert hold.waiting()


@pytest.mark.parametrize("bad, reason", [
    ({"attachment_error": "bad_attachment"}, "hold_bad_attachment"),
    ({"payload": b"\x00junk"}, None),
    ({"payload": encode(EpisodeSummary(actor="a0.0", env_index=0, episode=0, episode_return=1.0, length=1,
                                       behaviour="mpc", policy_version=0, env_id="Reacher-v5"))}, "hold_wrong_kind"),
    ({"role": "actor"}, "hold_wrong_identity"),                  # an actor's stats on the learner's key
    ({"key": TOPICS.stats("learner", "7")}, "hold_wrong_identity"),   # says it is learner 0, came as 7
    ({"hold": 1}, "hold_bad_value"),
    ({"hold": None}, "hold_missing"),
    ({"payload": encode(Stats(role="learner", id="0", metrics={"learner/updates": 3}))}, "hold_missing"),
    ({"hold": "yes"}, "hold_bad_value"),
])
def test_bad_stats_messages_are_counted_and_change_nothing(bad, reason):
    hold, bus, clock = make_hold()
    bus.say(True)
    assert hold.waiting()
    bus.say(**{"hold": False, **bad})
    assert hold.waiting()                       # the release was a bad message: still held
    rejected = {k: v for k, v in hold.metrics("x").items() if k.startswith("rejected/")}
    assert sum(rejected.values()) == 1 and (reason is None or rejected == {f"rejected/{reason}": 1}), rejected
    unheld, bus, clock = make_hold()
    bus.say(**{"hold": True, **bad})
    assert not unheld.waiting()                 # nor can a bad message begin a hold


def test_mpc_waits_for_the_learner_only_where_a_plan_is_due():
    cfg = config()
    behaviour, pool = build(cfg)
    k = cfg.planner.execute
    behaviour.hold, bus, clock = make_hold()
    assert behaviour.ready()
    actions, _ = behaviour.act(pool.obs)        # the first plan
    bus.say(True)                               # the learner holds mid-segment
    for step in range(k):
        if step:
            assert behaviour.ready()            # the plan made is executed to its end
            assert bus.stats.items == []        # while the learner's stats are taken in
            actions, _ = behaviour.act(pool.obs)
            bus.say(True)
        next_obs, rewards, term, trunc, _ = pool.step(actions)
        behaviour.observe(next_obs, term | trunc, rewards)
    plans = len(behaviour.planner.calls)
    assert plans == 1 and not behaviour.ready() and not behaviour.ready()   # a plan is due: wait
    bus.say(False)
    assert behaviour.ready()
    behaviour.act(pool.obs)
    assert len(behaviour.planner.calls) == plans + 1
    assert behaviour.metrics()["mpc/hold_waits"] == 1


def test_explore_waits_for_the_learner_at_any_step():
    pool = EnvPool(EnvConfig(id="Reacher-v5", num_envs=2), 0, record_state=True)
    policy = GaussianPolicy(pool.spec.state_shape[0], pool.spec.act_shape[0], [16])
    behaviour = ExploreBehaviour(PolicyBehaviour("ppo", policy, 0, False, "policy"), 5, seed=0, hold=(TTL, MAX_WAIT))
    bus = FakeBus()
    behaviour.attach(pool, bus)
    clock = Clock()
    behaviour.hold.clock = clock
    assert behaviour.ready()
    behaviour.observe(pool.obs, np.zeros(2, bool), np.zeros(2))
    bus.say(True)
    assert not behaviour.ready()
    clock.now += TTL                            # no renewal: the hold ends by itself
    assert behaviour.ready()
    metrics = behaviour.metrics()
    assert metrics["explore/hold_waits"] == 1 and metrics["explore/hold_waited_s"] == pytest.approx(TTL)
    without = ExploreBehaviour(PolicyBehaviour("ppo", policy, 0, False, "policy"), 5, seed=0)
    without.attach(pool, FakeBus())
    assert without.hold is None and without.ready()
