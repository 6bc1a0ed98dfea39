"""A run spread over two "hosts": two network namespaces joined by a veth pair.

Host A (10.231.X.1) runs the router, the learner and the recorder; host B (10.231.X.2) runs one
actor that reaches them only through the router, as a user with two machines would run it:

    A$ zforce router --listen tcp/10.231.X.1:7447
    A$ zforce learner debug --connect tcp/10.231.X.1:7447 --run-dir D
    A$ zforce record  debug --connect tcp/10.231.X.1:7447 --run-dir D
    B$ zforce actor   debug --connect tcp/10.231.X.1:7447 --name b0.0

The addresses exist only inside the namespaces this test creates, and every process runs in
one of them; the namespaces and every process are removed in ``finally``. Skipped where the
test may not create network namespaces (not root, or a container without CAP_SYS_ADMIN).
"""

from __future__ import annotations

import os
import random
import secrets
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import msgpack
import pytest

from zforce.common.recording import read_log, summarize
from tests.helpers import REPO, final_actor_stats, ledger, wait_for

pytestmark = pytest.mark.timeout(240)

PORT = 7447


def ip(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    result = subprocess.run(["ip", *args], capture_output=True, text=True, timeout=30)
    if check and result.returncode != 0:
        raise RuntimeError(f"ip {' '.join(args)}: {result.stderr.strip()}")
    return result


class Hosts:
    """Two namespaces A and B with a veth pair 10.231.X.1/24 <-> 10.231.X.2/24."""

    def __init__(self):
        suffix = secrets.token_hex(3)
        self.ns = {"A": f"zfa-{suffix}", "B": f"zfb-{suffix}"}
        self.dev = {"A": f"zva{suffix}", "B": f"zvb{suffix}"}  # <= 15 characters
        subnet = random.randrange(0, 256)
        self.addr = {"A": f"10.231.{subnet}.1", "B": f"10.231.{subnet}.2"}
        self.created: list[str] = []

    def create(self) -> None:
        for host in ("A", "B"):
            ip("netns", "add", self.ns[host])
            self.created.append(self.ns[host])
        # Created inside the namespaces: the pair never appears in the test's own namespace.
        ip("link", "add", self.dev["A"], "netns", self.ns["A"], "type", "veth",
           "peer", "name", self.dev["B"], "netns", self.ns["B"])
        for host in ("A", "B"):
            ns = self.ns[host]
            ip("-n", ns, "link", "set", "lo", "up")
            ip("-n", ns, "addr", "add", f"{self.addr[host]}/24", "dev", self.dev[host])
            ip("-n", ns, "link", "set", self.dev[host], "up")

    def destroy(self) -> None:
        for ns in reversed(self.created):
            ip("netns", "del", ns, check=False)  # deleting a namespace deletes its veth end
        self.created.clear()

    def exec(self, host: str, *args: str) -> subprocess.CompletedProcess:
        return subprocess.run(["ip", "netns", "exec", self.ns[host], *args], capture_output=True,
                              text=True, timeout=30)


class Processes:
    """Processes started inside a namespace, each in its own process group."""

    def __init__(self, hosts: Hosts, logs: Path):
        self.hosts, self.logs = hosts, logs
        self.started: dict[str, tuple[subprocess.Popen, Path]] = {}

    def start(self, host: str, name: str, *args: str) -> subprocess.Popen:
        log_path = self.logs / f"{name}.log"
        with open(log_path, "w") as out:
            # `ip netns exec` execs the command: the pid (and process group) is python's own.
            process = subprocess.Popen(
                ["ip", "netns", "exec", self.hosts.ns[host], sys.executable, "-m", "zforce.deploy.cli", *args],
                cwd=REPO, stdout=out, stderr=subprocess.STDOUT, start_new_session=True,
                env=dict(os.environ, PYTHONUNBUFFERED="1"))
        self.started[name] = (process, log_path)
        return process

    def text(self, name: str) -> str:
        return self.started[name][1].read_text()

    def wait_line(self, name: str, needle: str, timeout: float = 90) -> None:
        process, _ = self.started[name]

        def ready():
            if process.poll() is not None:
                raise AssertionError(f"{name} exited with {process.returncode}:\n{self.text(name)[-3000:]}")
            return needle in self.text(name)

        wait_for(ready, timeout, f"{needle!r} from {name}")

    def stop(self, name: str, timeout: float = 60) -> int:
        process, _ = self.started[name]
        if process.poll() is None:
            os.killpg(process.pid, signal.SIGINT)
            try:
                process.wait(timeout)
            except subprocess.TimeoutExpired:
                self.kill(name)
        return process.returncode

    def kill(self, name: str) -> None:
        process, _ = self.started[name]
        try:
            os.killpg(process.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        process.wait(30)

    def kill_all(self) -> None:
        for name in self.started:
            self.kill(name)


@pytest.fixture
def hosts():
    if shutil.which("ip") is None:
        pytest.skip("no `ip` command (iproute2)")
    h = Hosts()
    try:
        ip("netns", "add", h.ns["A"])
    except RuntimeError as exc:
        pytest.skip(f"may not create network namespaces here: {exc}")
    ip("netns", "del", h.ns["A"], check=False)
    try:
        h.create()
        yield h
    finally:
        h.destroy()


LISTENER = """
import socket, sys
with socket.create_server((sys.argv[1], int(sys.argv[2]))) as server:
    server.settimeout(30)
    print("listening", flush=True)
    connection, peer = server.accept()
    connection.sendall(b"hello from A")
    connection.close()
"""
CONNECTOR = """
import socket, sys
with socket.create_connection((sys.argv[1], int(sys.argv[2])), timeout=10) as connection:
    print(connection.recv(100).decode())
"""


def test_namespaces_are_two_hosts_joined_by_the_veth(hosts):
    """Sanity of the set-up: B reaches A's address over the veth; each has its own loopback."""
    listener = subprocess.Popen(["ip", "netns", "exec", hosts.ns["A"], sys.executable, "-c", LISTENER,
                                 hosts.addr["A"], "7001"], stdout=subprocess.PIPE, text=True,
                                start_new_session=True)
    try:
        assert listener.stdout.readline().strip() == "listening"
        # Host A's listener is not on B's loopback: B has its own 127.0.0.1.
        assert hosts.exec("B", sys.executable, "-c", CONNECTOR, "127.0.0.1", "7001").returncode != 0
        reply = hosts.exec("B", sys.executable, "-c", CONNECTOR, hosts.addr["A"], "7001")
        assert reply.returncode == 0 and "hello from A" in reply.stdout, reply.stderr
    finally:
        try:
            os.killpg(listener.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        listener.wait(30)
    addresses = hosts.exec("B", "ip", "-4", "addr").stdout
    assert hosts.addr["B"] in addresses and hosts.addr["A"] not in addresses


def run_spread(hosts: Hosts, tmp_path: Path, *, learner: list[str], recorder: list[str],
               actor: list[str], actor_timeout: float = 150) -> Path:
    """Router, learner and recorder on A, one actor on B; returns the run folder once the actor
    has stopped by itself and the others have been stopped in order, all with exit 0."""
    run_dir = tmp_path / "run"
    logs = tmp_path / "logs"
    logs.mkdir()
    router = f"tcp/{hosts.addr['A']}:{PORT}"
    procs = Processes(hosts, logs)
    try:
        procs.start("A", "router", "router", "--listen", router)
        procs.wait_line("router", "zforce router listening")
        procs.start("A", "learner", "learner", "debug", "--connect", router, "--run-dir", str(run_dir), *learner)
        procs.wait_line("learner", "learner up")
        procs.start("A", "recorder", "record", "debug", "--connect", router, "--run-dir", str(run_dir), *recorder)
        procs.wait_line("recorder", "recorder up")
        process = procs.start("B", "b0.0", "actor", "debug", "--connect", router, "--name", "b0.0",
                              "--seed", "5", *actor)
        try:
            code = process.wait(actor_timeout)
        except subprocess.TimeoutExpired:
            raise AssertionError("the actor on host B did not finish:\n" + procs.text("b0.0")[-3000:])
        assert code == 0, procs.text("b0.0")[-3000:]
        assert "actor b0.0 up" in procs.text("b0.0")  # it fetched the weights across hosts
        for name in ("learner", "recorder", "router"):
            code = procs.stop(name)
            assert code == 0, f"{name} exited with {code}:\n{procs.text(name)[-3000:]}"
    finally:
        procs.kill_all()
    return run_dir


def test_actor_on_another_host_reaches_learner_and_recorder_through_the_router(hosts, tmp_path):
    """The actor on B runs in client mode: everything it sends and receives goes through the
    router. On A, the learner stays a peer (the default) and the recorder is a client, so both
    ways of joining on the router's host are covered."""
    run_dir = run_spread(hosts, tmp_path, learner=[], recorder=["--mode", "client"],
                         # One actor makes the whole PPO batch (debug: 400 steps), so it need not
                         # wait for a second actor's share at each version.
                         actor=["--mode", "client", "--set", "actor.max_env_steps=1500",
                                "--set", "actor.steps_per_version=400"])
    summary = summarize(run_dir)
    assert not summary["truncated"]
    assert set(summary["actors"]) == {"b0.0"}
    info = summary["actors"]["b0.0"]
    assert info["first_seq"] == 0 and info["missing_seq"] == [] and info["duplicate_seq"] == [], info
    assert info["steps"] >= 1500
    finals = final_actor_stats(run_dir)
    if "b0.0" in finals:
        assert finals["b0.0"]["actor/chunks_published"] == info["chunks"]
    recorded = {msgpack.unpackb(m.payload)["seq"] for m in read_log(run_dir, topics=["zforce/debug/traj/b0.0"])}
    assert recorded == set(range(info["last_seq"] + 1))

    book = ledger(run_dir)
    assert book["rejected"] == {}
    outcomes = book["actors"]["b0.0"]
    accounted = [seq for seqs in outcomes.values() for seq in seqs]
    assert len(accounted) == len(set(accounted)) and set(accounted) == recorded
    assert len(outcomes["consumed"]) > len(recorded) // 2, outcomes
    assert book["version"] >= 2
    # Weights went back to host B and the actor made data with them.
    versions = {msgpack.unpackb(m.payload)["policy_version"]
                for m in read_log(run_dir, topics=["zforce/debug/traj/b0.0"])}
    assert max(versions) >= 2, versions
    assert "zforce/debug/alive/actor/b0.0" in summary["channels"]


@pytest.mark.xfail(strict=False, raises=AssertionError, reason=(
    "zenoh 1.10 does not relay between two peers connected to the same router "
    "(eclipse-zenoh/zenoh#372): peers must mesh directly, and a peer only listens on "
    "tcp/127.0.0.1:0 (common/bus.py), which a peer on another host cannot reach; "
    "a remote process needs --mode client (or a --listen address the others can reach)"))
def test_default_peer_actor_on_another_host(hosts, tmp_path):
    run_spread(hosts, tmp_path, learner=[], recorder=[], actor_timeout=60,
               actor=["--set", "actor.max_env_steps=200", "--set", "actor.weights_timeout_s=6"])
