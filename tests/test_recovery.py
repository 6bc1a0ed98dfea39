"""The recorder never stalls and misses nothing silently (real processes on 127.0.0.1).

- a flood of tiny DROP puts on an unused key and on a stats key does not stall it;
- a recorder SIGSTOPped for 20 s gets everything back from the publishers' history, and with a
  tiny history (``bus.recovery_s``) it reports the loss as ``lost/recorder/...``;
- puts with a missing or wrong-sized time-stamp attachment are recorded and counted;
- a restarted recorder continues the file numbering and skips what history re-sends;
- a full disk ends it with exit code 3 and one clear line, the file readable up to the failure.

Every process is started here and stopped in ``finally``.
"""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import threading
import time

import msgpack
import pytest
import zenoh

from zforce.common.bus import Bus
from zforce.common.config import BusConfig
from zforce.common.recording import read_log, summarize
from tests.helpers import (REPO, final_actor_stats, free_port, gone, kill_group, pid_of, start_zforce, stop,
                           wait_for)

pytestmark = pytest.mark.timeout(400)

# A separate process that floods the run's bus with tiny DROP puts, as an attacker would.
FLOOD = """
import json, sys, time, zenoh
endpoint, n = sys.argv[1], int(sys.argv[2])
config = zenoh.Config()
config.insert_json5("mode", '"peer"')
config.insert_json5("scouting/multicast/enabled", "false")
config.insert_json5("listen/endpoints", json.dumps(["tcp/127.0.0.1:0"]))
config.insert_json5("connect/endpoints", json.dumps([endpoint]))
session = zenoh.open(config)
time.sleep(1.0)  # let the declarations of the run's subscribers reach us
publishers = [session.declare_publisher(key, congestion_control=zenoh.CongestionControl.DROP)
              for key in ("zforce/debug/junk/x", "zforce/debug/stats/junk/x")]
i, until = 0, time.monotonic() + 3.0  # at least n puts, and for at least 3 s (some stats ticks)
while i < n or time.monotonic() < until:
    publishers[i % 2].put(b"x")
    i += 1
print("flooded", i, flush=True)
session.close()
"""


def launch(tmp_path, *sets: str, name: str = "launch"):
    run_dir = tmp_path / "run"
    port = free_port()
    args = ["launch", "debug", "--run-dir", str(run_dir), "--set", f"launch.port={port}"]
    for assignment in sets:
        args += ["--set", assignment]
    log_path = tmp_path / f"{name}.log"
    return start_zforce(*args, log_path=log_path), log_path, run_dir, port


def recorder_stats(path) -> list[dict]:
    """Every stats message of the recorder in a log, in order."""
    return [msgpack.unpackb(m.payload, raw=False)["metrics"]
            for m in read_log(path, topics=["zforce/*/stats/recorder/*"])]


def assert_every_chunk_recorded(run_dir) -> dict:
    summary = summarize(run_dir)
    finals = final_actor_stats(run_dir)
    assert summary["actors"], summary
    for actor, info in summary["actors"].items():
        assert info["first_seq"] == 0 and info["missing_seq"] == [] and info["duplicate_seq"] == [], (actor, info)
        if actor in finals:  # the final stats message (sent with DROP) says how many it published
            assert finals[actor]["actor/chunks_published"] == info["chunks"], (actor, info)
    assert finals, "no actor's final stats were recorded"
    return summary


def test_flood_on_unused_and_stats_keys_does_not_stall_the_recorder(tmp_path):
    # A budget it does not reach: the run is stopped once it has trained and recorded after the flood.
    launcher, log_path, run_dir, port = launch(
        tmp_path, "learner.env_steps=10000000", "launch.max_wall_s=240",
        # Small queues, so that the flood certainly overflows what it reaches (a FIFO it filled
        # would block Zenoh's delivery, and with it the recorder's own stats put).
        "recorder.queue_samples=1000", "recorder.other_queue_samples=1000")
    flood = None
    try:
        wait_for(lambda: pid_of(log_path.read_text(), "a0.0"), 120, "the actors to start")
        flood = subprocess.Popen([sys.executable, "-c", FLOOD, f"tcp/127.0.0.1:{port}", "200000"],
                                 cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        out, _ = flood.communicate(timeout=180)
        assert int(out.split("flooded ")[1].split()[0]) >= 200_000, out
        flood_end_ns = time.time_ns()
        # It goes on recording after the flood (its stats, checked again below, and chunks
        # published since), and the run goes on training.
        wait_for(lambda: launcher.poll() is not None or (
            trained(log_path) and recorded_after(run_dir, flood_end_ns, RECORDER_STATS)
            and recorded_after(run_dir, flood_end_ns, TRAJ, count=20)),
            120, "training, a recorder stats message and 20 chunks after the flood")
        assert launcher.poll() is None, log_path.read_text()[-3000:]
        os.killpg(launcher.pid, signal.SIGINT)  # Ctrl-C: the launcher stops everything in order
        code = launcher.wait(120)
        assert code == 0, log_path.read_text()[-3000:]
    finally:
        if flood is not None and flood.poll() is None:
            flood.kill()
            flood.wait()
        stop(launcher)
    summary = assert_every_chunk_recorded(run_dir)
    assert summary["kinds"].get("unknown", 0) > 0, "the flood never reached the recorder"
    stats = recorder_stats(run_dir)
    final = stats[-1]
    assert final.get("recorder/dropped/unknown", 0) + final.get("recorder/dropped/stats", 0) > 0, final
    # It went on publishing its stats during and after the flood.
    assert recorded_after(run_dir, flood_end_ns, RECORDER_STATS), "no recorder stats after the flood"


RECORDER_STATS, TRAJ = ["zforce/*/stats/recorder/*"], ["zforce/*/traj/**"]


def recorded_after(run_dir, after_ns: int, topics: list[str], count: int = 1) -> bool:
    """At least ``count`` messages on ``topics`` in the log so far, published after ``after_ns``."""
    found = 0
    for message in read_log(run_dir, topics=topics):
        found += message.publish_time_ns > after_ns
        if found >= count:
            return True
    return False


def trained(log_path) -> bool:
    """The launcher's latest progress line shows at least one learner update."""
    updates = re.findall(r"\| updates (\d+) \|", log_path.read_text())
    return bool(updates) and int(updates[-1]) >= 1


def stop_recorder_for(log_path, seconds: float, after_chunks: int = 1) -> None:
    """SIGSTOP the launch's recorder once ``after_chunks`` chunks are in the log, SIGCONT it
    ``seconds`` later. The launcher sees its liveliness token go after Zenoh's lease (10 s) and
    kills and restarts it, so the recorder that records the rest is a new instance: what the
    stopped one missed must come back from the publishers' history either way. Once the
    launcher has killed it the wait ends: a SIGCONT then would reach no process."""
    pid = wait_for(lambda: pid_of(log_path.read_text(), "recorder"), 120, "the recorder to start")
    wait_for(lambda: pid_of(log_path.read_text(), "a1.0"), 120, "the actors to start")
    traj = ["zforce/*/traj/**"]
    wait_for(lambda: sum(1 for _ in read_log(log_path.parent / "run", topics=traj)) >= after_chunks,
             120, f"{after_chunks} chunks in the log")
    os.kill(pid, signal.SIGSTOP)
    stopped_at = time.monotonic()
    try:
        # The fault itself: a recorder that does nothing for this long (or until it is killed).
        while time.monotonic() - stopped_at < seconds and not gone(pid):
            time.sleep(0.1)
    finally:
        try:
            os.kill(pid, signal.SIGCONT)
        except ProcessLookupError:
            pass  # the launcher killed the hung recorder and started another


def test_recorder_stopped_20s_recovers_everything_from_history(tmp_path):
    # A budget the actors cannot reach while the recorder is stopped: the run must outlive the
    # stop, or the publishers (and their history) are gone before the recorder is back.
    launcher, log_path, run_dir, _ = launch(tmp_path, "learner.env_steps=10000000", "launch.max_wall_s=300")
    try:
        stop_recorder_for(log_path, 20, after_chunks=200)  # mid-run: it knows every publisher
        resumed_ns = time.time_ns()
        # Back: it must catch up and go on recording new chunks (published after the stop ended).
        wait_for(lambda: launcher.poll() is not None or recorded_after(run_dir, resumed_ns, TRAJ, count=20),
                 90, "20 chunks published after the stop in the log")
        assert launcher.poll() is None, log_path.read_text()[-3000:]
        os.killpg(launcher.pid, signal.SIGINT)  # Ctrl-C: the launcher stops everything in order
        launcher.wait(120)
    finally:
        stop(launcher)
    summary = assert_every_chunk_recorded(run_dir)
    assert summary["end_ns"] > resumed_ns
    final = recorder_stats(run_dir)[-1]
    assert final["recorder/lost"] == 0 and not any(k.startswith("lost/") for k in final), final
    assert not any(k.startswith("recorder/rejected/") for k in final), final  # history kept the stamps


def test_recorder_stopped_beyond_a_tiny_history_reports_the_loss(tmp_path):
    # bus.recovery_s = 1 s: a history of 250 samples per publisher, far less than 20 s of chunks.
    # actor.flush_timeout_s: at the stop the actors wait that long for the recorder to have every
    # chunk, which it never will here (by default 30 s, for nothing).
    launcher, log_path, run_dir, _ = launch(tmp_path, "learner.env_steps=10000000", "launch.max_wall_s=300",
                                            "bus.recovery_s=1.0", "actor.flush_timeout_s=2")
    try:
        # Stopped early: an actor whose first chunk had not reached it yet is a publisher Zenoh
        # cannot report misses for; the recorder's seq bookkeeping must.
        stop_recorder_for(log_path, 20)
        resumed_ns = time.time_ns()
        wait_for(lambda: launcher.poll() is not None or recorded_after(run_dir, resumed_ns, TRAJ, count=20),
                 90, "20 chunks published after the stop in the log")
        assert launcher.poll() is None, log_path.read_text()[-3000:]
        os.killpg(launcher.pid, signal.SIGINT)
        code = launcher.wait(120)
    finally:
        stop(launcher)
    assert code == 4, log_path.read_text()[-3000:]  # completed, but data was lost: the exit code says so
    assert "data lost beyond recovery: lost/recorder/traj/" in log_path.read_text()
    final = recorder_stats(run_dir)[-1]
    lost = {k: v for k, v in final.items() if k.startswith("lost/recorder/")}
    assert any(k.startswith("lost/recorder/traj/") and v > 0 for k, v in lost.items()), final
    assert final["recorder/lost"] == sum(lost.values())
    # Every chunk inspect finds missing is reported, per actor (the report may say more: chunks
    # lost after an actor's last recorded seq are invisible to inspect).
    summary = summarize(run_dir)
    assert any(a["missing_seq"] for a in summary["actors"].values()), summary["actors"]
    for actor, info in summary["actors"].items():
        assert len(info["missing_seq"]) <= lost.get(f"lost/recorder/traj/{actor}", 0), (actor, lost)
    assert "missed beyond recovery" in (run_dir / "logs" / "recorder.log").read_text()


# ------------------------------------------------------------------- a recorder started by hand
def start_recorder(tmp_path, run_dir, endpoint, *sets, name="recorder"):
    extra = [a for s in sets for a in ("--set", s)]
    log_path = tmp_path / f"{name}.log"
    process = start_zforce("record", "debug", "--run-dir", str(run_dir), "--listen", endpoint, *extra,
                           log_path=log_path)
    return process, log_path


def client_bus(endpoint) -> Bus:
    return Bus(BusConfig(connect=[endpoint]), "debug")


def wait_recorder_up(bus: Bus, process, log_path) -> None:
    def up():
        if process.poll() is not None:
            raise AssertionError(f"recorder exited with {process.returncode}:\n{log_path.read_text()}")
        return bus.alive(bus.topics.alive("recorder"), timeout_s=0.5)

    wait_for(up, 60, "the recorder's liveliness token")


def traj_like(actor: str, seq: int, size: int = 16) -> bytes:
    """Enough of a trajectory chunk for the recorder's (actor, seq) bookkeeping."""
    return msgpack.packb({"v": 1, "kind": "traj", "actor": actor, "seq": seq, "rewards": {"shape": [1]},
                          "pad": os.urandom(size)})


def test_bad_attachments_are_recorded_and_counted(tmp_path):
    run_dir, endpoint = tmp_path / "run", f"tcp/127.0.0.1:{free_port()}"
    process, log_path = start_recorder(tmp_path, run_dir, endpoint)
    bus = client_bus(endpoint)
    try:
        wait_recorder_up(bus, process, log_path)
        key = bus.topics.episodes("x0")
        before = time.time_ns()
        bus.session.put(key, b"no attachment")
        bus.session.put(key, b"three bytes", attachment=b"abc")
        bus.publisher(key).put(b"good")
        wait_for(lambda: sum(1 for _ in read_log(run_dir, topics=[key])) == 3, 30, "the three puts recorded")
        assert stop(process) == 0, log_path.read_text()
    finally:
        bus.close()
        kill_group(process)
    by_payload = {m.payload: m for m in read_log(run_dir, topics=[key])}
    for payload in (b"no attachment", b"three bytes"):  # publish_time = receive time
        assert by_payload[payload].publish_time_ns == by_payload[payload].log_time_ns >= before
    assert before <= by_payload[b"good"].publish_time_ns <= by_payload[b"good"].log_time_ns
    final = recorder_stats(run_dir)[-1]
    assert final["recorder/rejected/missing_attachment"] == 1 and final["recorder/rejected/bad_attachment"] == 1


def last_duplicates(path) -> int | None:
    stats = recorder_stats(path) if path.exists() else []
    return stats[-1].get("recorder/duplicates_skipped") if stats else None


def test_restarted_recorder_continues_numbering_and_skips_history_duplicates(tmp_path):
    run_dir, endpoint = tmp_path / "run", f"tcp/127.0.0.1:{free_port()}"
    bus = None
    first, first_log = start_recorder(tmp_path, run_dir, endpoint, name="recorder-1")
    second = None
    try:
        bus = client_bus(endpoint)
        wait_recorder_up(bus, first, first_log)
        publisher = bus.publisher(bus.topics.traj("t0"))  # keeps history, as an actor's does
        for seq in range(10):
            publisher.put(traj_like("t0", seq))
        wait_for(lambda: summarize(run_dir)["actors"].get("t0", {}).get("chunks") == 10, 30, "10 chunks")
        assert stop(first) == 0, first_log.read_text()
        second, second_log = start_recorder(tmp_path, run_dir, endpoint, name="recorder-2")
        wait_recorder_up(bus, second, second_log)
        # The new recorder is a late joiner: the publisher's history re-sends seqs 0..9.
        wait_for(lambda: last_duplicates(run_dir / "log-001.mcap") == 10, 30, "history re-sent and skipped")
        for seq in range(10, 15):
            publisher.put(traj_like("t0", seq))
        wait_for(lambda: summarize(run_dir)["actors"]["t0"]["chunks"] == 15, 30, "15 chunks")
        assert stop(second) == 0, second_log.read_text()
    finally:
        if bus is not None:
            bus.close()
        for process in (first, second):
            if process is not None:
                kill_group(process)
    assert sorted(p.name for p in run_dir.glob("*.mcap")) == ["log-000.mcap", "log-001.mcap"]
    summary = summarize(run_dir)
    assert summary["actors"]["t0"]["missing_seq"] == [] and summary["actors"]["t0"]["duplicate_seq"] == []
    assert summary["actors"]["t0"]["chunks"] == 15
    assert recorder_stats(run_dir / "log-001.mcap")[-1]["recorder/duplicates_skipped"] == 10


def test_full_disk_ends_the_recorder_with_exit_3_and_a_readable_file(tmp_path):
    disk = tmp_path / "disk"
    disk.mkdir()
    mounted = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=1m", "tmpfs", str(disk)],
                             capture_output=True, text=True)
    if mounted.returncode != 0:
        pytest.skip(f"cannot mount a small tmpfs here: {mounted.stderr.strip()}")
    process = bus = None
    try:
        run_dir, endpoint = disk / "run", f"tcp/127.0.0.1:{free_port()}"
        process, log_path = start_recorder(tmp_path, run_dir, endpoint, "recorder.flush_interval_s=0.1",
                                           "recorder.chunk_kib=16")
        bus = client_bus(endpoint)
        wait_recorder_up(bus, process, log_path)
        publisher = bus.publisher(bus.topics.traj("t0"))
        seq = 0
        deadline = time.monotonic() + 60
        while process.poll() is None and time.monotonic() < deadline:  # 20 KiB of noise each
            publisher.put(traj_like("t0", seq, size=20_000))
            seq += 1
            time.sleep(0.002)
        code = process.wait(30)
        text = log_path.read_text()
        assert code == 3, text
        assert "recorder: cannot write " in text and "No space left on device" in text, text
        assert "Traceback" not in text, text
        assert len([line for line in text.splitlines() if "cannot write" in line]) == 1, text
        reader = read_log(run_dir)
        messages = list(reader)
        assert messages and reader.truncated
        assert any(m.key == bus.topics.traj("t0") for m in messages)
    finally:
        if bus is not None:
            bus.close()
        if process is not None:
            kill_group(process)
        subprocess.run(["umount", "-l", str(disk)], check=False)


def test_history_is_sized_by_time_and_bounded_by_memory():
    from zforce.common.bus import history_samples

    config = BusConfig(recovery_s=30.0, history_rate_hz=100.0, history_mib=256)
    assert history_samples(config, 5_000) == 3000            # 30 s at <= 100 samples/s
    assert history_samples(config, 10 << 20) == 25           # 10 MiB weights: 256 MiB / 10 MiB
    assert history_samples(config, 1 << 30) == 1             # always at least the last one
    assert history_samples(BusConfig(recovery_s=1.0), 5_000) == 250  # the default rate bound


def test_seen_chunks_counts_gaps_once_settled():
    from zforce.common.history import SeenChunks

    seen = SeenChunks({("a", 0), ("a", 1)}, grace_s=0.2)
    assert not seen.add("a", 1) and seen.add("a", 5) and seen.add("b", 3)
    assert seen.missing() == {}  # 2-4 (a) and 0-2 (b) may still be recovered
    assert seen.missing(final=True) == {"a": 3, "b": 3}
    time.sleep(0.3)
    assert seen.missing() == {"a": 3, "b": 3}
    assert seen.add("a", 3) and seen.add("b", 0)  # recovered late
    assert seen.missing(final=True) == {"a": 2, "b": 2}
    assert len(seen) == 6


def test_a_stopping_actor_stays_until_the_recorder_has_its_chunks():
    from zforce.actors.actor import wait_until_recorded
    from zforce.common.protocol import Stats, encode

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    recorder = Bus(BusConfig(listen=[endpoint]), "debug")
    actor = client_bus(endpoint)
    try:
        # No recorder on the bus: nothing to wait for.
        started = time.monotonic()
        assert wait_until_recorded(actor, "a0.0", 5, timeout_s=10) is False
        assert time.monotonic() - started < 5
        recorder.token(recorder.topics.alive("recorder", "0-x"))
        stats = recorder.publisher(recorder.topics.stats("recorder", "0-x"), reliable=False)
        wait_for(lambda: actor.alive(actor.topics.alive("recorder"), timeout_s=0.5), 30, "the token")
        done = {}

        def confirm(counts):
            for _ in range(40):
                if "result" in done:
                    return
                stats.put(encode(Stats(role="recorder", id="0-x", metrics=counts)))
                time.sleep(0.05)

        # The recorder has 3 of its 5 chunks: the actor waits out its timeout and says so.
        thread = threading.Thread(target=confirm, args=({"recorder/chunks/a0.0": 3},), daemon=True)
        thread.start()
        started = time.monotonic()
        assert wait_until_recorded(actor, "a0.0", 5, timeout_s=1.5) is False
        assert time.monotonic() - started >= 1.4
        thread.join()
        thread = threading.Thread(target=confirm, args=({"recorder/chunks/a0.0": 5},), daemon=True)
        thread.start()
        done["result"] = wait_until_recorded(actor, "a0.0", 5, timeout_s=10)
        assert done["result"] is True
        thread.join()
    finally:
        actor.close()
        recorder.close()


def test_a_stopping_actor_is_not_confirmed_by_bad_recorder_stats(caplog):
    """Forged or broken recorder stats (another role's or id's message on the recorder's key,
    a count that is no integer, junk) confirm nothing: the actor waits out its timeout and
    says how many it refused, by reason."""
    from zforce.actors.actor import wait_until_recorded
    from zforce.common.protocol import Stats, encode

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    recorder = Bus(BusConfig(listen=[endpoint]), "debug")
    actor = client_bus(endpoint)
    key = "recorder/chunks/a0.0"
    lies = [encode(Stats(role="actor", id="0-x", metrics={key: 5})),        # wrong_identity
            encode(Stats(role="recorder", id="9", metrics={key: 5})),       # wrong_identity
            encode(Stats(role="recorder", id="0-x", metrics={key: True})),  # bad_value
            encode(Stats(role="recorder", id="0-x", metrics={key: 5.0})),   # bad_value
            b"\x00junk"]
    try:
        recorder.token(recorder.topics.alive("recorder", "0-x"))
        stats = recorder.publisher(recorder.topics.stats("recorder", "0-x"), reliable=False)
        wait_for(lambda: actor.alive(actor.topics.alive("recorder"), timeout_s=0.5), 30, "the token")
        done = threading.Event()

        def lie():
            while not done.is_set():
                for payload in lies:
                    stats.put(payload)
                time.sleep(0.05)

        thread = threading.Thread(target=lie, daemon=True)
        thread.start()
        with caplog.at_level("WARNING", logger="zforce.actors.actor"):
            assert wait_until_recorded(actor, "a0.0", 5, timeout_s=1.5) is False
        done.set()
        thread.join()
        refused = next(r.getMessage() for r in caplog.records if "refused" in r.getMessage())
        assert "bad_value" in refused and "wrong_identity" in refused, refused
        assert "no recorder confirmed all 5 chunks" in caplog.text
    finally:
        actor.close()
        recorder.close()
