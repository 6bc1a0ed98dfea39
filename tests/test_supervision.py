"""The launcher as supervisor: restarts, hangs, the exit code's truth, forged and poisoned stats,
operator errors. Real processes over Zenoh on 127.0.0.1 (the ``debug`` preset), except the
first tests, which feed :class:`zforce.deploy.watch.RunView` samples directly.
"""

from __future__ import annotations

import math
import os
import re
import signal
import struct
import subprocess
import time

import pytest
import zenoh

from zforce.common.bus import Bus, Received
from zforce.common.config import BusConfig
from zforce.common.protocol import EpisodeSummary, Stats, encode
from zforce.deploy.watch import RunView
from tests.helpers import (MID_RUN_BUDGET, check_every_chunk_accounted, free_port, gone, instance_of,
                           kill_group, launcher_summary, pids_of, run_zforce, start_zforce, stop, wait_for)

pytestmark = pytest.mark.timeout(400)

def start_debug(run_dir, log_path, *extra: str, env_steps: int = 1_000_000):
    """A debug run; with the default budget it goes on until the test stops it."""
    return start_zforce("launch", "debug", "--run-dir", str(run_dir), "--env-steps", str(env_steps),
                        "--set", "launch.max_wall_s=0", *extra, log_path=log_path)


def learner_received(log_path) -> int:
    import re

    found = re.findall(r"learner received ([\d,]+)", log_path.read_text())
    return int(found[-1].replace(",", "")) if found else 0


def stamp() -> bytes:
    return struct.pack("<q", time.time_ns())


# ------------------------------------------------------------------------------------ RunView
def received(key: str, payload: bytes, attachment_error: str = "") -> Received:
    return Received(key, payload, time.time_ns(), time.time_ns(), attachment_error)


def stats_payload(role: str, id: str, **metrics) -> bytes:
    return encode(Stats(role=role, id=id, metrics={k.replace("__", "/"): v for k, v in metrics.items()}))


def test_run_view_rejects_every_poisoned_stats_message_and_keeps_the_last_good_one():
    view = RunView(time.monotonic)
    view.expect("learner", "1-aa")
    view.expect("actor", "a0.0")
    key = "zforce/r/stats/learner/1-aa"
    view.take_stats(received(key, stats_payload("learner", "1-aa", learner__received_steps=10, learner__done=False)))
    poisons = [
        stats_payload("learner", "1-aa", learner__received_steps="10"),            # a string
        stats_payload("learner", "1-aa", learner__received_steps=-1),              # negative
        stats_payload("learner", "1-aa", learner__received_steps=1 << 62),         # huge
        stats_payload("learner", "1-aa", learner__received_steps=3.0),             # a float count
        stats_payload("learner", "1-aa", learner__done="true"),                    # not a bool
        stats_payload("learner", "1-aa", lost__x=-3),                              # a negative loss
        stats_payload("learner", "1-aa", lost__x=True),                            # a bool loss
        stats_payload("learner", "1-aa", mbrl__updates_owed=True),                 # a bool count
        stats_payload("learner", "1-aa", mbrl__updates_per_chunk="0.5"),           # a ratio the end line formats
        stats_payload("learner", "1-aa", mbrl__updates_per_chunk=math.nan),
        stats_payload("learner", "1-aa", learner__hold__mpc=1),                    # a hold that is no bool
        stats_payload("actor", "1-aa", learner__done=True),                        # another role's body
        encode(EpisodeSummary("a0.0", 0, 0, 1.0, 5, "ppo", 0, "Reacher-v5")),      # wrong kind
        b"\x00garbage", os.urandom(64), b"",
    ]
    for payload in poisons:
        view.take_stats(received(key, payload))
    actor_key = "zforce/r/stats/actor/a0.0"
    for rate in (math.nan, math.inf, -1.0):
        view.take_stats(received(actor_key, stats_payload("actor", "a0.0", rate__env_steps_per_s=rate)))
    view.take_stats(received(actor_key, stats_payload("actor", "a0.1", actor__env_steps=5)))  # id != key
    view.take_stats(received(key, stats_payload("learner", "1-aa", learner__done=True), "missing_attachment"))
    assert sum(view.rejected.values()) == len(poisons) + 5, view.rejected
    assert view.rejected["missing_attachment"] == 1 and view.rejected["wrong_kind"] == 1
    assert view.stats_of("learner") == {"learner/received_steps": 10, "learner/done": False}
    assert view.counters()["launcher/rejected_stats"] == len(poisons) + 5


def test_the_progress_line_says_what_the_model_based_learner_owes_and_whom_it_holds():
    from zforce.deploy.watch import progress_line

    view = RunView(time.monotonic)
    view.expect("learner", "0-aa")
    key = "zforce/r/stats/learner/0-aa"

    def line(**metrics) -> str:
        view.take_stats(received(key, stats_payload("learner", "0-aa", loss__neg_elbo_per_step=1.5, **metrics)))
        return progress_line(view, 1.0, set())

    assert line(mbrl__updates_owed=0, learner__hold__explore=False, learner__hold__mpc=False).endswith("-elbo/step 1.500")
    assert line(mbrl__updates_owed=40, learner__hold__explore=True, learner__hold__mpc=False).endswith(
        "owed 40 holding explore")
    assert line(mbrl__updates_owed=70, learner__hold__explore=True, learner__hold__mpc=True).endswith(
        "owed 70 holding explore+mpc")


def test_run_view_acts_only_on_the_incarnations_it_started():
    view = RunView(time.monotonic)
    view.expect("learner", "0-aa")
    view.expect("learner", "1-bb")   # restarted: 0-aa is no longer current
    view.expect("recorder", "0-cc")
    for id in ("0", "0-aa"):
        view.take_stats(received(f"zforce/r/stats/learner/{id}", stats_payload("learner", id, learner__done=True)))
        view.take_stats(received(f"zforce/r/stats/recorder/{id}", stats_payload("recorder", id, lost__y=5)))
    view.take_stats(received("zforce/r/stats/actor/a9.0", stats_payload("actor", "a9.0", lost__z=1)))
    assert view.stats_of("learner") == {} and view.lost() == {}
    assert view.ignored == 5 and sum(view.rejected.values()) == 0
    view.take_stats(received("zforce/r/stats/recorder/0-cc", stats_payload("recorder", "0-cc", lost__y=3)))
    view.take_stats(received("zforce/r/stats/recorder/0-cc", stats_payload("recorder", "0-cc", recorder__messages=9)))
    assert view.lost() == {"lost/y": 3}  # a later message without the key does not undo it
    view.take_stats(received("zforce/r/stats/recorder/0-cc", stats_payload("recorder", "0-cc", lost__y=0)))
    assert view.lost() == {"lost/y": 0}  # the latest value counts: a late recovery filled the gap


def test_run_view_counts_chunks_an_actor_published_that_the_recorders_final_word_lacks():
    view = RunView(time.monotonic)
    view.expect("recorder", "0-cc")
    view.expect("actor", "a0.0")
    view.expect("actor", "a1.0")
    for actor, published in (("a0.0", 12), ("a1.0", 7)):
        view.take_stats(received(f"zforce/r/stats/actor/{actor}",
                                 stats_payload("actor", actor, actor__chunks_published=published, actor__final=True)))
    recorder = "zforce/r/stats/recorder/0-cc"
    counts = {"recorder__chunks__a0.0": 9, "recorder__chunks__a1.0": 7}
    view.take_stats(received(recorder, stats_payload("recorder", "0-cc", recorder__final=False, **counts)))
    assert view.lost() == {}  # mid-run counts lag behind: only the recorder's final word is checked
    view.take_stats(received(recorder, stats_payload("recorder", "0-cc", recorder__final=True, **counts)))
    assert view.lost() == {"lost/recorder/traj/a0.0": 3}
    view.take_stats(received(recorder, stats_payload("recorder", "0-cc", recorder__final=True,
                                                     **{"recorder__chunks__a0.0": "9"})))
    assert view.rejected["bad_value"] == 1  # a count that is not one is refused


def test_run_view_checks_episode_summaries_against_their_key():
    view = RunView(time.monotonic)
    good = encode(EpisodeSummary("a0.0", 0, 0, 2.5, 5, "ppo", 0, "Reacher-v5"))
    view.take_episode(received("zforce/r/episodes/a0.0", good))
    view.take_episode(received("zforce/r/episodes/a1.0", good))                  # another actor's name
    view.take_episode(received("zforce/r/episodes/a0.0", good, "bad_attachment"))
    view.take_episode(received("zforce/r/episodes/a0.0", stats_payload("actor", "a0.0")))
    view.take_episode(received("zforce/r/episodes/a0.0", b"\xc1"))
    assert view.episodes == 1 and view.returns == [2.5]
    assert dict(view.rejected_episodes) == {"impersonation": 1, "bad_attachment": 1, "wrong_kind": 1,
                                            "malformed": 1}


def test_a_child_exiting_with_3_stops_the_run_as_a_disk_error_without_restart(tmp_path, capsys):
    from zforce.deploy.configs import load
    from zforce.deploy.launcher import Child, Launcher

    config = load("debug", [])
    launcher = Launcher(config, tmp_path)
    (tmp_path / "logs").mkdir()
    (tmp_path / "logs" / "recorder.log").write_text("OSError: [Errno 28] No space left on device\n")
    process = subprocess.Popen(["python", "-c", "raise SystemExit(3)"])
    process.wait()
    launcher._on_exit(Child("record", "recorder", process, "k", instance="0-aa"), 3)
    assert launcher.stopping and launcher.code == 3 and launcher.children == {}
    assert launcher.restarts["recorder"] == 0
    assert "disk full or not writable" in launcher.stop_reason
    assert "  | OSError: [Errno 28] No space left on device" in capsys.readouterr().err  # its log's tail


def test_a_child_whose_token_goes_after_its_final_stats_is_exiting_not_hung(tmp_path, monkeypatch):
    """A token gone while the process runs is a hang after HANG_GRACE_S; after the child's final
    stats it is its exit (a role closes its bus before the interpreter's teardown, which took
    over 2 s on a loaded machine: CI saw two finishing actors killed and restarted), and only
    EXIT_GRACE_S later is the process killed."""
    from zforce.deploy import launcher as launcher_module
    from zforce.deploy.configs import load
    from zforce.deploy.launcher import EXIT_GRACE_S, HANG_GRACE_S, Child, Launcher

    killed: list[int] = []
    monkeypatch.setattr(launcher_module, "signal_group", lambda process, sig: killed.append(process.pid))
    launcher = Launcher(load("debug", []), tmp_path)
    processes = [subprocess.Popen(["sleep", "60"]) for _ in range(2)]
    try:
        exiting, hung = (Child("actor", name, process, f"alive/{name}")
                         for name, process in zip(("a0.0", "a1.0"), processes))
        for child in (exiting, hung):
            launcher.children[child.name] = child
            launcher.view.expect("actor", child.name).metrics.update({"actor/final": child is exiting})
            child.gone_since = time.monotonic() - HANG_GRACE_S - 1
        launcher._check_hung()
        assert killed == [hung.process.pid]
        exiting.gone_since = time.monotonic() - EXIT_GRACE_S - 1
        launcher._check_hung()
        assert killed == [hung.process.pid, exiting.process.pid]
    finally:
        for process in processes:
            process.kill()
            process.wait()


# ------------------------------------------------------------------------------------ kill -9
def test_killed_learner_is_restarted_with_resume_and_the_run_completes(tmp_path):
    run_dir, log_path = tmp_path / "run", tmp_path / "launch.log"
    launcher = start_debug(run_dir, log_path, env_steps=MID_RUN_BUDGET)
    try:
        pid = wait_for(lambda: pids_of(log_path.read_text(), "learner"), 60, "the learner to start")[0]
        first = instance_of(log_path.read_text(), "learner")
        wait_for(lambda: len(list((run_dir / "checkpoints").glob("policy-v*.json"))) >= 2, 90, "two checkpoints")
        os.kill(pid, signal.SIGKILL)
        assert launcher.wait(240) == 0, log_path.read_text()
    finally:
        kill_group(launcher) if launcher.poll() is None else None
    text = log_path.read_text()
    assert "the learner died (exit -9); restarting it (1/3)" in text
    summary = launcher_summary(run_dir)
    assert summary["restarts"]["learner"] == 1 and summary["lost"] == {}
    assert summary["instances"]["learner"][0] == first and len(summary["instances"]["learner"]) == 2
    assert summary["counts"]["learner_received_steps"] >= MID_RUN_BUDGET
    assert "the learner finished its training budget" in summary["stop_reason"]
    assert list(run_dir.glob("learner-ledger-resumed-*.json"))
    check_every_chunk_accounted(run_dir)


@pytest.mark.parametrize("when", ["mid-run", "stopped-while-it-restarts", "hung-at-the-stop"])
def test_killed_recorder_is_restarted_and_the_run_completes_with_nothing_lost(tmp_path, when):
    # stopped-while-it-restarts: the run is told to stop (Ctrl-C) while the new recorder is still
    # starting; the actors must not leave (taking the history it needs) before it is up.
    # hung-at-the-stop: the recorder is SIGSTOPped and the run told to stop at once: the stop
    # must see it hung (its token outlives it by Zenoh's lease, its stats do not), kill and
    # restart it, and only then stop the actors.
    run_dir, log_path = tmp_path / "run", tmp_path / "launch.log"
    budget = MID_RUN_BUDGET if when == "mid-run" else 1_000_000
    launcher = start_debug(run_dir, log_path, "--set", "recorder.flush_interval_s=0.2",
                           "--set", "launch.progress_interval_s=0.1", env_steps=budget)
    try:
        pid = wait_for(lambda: pids_of(log_path.read_text(), "recorder"), 60, "the recorder to start")[0]
        wait_for(lambda: learner_received(log_path) >= 2000, 90, "the run to be under way", interval=0.02)
        # stopped before its learner's first update, a launch exits 1 (truthfully)
        wait_for(lambda: re.search(r"updates [1-9]", log_path.read_text()), 90, "the first update", interval=0.02)
        if when == "hung-at-the-stop":
            os.kill(pid, signal.SIGSTOP)
            assert stop(launcher, 240) == 0, log_path.read_text()
            text = log_path.read_text()
            assert re.search(r"recorder/0-\S+ stopped answering .*: killing it", text), text
            assert text.index("stopped answering") < text.index("starting the recorder as instance 1-")
        else:
            os.kill(pid, signal.SIGKILL)
        if when == "mid-run":
            assert launcher.wait(240) == 0, log_path.read_text()
        elif when == "stopped-while-it-restarts":
            wait_for(lambda: "starting the recorder as instance 1-" in log_path.read_text(), 30,
                     "the recorder's restart", interval=0.01)
            assert stop(launcher, 240) == 0, log_path.read_text()
    finally:
        kill_group(launcher) if launcher.poll() is None else None
    assert "the recorder died (exit -9); restarting it (1/3)" in log_path.read_text()
    summary = launcher_summary(run_dir)
    assert summary["restarts"]["recorder"] == 1 and summary["lost"] == {}
    assert (run_dir / "log-001.mcap").exists()  # the restarted recorder went on in the next file
    check_every_chunk_accounted(run_dir, allow_truncated=True)


def test_sigstopped_learner_is_killed_restarted_and_the_run_completes(tmp_path):
    run_dir, log_path = tmp_path / "run", tmp_path / "launch.log"
    launcher = start_debug(run_dir, log_path, env_steps=MID_RUN_BUDGET)
    try:
        pid = wait_for(lambda: pids_of(log_path.read_text(), "learner"), 60, "the learner to start")[0]
        wait_for(lambda: len(list((run_dir / "checkpoints").glob("policy-v*.json"))) >= 2, 90, "two checkpoints")
        os.kill(pid, signal.SIGSTOP)
        try:
            wait_for(lambda: "stopped answering" in log_path.read_text(), 40, "the launcher to see the learner hung")
        finally:
            try:
                os.kill(pid, signal.SIGCONT)
            except ProcessLookupError:
                pass
        assert launcher.wait(240) == 0, log_path.read_text()
    finally:
        kill_group(launcher) if launcher.poll() is None else None
    summary = launcher_summary(run_dir)
    assert summary["restarts"]["learner"] == 1 and summary["exit_codes"][f"learner/{summary['instances']['learner'][0]}"] == -9
    assert summary["counts"]["learner_received_steps"] >= MID_RUN_BUDGET
    check_every_chunk_accounted(run_dir)


def test_learner_killed_before_its_first_checkpoint_is_restarted_and_the_run_completes(tmp_path):
    run_dir, log_path = tmp_path / "run", tmp_path / "launch.log"
    launcher = start_debug(run_dir, log_path, env_steps=6000)
    try:
        pid = wait_for(lambda: pids_of(log_path.read_text(), "learner"), 60, "the learner to start")[0]
        wait_for(lambda: "starting the recorder" in log_path.read_text(), 60, "the learner's token")
        assert not list((run_dir / "checkpoints").glob("policy-v*.json"))
        os.kill(pid, signal.SIGKILL)
        code = launcher.wait(240)
    finally:
        kill_group(launcher) if launcher.poll() is None else None
    assert code == 0, log_path.read_text()
    assert launcher_summary(run_dir)["restarts"]["learner"] == 1
    check_every_chunk_accounted(run_dir)


def test_recorder_out_of_restarts_exits_non_zero(tmp_path):
    run_dir, log_path = tmp_path / "run", tmp_path / "launch.log"
    launcher = start_debug(run_dir, log_path, "--set", "launch.max_restarts=0")
    try:
        pid = wait_for(lambda: pids_of(log_path.read_text(), "recorder"), 60, "the recorder to start")[0]
        wait_for(lambda: learner_received(log_path) >= 400, 90, "the run to be under way")
        os.kill(pid, signal.SIGKILL)
        assert launcher.wait(120) == 1, log_path.read_text()
    finally:
        kill_group(launcher) if launcher.poll() is None else None
    assert "the recorder died (exit -9) and its restarts are exhausted" in log_path.read_text()
    assert launcher_summary(run_dir)["exit_code"] == 1


def test_killed_actor_and_sigstopped_actor_lose_nothing(tmp_path):
    """kill -9 of one actor, SIGSTOP of the other for 20 s (or until the launcher kills it): both
    slots are restarted (the hung one once its liveliness token goes with Zenoh's lease), the run
    completes, nothing lost."""
    run_dir, log_path = tmp_path / "run", tmp_path / "launch.log"
    launcher = start_debug(run_dir, log_path)
    try:
        text = lambda: log_path.read_text()  # noqa: E731
        killed = wait_for(lambda: pids_of(text(), "a0.0"), 60, "actor a0.0 to start")[0]
        hung = wait_for(lambda: pids_of(text(), "a1.0"), 60, "actor a1.0 to start")[0]
        wait_for(lambda: learner_received(log_path) >= 1000, 90, "the run to be under way")
        os.kill(killed, signal.SIGKILL)
        os.kill(hung, signal.SIGSTOP)
        stopped_at = time.monotonic()
        try:
            wait_for(lambda: "a1.0 stopped answering" in text(), 40, "the launcher to see a1.0 hung")
            wait_for(lambda: pids_of(text(), "a1.1"), 20, "slot 1's restart")
            while time.monotonic() - stopped_at < 20 and not gone(hung):  # the SIGSTOP lasts 20 s ...
                time.sleep(0.1)
        finally:
            try:
                os.kill(hung, signal.SIGCONT)  # ... unless the launcher killed it already
            except ProcessLookupError:
                pass
        wait_for(lambda: pids_of(text(), "a0.1"), 20, "slot 0's restart")
        before = learner_received(log_path)
        wait_for(lambda: learner_received(log_path) >= before + 1000, 90, "training to go on")
        assert stop(launcher, 120) == 0, text()
    finally:
        kill_group(launcher) if launcher.poll() is None else None
    summary = launcher_summary(run_dir)
    assert summary["restarts"]["actors"] == {"0": 1, "1": 1}
    assert summary["exit_codes"]["a1.0"] == -9 and summary["lost"] == {}
    assert {"a0.1", "a1.1"} <= set(check_every_chunk_accounted(run_dir)["actors"])


def test_every_actor_gone_exits_non_zero(tmp_path):
    run_dir, log_path = tmp_path / "run", tmp_path / "launch.log"
    launcher = start_debug(run_dir, log_path, "--set", "launch.max_restarts=0")
    try:
        pids = [wait_for(lambda: pids_of(log_path.read_text(), n), 60, n)[0] for n in ("a0.0", "a1.0")]
        wait_for(lambda: learner_received(log_path) >= 400, 90, "the run to be under way")
        for pid in pids:
            os.kill(pid, signal.SIGKILL)
        assert launcher.wait(120) == 1, log_path.read_text()
    finally:
        kill_group(launcher) if launcher.poll() is None else None
    assert "no actor left running" in launcher_summary(run_dir)["stop_reason"]


def test_zero_updates_trained_exits_non_zero(tmp_path):
    # Each actor stops after its first step, and the learner never trains on a partial batch
    # (learner.idle_update_s, 2 s by default, would let it train on those 4 steps had the stop
    # taken longer than that: it did once in CI): it never gets a batch.
    result = run_zforce("launch", "debug", "--run-dir", str(tmp_path / "run"), "--set", "actor.max_env_steps=1",
                        "--set", "learner.idle_update_s=1e9")
    assert result.returncode == 1, result.stdout + result.stderr
    assert "the learner trained zero updates in this launch" in result.stderr


# ------------------------------------------------------------------------------------ stats
def test_lost_data_reported_by_the_current_recorder_makes_the_exit_code_non_zero(tmp_path):
    run_dir, log_path = tmp_path / "run", tmp_path / "launch.log"
    port = free_port()
    launcher = start_debug(run_dir, log_path, "--set", f"launch.port={port}")
    bus = None
    try:
        wait_for(lambda: learner_received(log_path) >= 1000, 90, "the run to be under way")
        recorder = instance_of(log_path.read_text(), "recorder")
        bus = Bus(BusConfig(connect=[f"tcp/127.0.0.1:{port}"]), "debug")
        fake = bus.publisher(bus.topics.stats("recorder", recorder))
        time.sleep(1.0)
        for _ in range(3):
            fake.put(encode(Stats("recorder", recorder, {"lost/recorder/traj/a0.1": 3})))
        time.sleep(1.0)
        assert stop(launcher, 120) == 4, log_path.read_text()
    finally:
        if bus is not None:
            bus.close()
        kill_group(launcher) if launcher.poll() is None else None
    assert "lost/recorder/traj/a0.1 = 3" in log_path.read_text()
    summary = launcher_summary(run_dir)
    assert summary["lost"] == {"lost/recorder/traj/a0.1": 3} and summary["exit_code"] == 4


def test_poisoned_and_forged_stats_neither_crash_nor_stop_the_run(tmp_path):
    """Poison on the current learner's and an actor's stats keys is counted and ignored; a forged
    ``learner/done`` (and a forged loss) from an incarnation the launcher did not start is
    ignored: the run ends only when the test stops it, with exit 0."""
    run_dir, log_path = tmp_path / "run", tmp_path / "launch.log"
    port = free_port()
    launcher = start_debug(run_dir, log_path, "--set", f"launch.port={port}")
    bus = None
    try:
        wait_for(lambda: "weights v" in log_path.read_text(), 90, "the run to start")
        learner = instance_of(log_path.read_text(), "learner")
        bus = Bus(BusConfig(connect=[f"tcp/127.0.0.1:{port}"]), "debug")
        keys = {"learner": (bus.topics.stats("learner", learner), learner),
                "actor": (bus.topics.stats("actor", "a0.0"), "a0.0")}
        publishers = {role: bus.publisher(key) for role, (key, _) in keys.items()}
        forged = {"learner": bus.publisher(bus.topics.stats("learner", "0")),
                  "recorder": bus.publisher(bus.topics.stats("recorder", "0"))}
        time.sleep(1.0)
        poisoned = 0
        for role, (key, id) in keys.items():
            count = "learner/received_steps" if role == "learner" else "actor/env_steps"
            rate = "rate/env_steps_per_s"
            for metrics in ({count: "lots"}, {count: -7}, {count: 1 << 62}, {count: 1.5}, {rate: math.nan},
                            {rate: math.inf}, {"learner/done": "yes"}, {"lost/x": -1}):
                publishers[role].put(encode(Stats(role, id, metrics)))
                poisoned += 1
            publishers[role].put(encode(EpisodeSummary("a0.0", 0, 0, 1.0, 5, "ppo", 0, "Reacher-v5")))
            publishers[role].put(os.urandom(200))
            block = zenoh.CongestionControl.BLOCK
            bus.session.put(key, encode(Stats(role, id, {count: 1})), congestion_control=block)  # no attachment
            bus.session.put(key, encode(Stats(role, id, {count: 1})), attachment=b"\x01\x02", congestion_control=block)
            poisoned += 4
        for _ in range(3):
            forged["learner"].put(encode(Stats("learner", "0", {"learner/done": True, "learner/updates": 1})))
            forged["recorder"].put(encode(Stats("recorder", "0", {"lost/recorder/traj/a0.0": 9})))
        time.sleep(4.0)
        assert launcher.poll() is None, log_path.read_text()  # neither crashed nor stopped
        before = learner_received(log_path)
        wait_for(lambda: learner_received(log_path) > before, 60, "progress after the poison")
        # and an update (a launch stopped before its learner trained one exits 1, truthfully:
        # CI's loaded machine got there once)
        wait_for(lambda: re.search(r"updates [1-9]", log_path.read_text()), 90, "the first update")
        assert stop(launcher, 120) == 0, log_path.read_text()
    finally:
        if bus is not None:
            bus.close()
        kill_group(launcher) if launcher.poll() is None else None
    summary = launcher_summary(run_dir)
    assert summary["launcher"]["launcher/rejected_stats"] == poisoned, summary["launcher"]
    assert summary["launcher"]["launcher/ignored_stats"] >= 6
    assert summary["stop_reason"] == "signal SIGINT" and summary["lost"] == {}
    assert "Traceback" not in log_path.read_text()


# ------------------------------------------------------------------------------------ operator errors
def test_a_second_launch_into_a_running_folder_is_refused(tmp_path):
    run_dir, log_path = tmp_path / "run", tmp_path / "launch.log"
    launcher = start_debug(run_dir, log_path)
    try:
        wait_for(lambda: "weights v" in log_path.read_text(), 90, "the first run to start")
        for extra in ([], ["--resume"]):  # the lock refuses even a --resume into a live run
            second = run_zforce("launch", "debug", "--run-dir", str(run_dir), *extra, timeout=60)
            assert second.returncode != 0
            assert "is in use by another launch (pid" in second.stderr, second.stderr
        assert launcher.poll() is None
        before = learner_received(log_path)
        wait_for(lambda: learner_received(log_path) > before, 60, "the first run to go on")
        # and to have trained (a launch whose learner trained nothing exits 1, truthfully: a slow
        # machine once stopped it before its first update)
        wait_for(lambda: re.search(r"updates [1-9]", log_path.read_text()), 90, "the first run's first update")
        assert stop(launcher, 120) == 0, log_path.read_text()
    finally:
        kill_group(launcher) if launcher.poll() is None else None
    assert launcher_summary(run_dir)["exit_code"] == 0


def mount_tmpfs(path, options: str) -> None:
    path.mkdir(parents=True, exist_ok=True)
    done = subprocess.run(["mount", "-t", "tmpfs", "-o", options, "tmpfs", str(path)], capture_output=True)
    if done.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {done.stderr.decode().strip()}")


def unmount(path) -> None:
    subprocess.run(["umount", "-l", str(path)], capture_output=True)


def test_a_read_only_run_folder_is_a_clear_error(tmp_path):
    mount = tmp_path / "ro"
    mount_tmpfs(mount, "size=1m,ro")
    try:
        result = run_zforce("launch", "debug", "--run-dir", str(mount / "run"), timeout=60)
    finally:
        unmount(mount)
    assert result.returncode == 3, result.stdout + result.stderr
    assert "disk full or not writable" in result.stderr and "Read-only file system" in result.stderr
    assert "Traceback" not in result.stdout + result.stderr


def test_a_full_disk_is_a_clear_error_and_no_restart_loop(tmp_path):
    mount = tmp_path / "small"
    mount_tmpfs(mount, "size=400k")
    try:
        result = run_zforce("launch", "debug", "--run-dir", str(mount / "run"), timeout=240)
    finally:
        unmount(mount)
    out = result.stdout + result.stderr
    own = "\n".join(line for line in out.splitlines() if not line.startswith("  | "))  # not the child's log tail
    assert result.returncode == 3, out
    assert "disk full or not writable" in out and "restarting" not in out, out
    assert "Traceback" not in own, out


def test_concurrent_atomic_writes_of_one_file_never_collide(tmp_path):
    """Each write has its own temporary name: with a shared ``<name>.tmp`` two writers rename
    each other's file away (FileNotFoundError) or publish a mix."""
    import threading

    from zforce.common.weights import _atomic_write

    target, errors = tmp_path / "published-policy.json", []

    def write(i: int) -> None:
        try:
            for _ in range(100):
                _atomic_write(target, str(i).encode() * 4096)
        except Exception as exc:  # noqa: BLE001 - the test reports whatever a writer hit
            errors.append(exc)

    threads = [threading.Thread(target=write, args=(i,)) for i in range(4)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    assert errors == []
    data = target.read_bytes()
    assert len(data) == 4096 and len(set(data)) == 1
    assert sorted(p.name for p in tmp_path.iterdir()) == [target.name]  # no temporary file left


def test_a_taken_port_is_a_clear_error(tmp_path):
    import socket

    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        result = run_zforce("launch", "debug", "--run-dir", str(tmp_path / "run"), "--set", f"launch.port={port}",
                            timeout=60)
    assert result.returncode == 1, result.stdout + result.stderr
    assert f"cannot listen on tcp/127.0.0.1:{port}" in result.stderr and "Traceback" not in result.stderr
