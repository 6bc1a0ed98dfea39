"""The learner's ledger outlives it (journals), identity checks at the intake, resume with no
checkpoint yet, and write errors that end the learner with exit code 3."""

from __future__ import annotations

import errno
import json
import os
import shutil
import signal
import subprocess

import msgpack
import numpy as np
import pytest

from zforce.common.config import RunConfig, from_dict
from zforce.common.recording import read_log
from zforce.common.protocol import EpisodeSummary, ProtocolError, encode
from zforce.common.weights import load_checkpoint, note_published
from zforce.common.protocol import check_episode
from zforce.learner.intake import Intake, Ledger
from zforce.learner.journal import Journal, WriteFailed, journal_paths, merge_journals, read_journal
from zforce.learner.learner import PPOMethod
from zforce.learner.shell import open_method, write_checkpoint, write_ledger
from tests.helpers import free_port, kill_group, start_zforce, wait_for
from tests.test_learner import SPEC, make_chunk

pytestmark = pytest.mark.timeout(300)

CONFIG = {"env": {"id": "Reacher-v5"}, "ppo": {"batch_steps": 100, "minibatch_size": 50, "epochs": 1}}


def reacher_chunk(learner, seq, actor="a0.0"):
    obs_dim, act_dim = learner.spec.obs_shape[0], learner.spec.act_shape[0]
    chunk = make_chunk(seq, steps=25, actor=actor, version=learner.version)
    chunk.env_id = "Reacher-v5"
    chunk.obs = np.random.default_rng(seq).normal(size=(26, obs_dim)).astype(np.float32)
    chunk.actions = np.zeros((25, act_dim), np.float32)
    return chunk


def feed(learner, seqs, actor="a0.0"):
    for seq in seqs:
        learner.intake.offer(encode(reacher_chunk(learner, seq, actor)), learner.version,
                             key=f"zforce/test/traj/{actor}")


def test_journal_is_read_back_and_a_line_cut_by_a_kill_is_skipped(tmp_path):
    ledger = Ledger()
    journal = Journal(tmp_path, "7", resumed_from=None)
    for seq, outcome in [(0, "consumed"), (1, "stale"), (2, "overflow")]:
        ledger.mark(make_chunk(seq), outcome)
    assert journal.write(ledger) == 3 and journal.write(ledger) == 0  # nothing new: no line
    ledger.mark(make_chunk(0, actor="a1.0"), "pending")
    journal.write(ledger)
    journal.sync()
    with open(journal.path, "a") as f:
        f.write('{"outcomes": {"a0.0": {"consumed": [9')  # the kill came mid-line
    header, outcomes = read_journal(journal.path)
    assert header["instance"] == "7" and header["damaged_lines"] == 1
    assert outcomes == {"a0.0": {0: "consumed", 1: "stale", 2: "overflow"}, "a1.0": {0: "pending"}}
    assert journal_paths(tmp_path) == [journal.path]


def test_a_resumed_learners_ledger_holds_the_killed_ones_outcomes(tmp_path):
    config = from_dict(RunConfig, CONFIG)
    first = open_method(PPOMethod, config, tmp_path)
    journal = Journal(tmp_path, "0", first.resumed_from)
    feed(first, range(4))
    assert first.step() is not None  # seqs 0-3 consumed
    write_checkpoint(first, tmp_path / "checkpoints", keep=3, journal=journal)
    feed(first, range(4, 8))
    assert first.step() is not None  # seqs 4-7 consumed after the checkpoint ...
    feed(first, [8])
    journal.write(first.ledger)      # ... and journaled; then kill -9: no ledger file, no close
    assert not list(tmp_path.glob("learner-ledger*.json"))

    resumed = open_method(PPOMethod, config, tmp_path, resume=True)
    assert resumed.resumed_from == 1 and resumed.last_seq() == {"a0.0": 3}
    journal2 = Journal(tmp_path, "1", resumed.resumed_from)
    # What the log gives it again above last_seq (4-8), and new data: booked by it.
    feed(resumed, range(4, 12))
    assert resumed.step() is not None
    resumed.finish(lambda: 0)
    write_checkpoint(resumed, tmp_path / "checkpoints", keep=3, journal=journal2)
    journal2.close()
    path = write_ledger(resumed, tmp_path, resumed=True)
    assert path.name == "learner-ledger-resumed-1.json"
    book = json.loads(path.read_text())
    outcomes = book["actors"]["a0.0"]
    assert sorted(s for seqs in outcomes.values() for s in seqs) == list(range(12))  # each once
    assert outcomes["consumed"][:4] == [0, 1, 2, 3]
    first_source, second_source = book["incarnations"]
    assert first_source["booked"] == 8 and first_source["kept"] == 4 and first_source["superseded"] == 4
    assert second_source["kept"] == 8 and book["resumed_from"] == 1
    # A second resume carries last_seq on for actors it saw nothing of: a0.0's resolved seqs stay resolved.
    assert open_method(PPOMethod, config, tmp_path, resume=True).last_seq()["a0.0"] >= 3


def test_a_chunk_the_checkpoint_had_not_received_yet_is_re_read_on_resume(tmp_path):
    """The checkpoint came while seq 2 was still on its way (3 had come and was consumed): the
    resumed learner takes seq 2 from the log; what was consumed on both sides of it is not taken again."""
    from zforce.common.recording import RunLog

    config = from_dict(RunConfig, CONFIG)
    first = open_method(PPOMethod, config, tmp_path)
    log = RunLog(tmp_path)
    for seq in range(6):
        log.write(f"zforce/{config.name}/traj/a0.0", encode(reacher_chunk(first, seq)), log_time_ns=seq + 1,
                  publish_time_ns=seq + 1)
    log.close()
    feed(first, [0, 1, 3, 4])
    assert first.step() is not None  # 0, 1, 3, 4 consumed: 100 steps
    write_checkpoint(first, tmp_path / "checkpoints", keep=3)

    resumed = open_method(PPOMethod, config, tmp_path, resume=True)
    assert resumed.last_seq() == {"a0.0": 1}
    assert resumed.intake.counts["recovered_from_log"] == 2
    assert [c.seq for c in resumed.intake.queue] == [2, 5]
    # A copy of a chunk consumed above the gap is a duplicate; taking the gap's closes it.
    feed(resumed, [3])
    assert resumed.intake.rejected == {"duplicate": 1}
    assert resumed.step(idle_s=100.0) is not None
    assert resumed.last_seq() == {"a0.0": 5}


def test_merge_prefers_the_later_incarnation(tmp_path):
    for instance, outcome in (("0", "consumed"), ("1", "stale")):
        ledger, journal = Ledger(), Journal(tmp_path, instance, None)
        ledger.mark(make_chunk(5), outcome)
        journal.write(ledger)
        journal.close()
    actors, sources = merge_journals(journal_paths(tmp_path))
    assert actors["a0.0"]["stale"] == [5] and actors["a0.0"]["consumed"] == []
    assert [s["superseded"] for s in sources] == [1, 0]


def test_forged_chunk_is_impersonation_and_cannot_make_the_real_one_a_duplicate():
    intake = Intake(SPEC, max_policy_lag=1, capacity_steps=100)
    forged = encode(make_chunk(0, actor="a0.0"))
    assert intake.offer(forged, 0, key="zforce/r/traj/evil") is None
    assert intake.rejected == {"impersonation": 1}
    assert intake.offer(encode(make_chunk(0, actor="a0.0")), 0, key="zforce/r/traj/a0.0") is not None
    assert intake.offer(encode(make_chunk(1)), 0, key="zforce/r/traj/a0.0",
                        attachment_error="missing_attachment") is None
    assert intake.offer(encode(make_chunk(1)), 0, key="zforce/r/traj/a0.0/x") is None  # a key beneath another's
    assert intake.rejected == {"impersonation": 2, "missing_attachment": 1}
    assert intake.received_chunks == 1 and intake.ledger.seen == {"a0.0": {0}}


def test_episode_summaries_are_checked():
    good = EpisodeSummary(actor="e0.0", env_index=0, episode=0, episode_return=1.0, length=50,
                          behaviour="imitate", policy_version=3, env_id="Reacher-v5")
    assert check_episode(encode(good), "zforce/r/episodes/e0.0").policy_version == 3
    for payload, key, error, reason in [
            (encode(good), "zforce/r/episodes/evil", "", "impersonation"),
            (encode(good), "zforce/r/episodes/e0.0", "bad_attachment", "bad_attachment"),
            (encode(make_chunk(0, actor="e0.0")), "zforce/r/episodes/e0.0", "", "wrong_kind"),
            (b"\x00junk", "zforce/r/episodes/e0.0", "", "malformed")]:
        with pytest.raises(ProtocolError) as raised:
            check_episode(payload, key, error)
        assert raised.value.reason == reason


def test_resume_before_the_first_checkpoint_starts_over_above_the_published_versions(tmp_path):
    config = from_dict(RunConfig, CONFIG)
    with pytest.raises(SystemExit, match="--resume: no checkpoint in .* no trace of an earlier learner"):
        open_method(PPOMethod, config, tmp_path, resume=True)
    # The learner before started (its journal) and published versions 0-2, then died.
    Journal(tmp_path, "0", None).close()
    note_published(tmp_path / "checkpoints", "policy", 2)
    resumed = open_method(PPOMethod, config, tmp_path, resume=True)
    assert resumed.version == 3 and resumed.updates == 0 and resumed.resumed_from is None
    assert [resumed.intake.behind(3, v) for v in (0, 1, 2, 3)] == [0, 0, 0, 0]  # all stand for update 0


def test_a_checkpoint_that_cannot_be_written_names_the_file(tmp_path, monkeypatch):
    import zforce.learner.shell as shell

    def full_disk(directory, *args, **kwargs):
        raise OSError(errno.ENOSPC, "No space left on device", str(directory / "policy-v000000.safetensors.tmp"))

    monkeypatch.setattr(shell, "save_checkpoint", full_disk)
    method = open_method(PPOMethod, from_dict(RunConfig, CONFIG), tmp_path)
    with pytest.raises(WriteFailed, match=r"cannot write .*policy-v000000.safetensors.tmp: No space left on device"):
        write_checkpoint(method, tmp_path / "checkpoints", keep=3)


@pytest.mark.skipif(os.geteuid() != 0 or shutil.which("mount") is None, reason="needs root to mount a tmpfs")
def test_full_disk_ends_the_learner_with_exit_3_and_keeps_the_last_checkpoint(tmp_path):
    disk = tmp_path / "disk"
    disk.mkdir()
    mounted = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=2m", "tmpfs", str(disk)], capture_output=True)
    if mounted.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs: {mounted.stderr!r}")
    run_dir = disk / "run"
    process = None
    try:
        for attempt in ("clean", "full"):
            log_path = tmp_path / f"learner-{attempt}.log"
            process = start_zforce("learner", "debug", "--run-dir", str(run_dir), "--listen",
                                   f"tcp/127.0.0.1:{free_port()}", *(["--resume"] if attempt == "full" else []),
                                   log_path=log_path)
            wait_for(lambda: "learner up" in log_path.read_text(), 90, "the learner to start")
            if attempt == "full":
                with open(disk / "filler", "wb", buffering=0) as f:  # fill the disk up
                    with pytest.raises(OSError) as full:
                        while True:
                            f.write(b"\0" * 4096)
                    assert full.value.errno == errno.ENOSPC
            os.kill(process.pid, signal.SIGINT)
            code = process.wait(90)
            text = log_path.read_text()
            if attempt == "clean":
                assert code == 0, text
                assert load_checkpoint(run_dir / "checkpoints", "policy")[0]["version"] == 0
            else:
                assert code == 3, text
                assert "Traceback" not in text
                [line] = [line for line in text.splitlines() if "cannot write" in line]
                assert f"{run_dir}/checkpoints/policy-v000001.safetensors" in line, line
                assert "No space left on device" in line, line
        meta, _ = load_checkpoint(run_dir / "checkpoints", "policy")  # the one before is intact
        assert meta["version"] == 0
    finally:
        if process is not None and process.poll() is None:
            kill_group(process)
        subprocess.run(["umount", "-l", str(disk)], capture_output=True)


def test_chunks_re_read_from_the_log_pass_the_identity_check(tmp_path):
    from zforce.common.recording import RunLog

    config = from_dict(RunConfig, CONFIG)
    scratch = open_method(PPOMethod, config, tmp_path / "scratch")
    log = RunLog(tmp_path)
    for seq, key in [(0, "zforce/default/traj/evil"), (0, "zforce/default/traj/a0.0"), (1, "zforce/default/traj/a0.0")]:
        log.write(key.replace("default", config.name), encode(reacher_chunk(scratch, seq)), log_time_ns=seq + 1,
                  publish_time_ns=seq + 1)
    log.close()
    Journal(tmp_path, "0", None).close()  # a learner ran here and died before its first checkpoint
    resumed = open_method(PPOMethod, config, tmp_path, resume=True)
    assert resumed.intake.rejected == {"impersonation": 1}  # the forged copy came first and was refused
    assert resumed.intake.counts["recovered_from_log"] == 2 and resumed.intake.ledger.seen == {"a0.0": {0, 1}}


def test_launch_resume_after_a_learner_killed_before_its_first_checkpoint(tmp_path):
    from tests.helpers import run_zforce
    from tests.test_e2e import check_every_chunk_accounted

    run_dir, log_path = tmp_path / "run", tmp_path / "learner.log"
    learner = start_zforce("learner", "debug", "--run-dir", str(run_dir), "--listen", f"tcp/127.0.0.1:{free_port()}",
                           log_path=log_path)
    try:  # no actors: it publishes version 0 and never checkpoints
        wait_for(lambda: "learner up" in log_path.read_text(), 90, "the learner to start")
        os.kill(learner.pid, signal.SIGKILL)
        learner.wait(30)
    finally:
        kill_group(learner) if learner.poll() is None else None
    assert not (run_dir / "checkpoints" / "latest-policy.json").exists()
    result = run_zforce("launch", "debug", "--run-dir", str(run_dir), "--resume", "--env-steps", "2000")
    assert result.returncode == 0, result.stdout + result.stderr
    book = json.loads((run_dir / "learner-ledger-resumed-none.json").read_text())
    assert book["resumed_from"] is None and book["counts"]["consumed_steps"] >= 2000
    assert [s["resumed_from"] for s in book["incarnations"]] == [None, None]
    check_every_chunk_accounted(run_dir, [book])
    weights = [msgpack.unpackb(m.payload)["version"] for m in read_log(run_dir, topics=["zforce/*/weights/policy"])]
    # Above the killed learner's version 0 (the first put goes out before the recorder is there).
    assert weights[0] >= 1 and weights == sorted(set(weights))
    assert "resumed with no checkpoint: initial weights as version 1" in (run_dir / "logs" / "learner.log").read_text()
