"""End to end with real processes over Zenoh on 127.0.0.1: the ``debug`` preset, 2 actors.

Each test starts what it needs through the real CLI and stops everything it started.
"""

from __future__ import annotations

import json
import os
import re
import signal
import time

import msgpack
import pytest

from zforce.common.bus import Bus
from zforce.common.config import BusConfig
from zforce.common.recording import read_log, summarize
from tests.helpers import (MID_RUN_BUDGET, check_every_chunk_accounted, free_port, kill_group,
                           launcher_summary, ledger, pid_of, pids_of, run_zforce, start_zforce, stop,
                           traj_chunks, wait_for)

pytestmark = pytest.mark.timeout(300)


def start_unbounded_debug(run_dir, log_path, *extra: str):
    """A debug run with no budget: it goes on until the test stops or breaks it."""
    return start_zforce("launch", "debug", "--run-dir", str(run_dir), "--env-steps", "1000000",
                        "--set", "launch.max_wall_s=0", *extra, log_path=log_path)


@pytest.fixture(scope="module")
def debug_run(tmp_path_factory):
    """One whole ``launch debug`` (its default 4000-step budget), read but never changed by the
    tests that use it. Returns its folder and the launcher's stdout."""
    run_dir = tmp_path_factory.mktemp("debug") / "run"
    result = run_zforce("launch", "debug", "--run-dir", str(run_dir))
    assert result.returncode == 0, result.stdout + result.stderr
    return run_dir, result.stdout


def test_debug_run_records_and_accounts_for_every_chunk(debug_run):
    run_dir, stdout = debug_run
    assert "the learner finished its training budget (4,000 env steps received)" in stdout
    assert "env steps" in stdout and "weights v" in stdout  # live progress lines

    book = ledger(run_dir)
    summary = check_every_chunk_accounted(run_dir, [book])
    assert set(summary["actors"]) == {"a0.0", "a1.0"}
    assert book["rejected"] == {}
    assert book["version"] >= 5 and book["counts"]["consumed_steps"] >= 4000

    # The weights' version rose, and the actors' chunks carry rising policy versions.
    versions = [msgpack.unpackb(m.payload)["version"] for m in read_log(run_dir, topics=["zforce/*/weights/policy"])]
    assert versions == sorted(versions) and versions[-1] > versions[0]
    for actor in ("a0.0", "a1.0"):
        stamped = [c["policy_version"] for c in sorted(traj_chunks(run_dir), key=lambda c: c["seq"]) if c["actor"] == actor]
        assert stamped == sorted(stamped) and stamped[-1] >= 3, (actor, stamped)

    # Chunks tile each episode: consecutive t0, each chunk's first observation is the previous
    # chunk's last, and the end flags sit only on an episode's last chunk.
    streams: dict = {}
    for body in sorted(traj_chunks(run_dir), key=lambda c: (c["actor"], c["seq"])):
        streams.setdefault((body["actor"], body["env_index"]), []).append(body)
    assert len(streams) == 4  # 2 actors x 2 envs
    for chunks in streams.values():
        for before, after in zip(chunks, chunks[1:]):
            steps = before["rewards"]["shape"][0]
            ended = before["terminated"]["data"][-1] or before["truncated"]["data"][-1]
            if ended:
                assert after["episode"] == before["episode"] + 1 and after["t0"] == 0
            else:
                assert after["episode"] == before["episode"] and after["t0"] == before["t0"] + steps
                obs_bytes = len(before["obs"]["data"]) // (steps + 1)
                assert after["obs"]["data"][:obs_bytes] == before["obs"]["data"][-obs_bytes:]

    # The run folder holds the resolved config, checkpoints and a summary; inspect agrees.
    assert (run_dir / "config.toml").exists()
    assert json.loads((run_dir / "checkpoints" / "latest-policy.json").read_text())["checkpoint"]
    inspected = run_zforce("inspect", str(run_dir / "log-000.mcap"), "--json")
    data = json.loads(inspected.stdout)
    assert data["truncated"] is False
    assert data["actors"]["a0.0"]["missing_seq"] == []
    assert data["channels"]["zforce/debug/traj/a0.0"] == summary["actors"]["a0.0"]["chunks"]
    assert "zforce/debug/weights/policy" in data["channels"]
    assert data["config"]["name"] == "debug"


def test_killed_actor_is_restarted_and_run_completes(tmp_path):
    run_dir = tmp_path / "run"
    log_path = tmp_path / "launch.log"
    launcher = start_zforce("launch", "debug", "--run-dir", str(run_dir), "--env-steps", str(MID_RUN_BUDGET),
                            log_path=log_path)
    try:
        pid = wait_for(lambda: pid_of(log_path.read_text(), "a0.0"), 60, "actor a0.0 to start")
        wait_for(lambda: "env steps" in log_path.read_text() and
                 any(int(n.replace(",", "")) > 0 for n in
                     re.findall(r"learner received ([\d,]+)", log_path.read_text())),
                 60, "the learner to receive data")
        assert launcher.poll() is None, "the run ended before the actor was killed: raise MID_RUN_BUDGET"
        os.kill(pid, signal.SIGKILL)
        assert launcher.wait(180) == 0, log_path.read_text()
    finally:
        kill_group(launcher) if launcher.poll() is None else None
    text = log_path.read_text()
    assert "a0.0 died (exit -9); restarting slot 0" in text
    summary = check_every_chunk_accounted(run_dir, [ledger(run_dir)])
    assert "a0.1" in summary["actors"] and summary["actors"]["a0.1"]["chunks"] > 0
    assert launcher_summary(run_dir)["restarts"] == {"actors": {"0": 1}, "learner": 0, "recorder": 0}


def test_garbage_on_trajectory_topic_is_rejected_and_training_goes_on(tmp_path):
    run_dir = tmp_path / "run"
    port = free_port()
    log_path = tmp_path / "launch.log"
    launcher = start_zforce("launch", "debug", "--run-dir", str(run_dir), "--env-steps", str(MID_RUN_BUDGET),
                            "--set", f"launch.port={port}", log_path=log_path)
    bus = None
    try:
        wait_for(lambda: "weights v" in log_path.read_text(), 60, "the run to start")
        bus = Bus(BusConfig(connect=[f"tcp/127.0.0.1:{port}"]), "debug")
        time.sleep(1.0)
        evil = bus.publisher(bus.topics.traj("evil"))
        payloads = [b"", b"\x00garbage", os.urandom(300),
                    msgpack.packb({"v": 1, "kind": "traj", "actor": "evil", "seq": 0}),
                    msgpack.packb({"v": 1, "kind": "stats", "role": "x", "id": "y", "metrics": {}, "time_ns": 1})]
        assert launcher.poll() is None, "the run ended before the garbage was sent: raise MID_RUN_BUDGET"
        for payload in payloads * 4:
            evil.put(payload)
        assert launcher.wait(180) == 0, log_path.read_text()
    finally:
        if bus is not None:
            bus.close()
        kill_group(launcher) if launcher.poll() is None else None
    book = ledger(run_dir)
    assert sum(book["rejected"].values()) == len(payloads) * 4, book["rejected"]
    assert {"malformed", "missing_field", "wrong_kind"} <= set(book["rejected"])
    assert "evil" not in book["actors"]
    assert book["counts"]["consumed_steps"] >= MID_RUN_BUDGET
    check_every_chunk_accounted(run_dir, [book])
    assert summarize(run_dir)["undecodable"] >= 4  # the recorder kept the garbage, as received


def test_truncated_log_reads_up_to_the_cut(debug_run, tmp_path):
    run_dir, _ = debug_run
    whole = (run_dir / "log-000.mcap").read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(whole[: len(whole) * 2 // 3])
    result = run_zforce("inspect", str(cut), "--json")
    assert result.returncode == 0, result.stderr
    data = json.loads(result.stdout)
    full = summarize(run_dir / "log-000.mcap")
    assert data["truncated"] is True
    assert 0 < data["messages"] < full["messages"]
    for actor, info in data["actors"].items():  # what survives is a gap-free prefix
        assert info["missing_seq"] == [] and info["first_seq"] == 0
    text = run_zforce("inspect", str(cut)).stdout
    assert "truncated: YES" in text


def test_learner_killed_and_resumed_continues_from_its_checkpoint(tmp_path):
    run_dir = tmp_path / "run"
    log_path = tmp_path / "launch.log"
    # No restarts allowed: the learner's death ends this launch, and a second one resumes it.
    launcher = start_unbounded_debug(run_dir, log_path, "--set", "launch.max_restarts=0")
    try:
        pid = wait_for(lambda: pid_of(log_path.read_text(), "learner"), 60, "the learner to start")
        checkpoints = run_dir / "checkpoints"
        wait_for(lambda: len(list(checkpoints.glob("policy-v*.json"))) >= 2, 90, "two checkpoints")
        os.kill(pid, signal.SIGKILL)
        assert launcher.wait(120) == 1  # the learner died with no restart left: the budget is out of reach
    finally:
        kill_group(launcher) if launcher.poll() is None else None
    assert "the learner died (exit -9) and its restarts are exhausted" in log_path.read_text()
    assert launcher_summary(run_dir)["exit_code"] == 1
    saved = json.loads((checkpoints / "latest-policy.json").read_text())["checkpoint"]
    saved_version = json.loads((checkpoints / saved).read_text())["version"]
    received_before = json.loads((checkpoints / saved).read_text())["received_steps"]

    result = run_zforce("launch", "debug", "--run-dir", str(run_dir), "--resume",
                        "--env-steps", str(received_before + 2000))
    assert result.returncode == 0, result.stdout + result.stderr
    book = ledger(run_dir, f"learner-ledger-resumed-{saved_version}.json")
    assert book["resumed_from"] == saved_version
    assert book["version"] > saved_version
    def versions(path):
        return [msgpack.unpackb(m.payload)["version"] for m in read_log(path, topics=["zforce/*/weights/policy"])]
    before, after = versions(run_dir / "log-000.mcap"), versions(run_dir / "log-001.mcap")
    assert after[-1] == book["version"]
    # No version published twice: the resumed learner went on above every version the killed one used.
    assert after[0] > max(before) >= saved_version
    assert before + after == sorted(set(before + after))
    # The second launch's actors are new incarnations: (actor, seq) stays unique in the run.
    summary = summarize(run_dir)
    assert {"a0.0", "a1.0", "a0.1", "a1.1"} <= set(summary["actors"])
    assert all(info["duplicate_seq"] == [] for info in summary["actors"].values())
    # The killed learner's outcomes outlived it (its journal): with the resumed one's, every
    # (actor, seq) in the log is in the ledger, which says which incarnation booked what.
    check_every_chunk_accounted(run_dir, [book])
    killed, resumed = book["incarnations"]
    assert killed["resumed_from"] is None and killed["kept"] > 0 and resumed["resumed_from"] == saved_version


def test_recorder_killed_mid_run_leaves_a_log_readable_up_to_the_cut(tmp_path):
    run_dir = tmp_path / "run"
    log_path = tmp_path / "launch.log"
    launcher = start_unbounded_debug(run_dir, log_path, "--set", "recorder.flush_interval_s=0.2")
    try:
        pid = wait_for(lambda: pid_of(log_path.read_text(), "recorder"), 60, "the recorder to start")
        wait_for(lambda: (run_dir / "log-000.mcap").exists()
                 and (run_dir / "log-000.mcap").stat().st_size > 50_000, 90, "the log to grow")
        os.kill(pid, signal.SIGKILL)
        # A dead recorder is restarted (its log goes on in the next file), and the run goes on.
        wait_for(lambda: len(pids_of(log_path.read_text(), "recorder")) == 2, 60, "the recorder's restart")
        wait_for(lambda: (run_dir / "log-001.mcap").exists(), 60, "the restarted recorder's file")
        # Stop only once the learner has trained: a launch that trained nothing exits 1, rightly
        # (the kill can land within the first second, before the first update).
        wait_for(lambda: re.search(r"updates [1-9]", log_path.read_text()), 90, "an update")
        assert launcher.poll() is None, log_path.read_text()
        assert stop(launcher, 120) == 0, log_path.read_text()
    finally:
        kill_group(launcher) if launcher.poll() is None else None
    result = run_zforce("inspect", str(run_dir / "log-000.mcap"), "--json")
    assert result.returncode == 0, result.stderr
    data = json.loads(result.stdout)
    assert data["truncated"] is True
    assert data["kinds"]["traj"] > 0
    for actor, info in data["actors"].items():
        assert info["missing_seq"] == [] and info["first_seq"] == 0, (actor, info)


def test_ctrl_c_stops_in_order_and_loses_nothing(tmp_path):
    run_dir = tmp_path / "run"
    log_path = tmp_path / "launch.log"
    launcher = start_unbounded_debug(run_dir, log_path)
    try:
        wait_for(lambda: re.search(r"weights v([1-9]\d*)", log_path.read_text()), 90, "a few updates")
        os.kill(launcher.pid, signal.SIGINT)  # what a terminal's Ctrl-C sends to the launcher
        assert launcher.wait(120) == 0, log_path.read_text()
    finally:
        kill_group(launcher) if launcher.poll() is None else None
    text = log_path.read_text()
    assert "stopping (actors, then learner, then recorder)" in text and "signal SIGINT" in text
    book = ledger(run_dir)
    check_every_chunk_accounted(run_dir, [book])
    exit_codes = json.loads((run_dir / "summary.json").read_text())["exit_codes"]
    assert set(exit_codes.values()) == {0}, exit_codes
    latest = json.loads((run_dir / "checkpoints" / "latest-policy.json").read_text())["checkpoint"]
    assert json.loads((run_dir / "checkpoints" / latest).read_text())["version"] == book["version"]
