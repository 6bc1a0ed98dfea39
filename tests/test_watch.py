"""``zforce watch``: the launcher's progress line, printed by a read-only client of the run's bus.

The first test plays a run by hand (tokens and stats from a client of a hub this test opens) and
checks every field of the line and that the watcher put nothing on the bus; the second watches a
real ``zforce launch debug`` and compares its lines with the launcher's own.
"""

from __future__ import annotations

import re
import subprocess
import threading
import time

import pytest
import zenoh

from zforce.common.bus import Bus
from zforce.common.config import BusConfig
from zforce.common.protocol import EpisodeSummary, Stats, encode
from tests.helpers import free_port, run_zforce, start_zforce, stop, wait_for, zforce_cmd, REPO

pytestmark = pytest.mark.timeout(120)

RUN = "w1"
LEARNER = {"learner/received_steps": 1200, "learner/updates": 3, "learner/version": 7, "lag/mean": 0.5,
           "lag/max": 1, "loss/policy": 0.0123, "loss/value": 0.4567, "learner/rejected": 2,
           "learner/duplicates": 4, "learner/dropped": 1, "lost/learner/traj/a0.0": 3}


def test_watch_prints_the_run_from_tokens_and_stats_and_puts_nothing_on_the_bus(tmp_path):
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    hub = Bus(BusConfig(mode="peer", listen=[endpoint]), RUN)
    seen_keys: list[str] = []
    seen_tokens: list[str] = []
    # Everything any session puts, and every token declared, reaches the hub: the watcher's too.
    keep = [hub.session.declare_subscriber("**", lambda sample: seen_keys.append(str(sample.key_expr))),
            hub.session.liveliness().declare_subscriber(
                "**", lambda sample: seen_tokens.append(str(sample.key_expr)), history=True)]
    run = Bus(BusConfig(mode="client", connect=[endpoint]), RUN)
    stop_publishing = threading.Event()
    try:
        topics = run.topics
        for role, id in (("learner", "0-aa"), ("actor", "a0.0"), ("recorder", "0-cc")):
            run.token(topics.alive(role, id))
        ours = {topics.stats("learner", "0-aa"), topics.stats("actor", "a0.0"), topics.stats("recorder", "0-cc"),
                topics.stats("actor", "ghost"), topics.episodes("a0.0"), topics.key("control")}
        pubs = {key: run.publisher(key, reliable=False) for key in ours}
        # A client's put reaches the hub's subscriber: so the check below can see a watcher's.
        pubs[topics.key("control")].put(b"x")
        wait_for(lambda: topics.key("control") in seen_keys, 10, "a client's put at the hub")

        def publish() -> None:
            while not stop_publishing.is_set():
                pubs[topics.stats("learner", "0-aa")].put(encode(Stats("learner", "0-aa", LEARNER)))
                # A bad value is rejected and the good stats before it stay.
                pubs[topics.stats("learner", "0-aa")].put(encode(Stats("learner", "0-aa", {"learner/version": -1})))
                pubs[topics.stats("actor", "a0.0")].put(encode(Stats("actor", "a0.0", {
                    "actor/env_steps": 1234, "rate/env_steps_per_s": 100.0})))
                # No token: not an incarnation of the run, never counted.
                pubs[topics.stats("actor", "ghost")].put(encode(Stats("actor", "ghost", {"actor/env_steps": 10**6})))
                pubs[topics.stats("recorder", "0-cc")].put(encode(Stats("recorder", "0-cc", {"recorder/messages": 99})))
                time.sleep(0.1)

        publisher = threading.Thread(target=publish, daemon=True)
        publisher.start()
        log_path = tmp_path / "watch.log"
        watch = start_zforce("watch", "--connect", endpoint, "--for", "5", "--interval", "0.5", log_path=log_path)
        try:
            wait_for(lambda: "zforce watch: run w1 on" in log_path.read_text(), 30, "the watcher to find the run")
            time.sleep(1.0)  # its subscriptions have reached the publisher
            for ret in (-1.0, -3.0):
                pubs[topics.episodes("a0.0")].put(encode(EpisodeSummary("a0.0", 0, 0, ret, 50, "ppo", 7, "Reacher-v5")))
            assert watch.wait(30) == 0, log_path.read_text()
        finally:
            stop(watch)
        lines = [line for line in log_path.read_text().splitlines() if line.startswith("[")]
        assert lines, log_path.read_text()
        last = lines[-1]
        for field in ("env steps 1,234 (100/s)", "learner received 1,200", "episodes 2", "return -2.00",
                      "updates 3", "weights v7", "lag 0.50 max 1", "loss policy 0.0123 value 0.4567",
                      "rejected 2 duplicates 4 dropped 1", "actors 1 |", "recorded 99", "lost 3"):
            assert field in last, (field, last)
    finally:
        stop_publishing.set()
        time.sleep(0.2)
        run.close()
        for entity in keep:
            entity.undeclare()
        hub.close()
    # Read-only: the watcher put no key and declared no token (only the run's own are there).
    assert set(seen_keys) <= ours, set(seen_keys) - ours
    assert set(seen_tokens) <= {f"zforce/{RUN}/alive/{r}" for r in ("learner/0-aa", "actor/a0.0", "recorder/0-cc")}


def test_watch_without_a_run_or_a_bus_says_so():
    nobody = f"tcp/127.0.0.1:{free_port()}"
    result = run_zforce("watch", "--connect", nobody, "--once", timeout=60)
    assert result.returncode == 1 and f"cannot join {nobody}" in result.stderr, result.stderr
    hub = Bus(BusConfig(mode="peer", listen=[nobody]), RUN)
    try:
        result = run_zforce("watch", "--connect", nobody, "--once", "--interval", "1", timeout=60)
        assert result.returncode == 1 and "no run on" in result.stderr, result.stderr
    finally:
        hub.close()
    result = run_zforce("watch", "--connect", nobody, "--run", "a/b", timeout=60)
    assert result.returncode == 2 and "--run 'a/b'" in result.stderr, result.stderr


LINE = re.compile(r"weights v(\d+) .*?\| loss policy (\S+) value (\S+) .*?\| actors (\d+(?:/\d+)?) \|")


def parse(text: str) -> list[tuple[int, str, str, str]]:
    return [(int(m[1]), m[2], m[3], m[4]) for m in map(LINE.search, text.splitlines()) if m]


def test_watch_beside_a_launch_prints_the_launchers_figures(tmp_path):
    port = free_port()
    log_path = tmp_path / "launch.log"
    # Both print every 0.1 s and the learner's stats go out every 0.5 s: both print each of
    # its stats messages, so the versions and losses they show must coincide.
    launch = start_zforce("launch", "debug", "--run-dir", str(tmp_path / "run"), "--env-steps", "100000000",
                          "--set", f"launch.port={port}", "--set", "launch.progress_interval_s=0.1",
                          "--set", "launch.max_wall_s=90", log_path=log_path)
    try:
        wait_for(lambda: re.search(r"weights v([1-9]\d*)", log_path.read_text()), 90, "the run to train")
        watch = subprocess.run(zforce_cmd("watch", "--connect", f"tcp/127.0.0.1:{port}", "--for", "4",
                                          "--interval", "0.1"), cwd=REPO, capture_output=True, text=True, timeout=60)
        assert watch.returncode == 0, watch.stderr
    finally:
        assert stop(launch) in (0, 4), log_path.read_text()[-3000:]
    watched, launched = parse(watch.stdout), parse(log_path.read_text())
    assert len(watched) >= 10, watch.stdout
    by_version = {version: (policy, value) for version, policy, value, _ in launched}
    shared = [w for w in watched if w[0] in by_version]
    assert len(shared) >= len(watched) - 2, (watched, sorted(by_version))  # at most its first and last
    assert all(by_version[version] == (policy, value) for version, policy, value, _ in shared)
    assert [w[0] for w in watched] == sorted(w[0] for w in watched)  # versions only rise
    assert {w[3] for w in watched} == {"2"} and {l[3] for l in launched} == {"2/2"}
