"""The learner fills the gaps in what reached it (learner/refill.py): from the actor's own chunk
history, then from the run's MCAP log; what neither holds is counted as lost, never silent."""

from __future__ import annotations

import os
import signal
import time

import pytest

from zforce.common.bus import Bus, Received
from zforce.common.config import BusConfig, RunConfig, from_dict
from zforce.common.history import ChunkHistory, SeenChunks
from zforce.common.protocol import Stats, decode, encode
from zforce.common.recording import RunLog
from zforce.learner.learner import PPOMethod
from zforce.learner.refill import LOG_SLACK_S, Refill
from zforce.learner.shell import open_method
from tests.helpers import free_port, kill_group, ledger, start_zforce, wait_for
from tests.test_learner import make_chunk
from tests.test_ledger import reacher_chunk

pytestmark = pytest.mark.timeout(180)

ACTOR = "a7.0"


def test_seen_chunks_through_and_a_bounded_gap_list():
    seen = SeenChunks(set())
    seen.through("a", 9)  # a checkpoint resolved 0..9
    assert seen.gaps("a") == [] and not seen.add("a", 4) and seen.add("a", 12)
    assert seen.gaps("a") == [10, 11] and seen.missing(final=True) == {"a": 2}
    seen.published("b", 1 << 50)  # a forged count cannot make a gap list without end
    assert len(seen.gaps("b", limit=1000)) == 1000


def test_a_log_read_during_the_run_starts_at_the_bound_of_the_actors_first_gap(tmp_path):
    """An actor publishes in seq order, so the stamp of the newest chunk below its first gap
    bounds every missing one: a run-time read of the log starts LOG_SLACK_S before it (a long
    run's earlier files stay unopened). A stamp past its arrival is cut to the arrival; an actor
    with no such chunk (nothing of it came live) makes the read a whole one."""
    s, slack = 10**9, int(LOG_SLACK_S * 1e9)
    bus = Bus(BusConfig(listen=[f"tcp/127.0.0.1:{free_port()}"]), "debug")
    try:
        offered: list[tuple[int, int]] = []
        refill = Refill(bus, tmp_path, offer=lambda received: offered.append(
            (decode(received.payload).seq, decode(received.payload).episode)),
                        booked={ACTOR: {0}}, resolved_before={})
        key = bus.topics.traj(ACTOR)

        def note(seq, publish_ns, receive_ns):
            refill.note(Received(key, encode(make_chunk(seq, actor=ACTOR)), publish_ns, receive_ns))

        note(1, 5_000 * s, 5_001 * s)    # 0, 1: below the first gap (2)
        note(3, 7_000 * s, 7_001 * s)    # above it: bounds nothing
        assert refill.bound_ns == {ACTOR: 5_000 * s} and refill.seen.gaps(ACTOR) == [2]
        note(5, 8_000 * s, 8_001 * s)
        note(2, 9_999 * s, 6_000 * s)    # fills the first gap (now 4); a stamp past its arrival
        assert refill.bound_ns == {ACTOR: 6_000 * s}
        note(2, 10**19, 10**19)          # a copy of a seq it has: changes nothing
        assert refill.scan_start([ACTOR]) == 6_000 * s - slack
        assert refill.scan_start([ACTOR, "a9.0"]) is None  # a9.0: no bound, read it all

        # One file per message, as a long run rotates: seq 4 in a file before the read's start
        # (episode 1: a whole read would offer it first) and in one after it (episode 2).
        log = RunLog(tmp_path, max_file_bytes=1)
        for episode, t in ((1, 1_000 * s), (2, 5_900 * s)):
            log.write(key, encode(make_chunk(4, actor=ACTOR, episode=episode)), log_time_ns=t, publish_time_ns=t)
        log.close()
        assert len(log.paths) == 2
        assert refill.from_log({ACTOR: {4}}, start_ns=refill.scan_start([ACTOR])) == 1 and offered == [(4, 2)]
        assert refill.seen.gaps(ACTOR) == []
    finally:
        bus.close()


def test_learner_refetches_from_the_actors_history_then_the_log_and_counts_the_rest(tmp_path):
    """Live: seqs 0, 1, 4, 6, 8; the actor's history: 2, 3; the log: 5, and 10 (a tail that only
    the log holds: the actor sent no final stats, as one killed after publishing it); nowhere: 7,
    and 9 (a tail only the actor's stats reveal). The learner books 0-6, 8 and 10 and reports 2 lost."""
    run_dir, log_path = tmp_path / "run", tmp_path / "learner.log"
    config = from_dict(RunConfig, {"name": "debug", "env": {"id": "Reacher-v5"}})
    scratch = open_method(PPOMethod, config, tmp_path / "scratch")
    chunks = {seq: encode(reacher_chunk(scratch, seq, actor=ACTOR)) for seq in range(11)}
    key = f"zforce/debug/traj/{ACTOR}"
    run_dir.mkdir()
    log = RunLog(run_dir)  # what a recorder wrote, the only copy of seq 5, at its receive times
    now = time.time_ns()   # (the run-time read starts LOG_SLACK_S before the live seq 1's stamp)
    log.write(key, chunks[5], log_time_ns=now, publish_time_ns=now)
    log.write(key, chunks[10], log_time_ns=now + 1, publish_time_ns=now + 1)
    log.close()

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    learner = start_zforce("learner", "debug", "--run-dir", str(run_dir), "--listen", endpoint, log_path=log_path)
    bus = None
    try:
        wait_for(lambda: "learner up" in log_path.read_text(), 90, "the learner to start")
        bus = Bus(BusConfig(connect=[endpoint]), "debug")
        history = ChunkHistory(60.0, 1 << 24)
        stamp = (1).to_bytes(8, "little")
        for seq in (2, 3):
            history.add(seq, chunks[seq], stamp)
        bus.serve_many(bus.topics.history(ACTOR), history.replies)
        bus.token(bus.topics.alive("actor", ACTOR))
        stats_in = bus.subscribe(bus.topics.stats("learner"), capacity=4096)
        traj = bus.publisher(bus.topics.traj(ACTOR))
        actor_stats = bus.publisher(bus.topics.stats("actor", ACTOR), reliable=False)
        time.sleep(1.0)
        for seq in (0, 1, 4, 6, 8):
            traj.put(chunks[seq])
        latest: dict = {}

        def refilled():
            actor_stats.put(encode(Stats(role="actor", id=ACTOR, metrics={"actor/chunks_published": 10})))
            for received in stats_in.drain():
                latest.update(decode(received.payload).metrics)
            return latest.get("learner/refill/refetched", 0) >= 2 and latest.get("learner/refill/from_log", 0) >= 1

        wait_for(refilled, 60, "the learner to refetch 2 chunks from the history and 1 from the log", interval=0.5)
        assert latest["learner/refill/bad_refetch"] == 0
        os.kill(learner.pid, signal.SIGINT)
        assert learner.wait(60) == 0, log_path.read_text()
        final = {}

        def final_stats():
            for received in stats_in.drain():
                metrics = decode(received.payload).metrics
                if metrics.get("learner/final"):
                    final.update(metrics)
            return final

        wait_for(final_stats, 10, "the learner's final stats")
    finally:
        if bus is not None:
            bus.close()
        kill_group(learner) if learner.poll() is None else None
    book = ledger(run_dir)
    booked = sorted(seq for seqs in book["actors"][ACTOR].values() for seq in seqs)
    assert booked == [0, 1, 2, 3, 4, 5, 6, 8, 10], book
    assert final[f"lost/learner/traj/{ACTOR}"] == 2, final
    assert f"2 chunks of {ACTOR} never reached the learner" in log_path.read_text()
