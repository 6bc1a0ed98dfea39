"""Shared test helpers: run the real CLI in subprocesses, read back what a run left."""

from __future__ import annotations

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

from zforce.common.recording import read_log

REPO = Path(__file__).resolve().parent.parent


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
