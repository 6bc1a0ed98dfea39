"""Shared test helpers: run the real CLI in subprocesses, read back what a run left, and an
in-memory stand-in for the bus that an ``Actor`` runs on in one process."""

from __future__ import annotations

import collections
import json
import os
import re
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import msgpack

from zforce.common.bus import Received
from zforce.common.protocol import Weights, encode
from zforce.common.recording import read_log
from zforce.common.topics import Topics

REPO = Path(__file__).resolve().parent.parent

# Env steps for a debug run that a test breaks (kill -9, SIGSTOP, garbage) while it goes on: long
# enough to outlast the test's waits on a fast machine, where the debug preset makes about 9,000
# env steps/s (a 2-core AVX-512 VM, 2026-12-24: an 8,000-step run had ended before its kill).
MID_RUN_BUDGET = 40_000


def zforce_cmd(*args: str) -> list[str]:
    return [sys.executable, "-m", "zforce.deploy.cli", *args]


def run_zforce(*args: str, timeout: float = 180) -> subprocess.CompletedProcess:
    return subprocess.run(zforce_cmd(*args), cwd=REPO, capture_output=True, text=True, timeout=timeout)


def start_zforce(*args: str, log_path: Path) -> subprocess.Popen:
    """Start a zforce command in its own process group, output to ``log_path``."""
    out = open(log_path, "w")
    return subprocess.Popen(zforce_cmd(*args), cwd=REPO, stdout=out, stderr=subprocess.STDOUT,
                            start_new_session=True)


def stop(process: subprocess.Popen, timeout: float = 60) -> int:
    """SIGINT a process group, then SIGKILL it if it is still there after ``timeout``."""
    if process.poll() is None:
        try:
            os.killpg(process.pid, signal.SIGINT)
            return process.wait(timeout)
        except subprocess.TimeoutExpired:
            os.killpg(process.pid, signal.SIGKILL)
            process.wait()
        except ProcessLookupError:
            pass
    return process.wait()


def kill_group(process: subprocess.Popen) -> None:
    try:
        os.killpg(process.pid, signal.SIGKILL)
    except ProcessLookupError:
        pass
    process.wait()


def gone(pid: int) -> bool:
    """The process has exited (a zombie its parent has not reaped yet counts as gone)."""
    try:
        with open(f"/proc/{pid}/stat") as stat:
            return stat.read().rsplit(")", 1)[1].split()[0] == "Z"
    except FileNotFoundError:
        return True


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_for(predicate, timeout: float, what: str, interval: float = 0.2):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(interval)
    raise AssertionError(f"timed out after {timeout:.0f} s waiting for {what}")


def pid_of(log_text: str, name: str) -> int | None:
    match = re.search(rf"started {re.escape(name)} \(pid (\d+)\)", log_text)
    return int(match.group(1)) if match else None


def traj_chunks(path) -> list[dict]:
    """Every trajectory payload in a log, decoded to its msgpack map."""
    out = []
    for message in read_log(path, topics=["zforce/*/traj/**"]):
        try:
            body = msgpack.unpackb(message.payload, raw=False)
        except Exception:
            continue
        if isinstance(body, dict) and body.get("kind") == "traj":
            out.append(body)
    return out


def final_actor_stats(path) -> dict[str, dict]:
    """The last stats message of each actor incarnation that said it was final."""
    out = {}
    for message in read_log(path, topics=["zforce/*/stats/actor/*"]):
        body = msgpack.unpackb(message.payload, raw=False)
        if body["metrics"].get("actor/final"):
            out[body["id"]] = body["metrics"]
    return out


def ledger(run_dir: Path, name: str = "learner-ledger.json") -> dict:
    return json.loads((run_dir / name).read_text())


def pids_of(log_text: str, name: str) -> list[int]:
    """Every pid a launcher log says it started ``name`` with, oldest first (restarts append)."""
    return [int(p) for p in re.findall(rf"started {re.escape(name)} \(pid (\d+)\)", log_text)]


def instance_of(log_text: str, role: str) -> str | None:
    """The ``--instance`` id the launcher gave its newest ``role`` ("learner", "recorder")."""
    found = re.findall(rf"starting the {role} as instance (\S+)", log_text)
    return found[-1] if found else None


def learner_outcomes(run_dir: Path) -> dict[str, set]:
    """Every (actor, seq) the learner's ledgers (``learner-ledger*.json``, the union over its
    incarnations) give an outcome, as {actor: {seq, ...}}."""
    outcomes: dict[str, set] = {}
    for path in sorted(Path(run_dir).glob("learner-ledger*.json")):
        for actor, entries in json.loads(path.read_text())["actors"].items():
            for seqs in entries.values():
                outcomes.setdefault(actor, set()).update(seqs)
    return outcomes


def check_every_chunk_accounted(run_dir: Path, ledgers: list[dict] | None = None,
                                allow_truncated: bool = False) -> dict:
    """Every (actor, seq) an actor published is in the MCAP log and has an outcome in a learner
    ledger (``ledgers``, or the union of the run's ``learner-ledger*.json``): nothing lost
    between the two. ``allow_truncated``: a recorder was killed, so one file lacks its footer."""
    from zforce.common.recording import summarize

    summary = summarize(run_dir)
    if not allow_truncated:
        assert not summary["truncated"]
    finals = final_actor_stats(run_dir)
    if ledgers is None:
        outcomes = learner_outcomes(run_dir)
    else:
        outcomes = {}
        for book in ledgers:
            for actor, entries in book["actors"].items():
                for seqs in entries.values():
                    outcomes.setdefault(actor, set()).update(seqs)
    for actor, info in summary["actors"].items():
        assert info["missing_seq"] == [] and info["duplicate_seq"] == [], (actor, info)
        if actor in finals:  # a clean exit: it said how many chunks it published
            assert info["chunks"] == finals[actor]["actor/chunks_published"], actor
        assert outcomes.get(actor, set()) == set(range(info["first_seq"], info["last_seq"] + 1)), actor
    assert set(outcomes) <= set(summary["actors"]), set(outcomes) - set(summary["actors"])
    return summary


def launcher_summary(run_dir: Path) -> dict:
    return json.loads((Path(run_dir) / "summary.json").read_text())


# ---------------------------------------------------------- an Actor's bus, in memory
class MemorySubscription:
    def __init__(self):
        self.queue: collections.deque = collections.deque()

    def drain(self, limit: int = 1 << 30):
        while self.queue:
            yield self.queue.popleft()


class MemoryPublisher:
    def __init__(self, sent: list):
        self.sent = sent

    def put(self, payload: bytes) -> bytes:
        self.sent.append(payload)
        return b"\0" * 8  # the time-stamp attachment it went out with


class ActorBus:
    """Just what ``Actor`` uses of ``Bus``, in memory: one weights reply to every query, the
    subscriptions by key (``queue`` them by hand), every put captured in ``sent`` by key."""

    def __init__(self, first: Weights):
        self.topics = Topics("t")
        self.first = first
        self.subscriptions: dict[str, MemorySubscription] = {}
        self.sent: dict[str, list] = collections.defaultdict(list)

    def query(self, key, timeout_s=1.0):
        return [Received(key, encode(self.first), time.time_ns(), time.time_ns())]

    def subscribe(self, key, capacity=1024, ring=False, recover=False):
        return self.subscriptions.setdefault(key, MemorySubscription())

    def subscribe_dropping(self, key, capacity=16):   # the learner's hold (actors/hold.py)
        return self.subscriptions.setdefault(key, MemorySubscription())

    def publisher(self, key, reliable=True):
        return MemoryPublisher(self.sent[key])

    def serve_many(self, key, replies):
        self.served = (key, replies)
