"""Security on the bus: certificates, the router's ACL, mutual TLS across hosts, usrpwd.

The cross-host tests reuse tests/test_multihost.py's two network namespaces (host A: router,
learner, recorder; host B: the actor, or an intruder) and skip where namespaces cannot be made.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest
import zenoh
from cryptography import x509
from cryptography.x509.oid import NameOID

from zforce.common.bus import Bus, BusOpenError, BusSecurityError, key_exposure, tls_files
from zforce.common.config import BusConfig, ConfigError, RunConfig
from zforce.common.process import drain_until_quiet
from zforce.common.protocol import Stats, decode, encode
from zforce.common.recording import read_log, summarize
from zforce.deploy.security import access_control, certificate_names, make_certs, role_rules
from tests.helpers import (REPO, free_port, instance_of, launcher_summary, run_zforce, start_zforce, stop,
                           wait_for)
from tests.test_multihost import PORT, Processes, hosts  # noqa: F401  (hosts is the namespace fixture)

pytestmark = pytest.mark.timeout(240)


# ------------------------------------------------------------------------------- certificates
def test_certs_make_a_ca_and_one_certificate_per_role(tmp_path):
    out = tmp_path / "certs"
    result = run_zforce("certs", "--out", str(out), "--hosts", "router.example,10.1.2.3", "--actors", "b0",
                        timeout=60)
    assert result.returncode == 0, result.stderr
    ca = x509.load_pem_x509_certificate((out / "ca.pem").read_bytes())
    assert ca.extensions.get_extension_for_class(x509.BasicConstraints).value.ca
    assert not list(out.glob("ca.key")), "the CA's key must not be kept"
    for role in ("router", "learner", "recorder", "actor", "actor-b0"):
        cert = x509.load_pem_x509_certificate((out / f"{role}.pem").read_bytes())
        assert cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)[0].value == role
        san = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
        assert san.get_values_for_type(x509.DNSName) == ["router.example"]
        assert [str(a) for a in san.get_values_for_type(x509.IPAddress)] == ["10.1.2.3"]
        cert.verify_directly_issued_by(ca)  # raises when the chain does not verify
        assert (out / f"{role}.key").stat().st_mode & 0o777 == 0o600
        assert tls_files(str(out), role)[1] == out / f"{role}.pem"
    assert certificate_names(out) == ["actor", "actor-b0", "learner", "recorder", "router"]
    again = run_zforce("certs", "--out", str(out), timeout=60)  # never a second CA over the first
    assert again.returncode == 2 and "ca.pem exists" in again.stderr and "Traceback" not in again.stderr


def test_bad_certificate_files_are_named_in_one_line(tmp_path):
    make_certs(tmp_path / "a")
    make_certs(tmp_path / "b")
    (tmp_path / "a" / "learner.key").unlink()
    with pytest.raises(BusSecurityError, match=r"a/learner\.key: no such file"):
        tls_files(str(tmp_path / "a"), "learner")
    (tmp_path / "a" / "recorder.pem").write_bytes((tmp_path / "b" / "recorder.pem").read_bytes())
    with pytest.raises(BusSecurityError, match=r"a/recorder\.pem: not signed by .*a/ca\.pem"):
        tls_files(str(tmp_path / "a"), "recorder")
    (tmp_path / "a" / "actor.pem").write_text("not a certificate")
    with pytest.raises(BusSecurityError, match=r"a/actor\.pem: not a PEM certificate"):
        tls_files(str(tmp_path / "a"), "actor")
    # Through the CLI: one line naming the file, no traceback, before any connection is tried.
    result = run_zforce("learner", "debug", "--tls", str(tmp_path / "a"), "--connect", "tls/127.0.0.1:9",
                        "--run-dir", str(tmp_path / "run"), timeout=60)
    assert result.returncode == 2, result.stderr
    assert "learner.key: no such file" in result.stderr and "Traceback" not in result.stderr


def test_a_key_others_can_read_is_named_unless_the_platform_provisioned_it(tmp_path, caplog):
    """World-readable: a warning; group-readable and this user's own: a warning (chmod fixes it);
    group-readable and another owner's, as Kubernetes mounts a Secret with defaultMode 0440 and
    the pod's fsGroup (deploy/k8s): no warning, since the pod user cannot change it and nobody
    outside its group reads it."""
    make_certs(tmp_path)
    key = tmp_path / "actor.key"
    for mode, warned in ((0o600, None), (0o640, "its group"), (0o644, "every user of this machine")):
        key.chmod(mode)
        caplog.clear()
        with caplog.at_level(logging.WARNING, logger="zforce.common.bus"):
            tls_files(str(tmp_path), "actor")
        messages = [r.getMessage() for r in caplog.records if "actor.key" in r.getMessage()]
        assert messages == ([f"{key} is readable by {warned} (chmod 600 it)"] if warned else []), oct(mode)
    me, root = os.getuid(), 0 if os.getuid() else 10001
    as_mounted = lambda mode, owner: os.stat_result((0o100000 | mode, 0, 0, 1, owner, 10001, 0, 0, 0, 0))  # noqa: E731
    assert key_exposure(as_mounted(0o440, root), me) == ""                   # a Secret's key, with fsGroup
    assert key_exposure(as_mounted(0o444, root), me) == "every user of this machine"  # the Secret default (0644)
    assert key_exposure(as_mounted(0o440, me), me) == "its group"
    assert key_exposure(as_mounted(0o400, me), me) == ""


def test_tls_refuses_plain_endpoints_and_peer_mode(tmp_path):
    make_certs(tmp_path / "c")
    with pytest.raises(ConfigError, match="tcp/10.0.0.1:7447.*not a TLS endpoint"):
        BusConfig(mode="client", connect=["tcp/10.0.0.1:7447"], tls_dir=str(tmp_path / "c"))
    with pytest.raises(ConfigError, match="not a peer"):
        BusConfig(mode="peer", connect=["tls/10.0.0.1:7447"], tls_dir=str(tmp_path / "c"))
    result = run_zforce("actor", "debug", "--tls", str(tmp_path / "c"), "--connect", "tcp/127.0.0.1:9", timeout=60)
    assert result.returncode == 2 and "not a TLS endpoint" in result.stderr and "Traceback" not in result.stderr
    result = run_zforce("router", "--tls", str(tmp_path / "c"), "--listen", "tcp/127.0.0.1:9", timeout=60)
    assert result.returncode == 2 and "not a TLS endpoint" in result.stderr


# ------------------------------------------------------------------------------- the ACL
def allowed(acl: dict, name: str, flow: str, message: str, key: str) -> bool:
    """Zenoh's decision for a subject with default_permission deny: some rule of its policy, for
    this flow and message, has a key expression that includes ``key`` (zenoh's own includes)."""
    subjects = {s["id"] for s in acl["subjects"] if name in s.get("cert_common_names", s.get("usernames", []))}
    rule_ids = {r for p in acl["policies"] if set(p["subjects"]) & subjects for r in p["rules"]}
    return any(zenoh.KeyExpr(k).includes(zenoh.KeyExpr(key)) for r in acl["rules"] if r["id"] in rule_ids
               and flow in r["flows"] and message in r["messages"] and r["permission"] == "allow"
               for k in r["key_exprs"])


R = "zforce/r1"
ADV_PUB = "@adv/pub/0123456789abcdef/7/_"  # an advanced publisher's internals: <key>/@adv/pub/<zid>/<eid>/_
def _ops(text: str) -> list[tuple[str, str, str]]:
    """``flow message key`` lines (keys under run r1; ``$ADV`` an advanced publisher's suffix)."""
    lines = [line.split() for line in text.splitlines()]
    return [(flow, message, f"{R}/{key.replace('$ADV', ADV_PUB)}") for flow, message, key in filter(None, lines)]


# What a real run does through the router, per role (from common/bus.py, zenoh_ext's key layout
# and the roles' code; a traced `zforce launch --tls` run showed no other denial).
NEEDED = {
    "actor": _ops("""
        ingress put traj/a0.1
        ingress put traj/a0.1/$ADV
        ingress put episodes/a0.1
        ingress put stats/actor/a0.1
        ingress declare_queryable traj/a0.1/$ADV
        ingress declare_queryable history/traj/a0.1
        ingress reply traj/a0.1
        ingress reply history/traj/a0.1
        ingress liveliness_token alive/actor/a0.1
        ingress liveliness_token episodes/a0.1/$ADV
        ingress declare_subscriber weights/policy
        ingress declare_subscriber starts
        ingress declare_subscriber stats/recorder/**
        ingress declare_subscriber stats/learner/**
        ingress query weights/policy/latest
        ingress liveliness_query alive/recorder/**
        egress put weights/policy
        egress put starts
        egress put stats/learner/0-ab
        egress reply weights/model/latest
        egress query traj/**/@adv/**
        egress query history/traj/a0.1
        egress declare_subscriber **
        egress liveliness_token alive/recorder/0-ab
    """),
    "learner": _ops("""
        ingress put weights/policy
        ingress put weights/policy/$ADV
        ingress put starts
        ingress put stats/learner/0-ab
        ingress declare_queryable weights/policy/latest
        ingress declare_queryable weights/policy/$ADV
        ingress reply weights/policy/latest
        ingress declare_subscriber traj/**
        ingress declare_subscriber traj/**/@adv/pub/**
        ingress declare_liveliness_subscriber traj/**/@adv/pub/**
        ingress liveliness_token episodes/**/@adv/sub/0123456789abcdef/3/_
        ingress query traj/**/@adv/**
        ingress query history/traj/a0.1
        ingress liveliness_query alive/actor/**
        ingress declare_subscriber stats/actor/**
        egress put traj/a0.1
        egress reply history/traj/a0.1
        egress query weights/policy/$ADV
    """),
    "recorder": _ops("""
        ingress declare_subscriber **
        ingress declare_subscriber weights/**/@adv/pub/**
        ingress query history/traj/a0.1
        ingress query starts/@adv/**
        ingress put stats/recorder/0-ab
        ingress liveliness_token alive/recorder/0-ab
        ingress liveliness_token traj/**/@adv/sub/0123456789abcdef/3/_
        egress put traj/a0.1
        egress put stats/learner/0-ab
        egress reply traj/a0.1
    """),
}
# The abuses the ACL exists for.
DENIED = {
    "actor": _ops("""
        ingress put weights/policy
        ingress put stats/learner/0
        ingress put starts
        ingress put weights/policy/$ADV
        ingress declare_queryable weights/policy/latest
        ingress reply weights/policy/latest
        ingress put stats/recorder/0
        ingress declare_subscriber traj/**
        ingress declare_subscriber **
        ingress query history/traj/**
        egress put traj/a0.2
    """),
    "actor-b0": _ops("""
        ingress put traj/b1
        ingress put stats/actor/b1
        ingress liveliness_token alive/actor/b1
        ingress reply history/traj/b1
    """),
    "learner": _ops("""
        ingress put traj/a0.1
        ingress put stats/actor/a0.1
        ingress reply history/traj/a0.1
    """),
    "recorder": _ops("""
        ingress put weights/policy
        ingress put traj/a0.1
        ingress put stats/learner/0
        ingress reply weights/policy/latest
        ingress declare_queryable weights/policy/latest
    """),
    # No rules: a CN that names no role.
    "intruder": _ops("""
        ingress put stats/actor/x
    """),
}


def test_acl_lets_each_role_do_its_job_and_nothing_else():
    acl = access_control(["actor", "actor-b0", "learner", "recorder", "router", "intruder"])
    assert acl["enabled"] is True and acl["default_permission"] == "deny"
    assert not role_rules("intruder")
    for flow in ("ingress", "egress"):  # a second router forwards what its own ACL let in
        for message in ("put", "query", "reply", "declare_subscriber", "liveliness_token"):
            assert allowed(acl, "router", flow, message, "zforce/r1/weights/policy"), (flow, message)
    for role, operations in NEEDED.items():
        for flow, message, key in operations:
            assert allowed(acl, role, flow, message, key), (role, flow, message, key)
    for flow, message, key in NEEDED["actor"]:  # a per-name actor certificate does its own actor's job
        assert allowed(acl, "actor-b0", flow, message, key.replace("a0.1", "b0")), (flow, message, key)
    for role, operations in DENIED.items():
        for flow, message, key in operations:
            assert not allowed(acl, role, flow, message, key), (role, flow, message, key)


def test_a_router_holding_only_its_own_certificate_admits_every_role(tmp_path):
    """As in compose and Kubernetes: the router's folder has ca.pem, router.pem and router.key
    only. Its ACL must still know the learner, the recorder and the actors."""
    make_certs(tmp_path / "all")
    own = tmp_path / "router-only"
    own.mkdir()
    for name in ("ca.pem", "router.pem", "router.key"):
        shutil.copy(tmp_path / "all" / name, own / name)
    assert certificate_names(own) == ["actor", "learner", "recorder", "router"]
    endpoint = f"tls/127.0.0.1:{free_port()}"
    from zforce.deploy.router import router_access_control

    router_config = BusConfig(mode="router", listen=[endpoint], tls_dir=str(own), tls_role="router")
    router = Bus(router_config, "r", router_access_control(router_config))
    clients = []
    try:
        seen = []
        router.session.declare_subscriber("zforce/**", lambda sample: seen.append(str(sample.key_expr)))
        for role, key in (("learner", "zforce/r/weights/policy"), ("actor", "zforce/r/traj/a0.0")):
            client = Bus(BusConfig(mode="client", connect=[endpoint], tls_dir=str(tmp_path / "all"), tls_role=role), "r")
            clients.append(client)
            client.session.put(key, b"x")
        wait_for(lambda: len(seen) == 2, 10, "the learner's and the actor's puts through the router")
        assert sorted(seen) == ["zforce/r/traj/a0.0", "zforce/r/weights/policy"]
    finally:
        for client in clients:
            client.close()
        router.close()


# ------------------------------------------------------------------------------- usrpwd
def test_usrpwd_admits_only_the_listed_users(tmp_path):
    users = tmp_path / "users.txt"
    users.write_text("learner:s3cret\nactor:other\n")
    good, bad = tmp_path / "good.txt", tmp_path / "bad.txt"
    good.write_text("learner:s3cret\n")
    bad.write_text("learner:wrong\n")
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router_config = BusConfig(mode="router", listen=[endpoint], usrpwd_file=str(users))
    from zforce.deploy.router import router_access_control

    router = Bus(router_config, "r", router_access_control(router_config))
    try:
        seen = []
        router.session.declare_subscriber("zforce/**", lambda sample: seen.append(str(sample.key_expr)))
        learner = Bus(BusConfig(mode="client", connect=[endpoint], usrpwd_file=str(good)), "r")
        try:
            learner.session.put("zforce/r/weights/policy", b"w")
            learner.session.put("zforce/r/traj/a0", b"forged")  # the ACL by user name: not the learner's
            wait_for(lambda: seen, 10, "the learner's put through the router")
            time.sleep(0.5)
            assert seen == ["zforce/r/weights/policy"]
        finally:
            learner.close()
        for login in (bad, None):
            with pytest.raises(BusOpenError, match="cannot join"):
                Bus(BusConfig(mode="client", connect=[endpoint], usrpwd_file=str(login) if login else ""), "r")
    finally:
        router.close()


# ------------------------------------------------------------------------------- across hosts
INTRUDER = """
import json, sys, time
from zforce.common.bus import Bus, BusOpenError
from zforce.common.config import BusConfig
from zforce.common.process import drain_until_quiet
from zforce.common.protocol import Stats, decode, encode
endpoint, good, other = sys.argv[1:4]
out = {}
for label, folder, role in (("no_certificate", "", ""), ("other_ca", other, "actor")):
    try:
        Bus(BusConfig(mode="client", connect=[endpoint], tls_dir=folder, tls_role=role), "r1").close()
        out[label] = "connected"
    except BusOpenError as exc:
        out[label] = "refused"
bus = Bus(BusConfig(mode="client", connect=[endpoint], tls_dir=good, tls_role="actor"), "r1")
done = encode(Stats(role="learner", id="0", metrics={"learner/done": True}))
for _ in range(20):
    bus.session.put("zforce/r1/weights/policy", b"forged weights")
    bus.session.put("zforce/r1/stats/learner/0", done)
    bus.session.put("zforce/r1/stats/actor/intruder", b"allowed")  # the positive control
    time.sleep(0.1)
bus.close()
out["actor"] = "connected"
print(json.dumps(out), flush=True)
"""
PROBE = """
import sys, time
from zforce.common.bus import Bus
from zforce.common.config import BusConfig
bus = Bus(BusConfig(mode="client", connect=[sys.argv[1]], tls_dir=sys.argv[2], tls_role="recorder"), "r1")
subscription = bus.subscribe("zforce/r1/**", capacity=1000)
print("probe up", flush=True)
deadline = time.monotonic() + float(sys.argv[3])
keys = set()
while time.monotonic() < deadline:
    received = subscription.recv(0.2)
    if received is not None:
        keys.add(received.key)
        if received.key.endswith("/stats/actor/intruder"):  # the intruder is on: 1.5 s more of it
            deadline = min(deadline, time.monotonic() + 1.5)
print("seen", sorted(keys), flush=True)
bus.close()
"""


def _netns_python(hosts, host: str, script: str, *args: str, timeout: float = 60) -> subprocess.CompletedProcess:
    return subprocess.run(["ip", "netns", "exec", hosts.ns[host], sys.executable, "-c", script, *args],
                          cwd=REPO, capture_output=True, text=True, timeout=timeout)


def test_secured_run_across_hosts(hosts, tmp_path):
    """Router (TLS + ACL), learner and recorder on A; a second router on B, linked to A's with
    the router certificate (a router per host), and the actor on B joins B's router with its
    certificate over tls/ only (as the deployment files run it: --tls DIR --connect tls/<router>:7447)."""
    certs = tmp_path / "certs"
    assert run_zforce("certs", "--out", str(certs), "--hosts", f"{hosts.addr['A']},{hosts.addr['B']}",
                      timeout=60).returncode == 0
    router = f"tls/{hosts.addr['A']}:{PORT}"
    router_b = f"tls/{hosts.addr['B']}:{PORT}"
    run_dir, logs = tmp_path / "run", tmp_path / "logs"
    logs.mkdir()
    procs = Processes(hosts, logs)
    tls = ["--tls", str(certs), "--connect", router]
    try:
        procs.start("A", "router", "router", "--tls", str(certs), "--listen", router)
        procs.wait_line("router", "zforce router listening")
        procs.start("A", "learner", "learner", "debug", *tls, "--run-dir", str(run_dir))
        procs.wait_line("learner", "learner up")
        procs.start("A", "recorder", "record", "debug", *tls, "--run-dir", str(run_dir))
        procs.wait_line("recorder", "recorder up")
        procs.start("B", "router-b", "router", "--tls", str(certs), "--listen", router_b, "--connect", router)
        procs.wait_line("router-b", "zforce router listening")
        actor = procs.start("B", "b0.0", "actor", "debug", "--tls", str(certs), "--connect", router_b,
                            "--name", "b0.0", "--seed", "5",
                            "--set", "actor.max_env_steps=800", "--set", "actor.steps_per_version=400")
        try:
            assert actor.wait(150) == 0, procs.text("b0.0")[-3000:]
        except subprocess.TimeoutExpired:
            raise AssertionError("the actor on host B did not finish:\n" + procs.text("b0.0")[-3000:])
        for name in ("learner", "recorder", "router-b", "router"):
            assert procs.stop(name) == 0, procs.text(name)[-3000:]
        assert "(access control on)" in procs.text("router") and "(access control on)" in procs.text("router-b")
    finally:
        procs.kill_all()
    summary = summarize(run_dir)
    info = summary["actors"]["b0.0"]
    assert info["first_seq"] == 0 and info["missing_seq"] == [] and info["steps"] >= 800, info
    assert summary["channels"].get("zforce/debug/weights/policy", 0) >= 2  # trained, weights recorded
    book = json.loads((run_dir / "learner-ledger.json").read_text())
    assert book["rejected"] == {} and book["version"] >= 2, book


def test_intruders_are_refused_across_hosts(hosts, tmp_path):
    """From B: no certificate and another CA's certificate cannot connect; the actor certificate
    connects, but its puts on weights/policy and stats/learner/0 never leave the router (a
    recorder-certificate probe on A, which may subscribe to everything, sees only the put the
    actor may make)."""
    certs, other = tmp_path / "certs", tmp_path / "other"
    make_certs(certs, [hosts.addr["A"]])
    make_certs(other, [hosts.addr["A"]])
    router = f"tls/{hosts.addr['A']}:{PORT}"
    logs = tmp_path / "logs"
    logs.mkdir()
    procs = Processes(hosts, logs)
    probe = None
    try:
        procs.start("A", "router", "router", "--tls", str(certs), "--listen", router)
        procs.wait_line("router", "zforce router listening")
        probe = subprocess.Popen(["ip", "netns", "exec", hosts.ns["A"], sys.executable, "-c", PROBE, router,
                                  str(certs), "40"], cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                 text=True, start_new_session=True)
        assert probe.stdout.readline().strip() == "probe up"
        result = _netns_python(hosts, "B", INTRUDER, router, str(certs), str(other))
        assert result.returncode == 0, result.stderr[-3000:]
        outcome = json.loads(result.stdout.strip().splitlines()[-1])
        assert outcome == {"no_certificate": "refused", "other_ca": "refused", "actor": "connected"}, outcome
        seen = probe.communicate(timeout=60)[0]
        assert "zforce/r1/stats/actor/intruder" in seen, seen       # the probe does receive from B
        assert "weights/policy" not in seen and "stats/learner" not in seen, seen
    finally:
        if probe is not None and probe.poll() is None:
            os.killpg(probe.pid, 9)
            probe.wait(30)
        procs.kill_all()


# ------------------------------------------------------------------------------- zforce launch --tls
def test_launch_tls_runs_and_a_forged_learner_stop_is_not_seen(tmp_path):
    """``zforce launch --tls`` on this machine: a fresh CA in <run>/certs, the launcher a TLS
    router with the ACL. An intruder with the actor certificate keeps publishing "learner done"
    on the learner's stats key: the launcher never sees it and stops only at the real budget."""
    run_dir = tmp_path / "run"
    port = free_port()
    log_path = tmp_path / "launch.log"
    launcher = start_zforce("launch", "debug", "--tls", "--run-dir", str(run_dir), "--set", f"launch.port={port}",
                            "--env-steps", "10000", log_path=log_path)
    intruder = None
    try:
        instance = wait_for(lambda: instance_of(log_path.read_text(), "learner"), 60, "the learner's instance id")
        endpoint = f"tls/127.0.0.1:{port}"
        intruder = Bus(BusConfig(mode="client", connect=[endpoint], tls_dir=str(run_dir / "certs"), tls_role="actor"),
                       "debug")
        done = encode(Stats(role="learner", id=instance, metrics={"learner/done": True, "learner/updates": 1}))
        key = f"zforce/debug/stats/learner/{instance}"
        # zforce watch reads the secured bus with the recorder's certificate (read-only), once
        # the run is under way (its stats flowing).
        wait_for(lambda: "| weights v" in log_path.read_text(), 90, "the run's first progress line")
        watch = run_zforce("watch", "--tls", str(run_dir / "certs"), "--connect", endpoint, "--run", "debug",
                           "--once", "--interval", "3", timeout=60)
        assert watch.returncode == 0 and "| weights v" in watch.stdout, watch.stdout + watch.stderr
        # The launcher's actor a0.0 has its own certificate: under another actor's name its puts
        # stop at the router; the shared actor certificate's put under any name goes through.
        named = Bus(BusConfig(mode="client", connect=[endpoint], tls_dir=str(run_dir / "certs"),
                              tls_role="actor-a0.0"), "debug")
        try:
            while launcher.poll() is None:
                intruder.session.put(key, done)
                named.session.put("zforce/debug/stats/actor/a9.0", encode(Stats(role="actor", id="a9.0", metrics={})))
                intruder.session.put("zforce/debug/stats/actor/a8.0", encode(Stats(role="actor", id="a8.0", metrics={})))
                time.sleep(0.05)
        finally:
            named.close()
        assert launcher.wait(120) == 0, log_path.read_text()[-3000:]
    finally:
        if intruder is not None:
            intruder.close()
        stop(launcher)
    text = log_path.read_text()
    assert "mutual TLS" in text and "tls/127.0.0.1" in text
    assert (run_dir / "certs" / "actor-a0.0.pem").exists() and "shared actor certificate" not in text
    topics = {m.key for m in read_log(run_dir, topics=["zforce/debug/stats/actor/*"])}
    assert "zforce/debug/stats/actor/a8.0" in topics and "zforce/debug/stats/actor/a9.0" not in topics, topics
    # The intruder published until the launcher exited: the recorder stopped anyway, and said so.
    final = [decode(m.payload).metrics for m in read_log(run_dir, topics=["zforce/debug/stats/recorder/*"])][-1]
    assert final["recorder/final"] and final["recorder/stopped_while_receiving"] is True, final
    summary = launcher_summary(run_dir)
    assert summary["stop_reason"].startswith("the learner finished its training budget"), summary["stop_reason"]
    assert summary["counts"]["learner_received_steps"] >= 4000, summary["counts"]
    assert summary["exit_codes"] and all(code == 0 for code in summary["exit_codes"].values()), summary["exit_codes"]


def test_draining_at_stop_is_bounded_against_a_sender_that_never_stops():
    calls = []
    assert drain_until_quiet(lambda: calls.append(1) or 1, quiet_s=0.2, max_s=0.5) is False  # a flood
    assert 10 < len(calls) < 200
    left = [3, 2, 1]
    assert drain_until_quiet(lambda: left.pop() if left else 0, quiet_s=0.1, max_s=5) is True



def test_an_actor_refuses_a_certificate_of_another_name():
    from zforce.actors.actor import check_certificate_name

    config = RunConfig(bus=BusConfig(mode="client", tls_dir="/certs", tls_role="actor-a0.0"))
    check_certificate_name(config, "a0.0")
    with pytest.raises(SystemExit, match="may publish only as actor a0.0"):
        check_certificate_name(config, "a1.0")
    config.bus.tls_role = "actor"  # the shared certificate: any name
    check_certificate_name(config, "a1.0")


def test_a_recorder_paused_under_the_acl_recovers_everything(tmp_path):
    """Recovery under the ACL for real, not only in the rule table: the recorder is SIGSTOPped
    for 6 s of a ``launch --tls`` run (history queries, advanced-subscriber recovery and the
    refetch from the actors' chunk history all pass the router's rules), and every chunk is in
    the log and the ledger with nothing lost."""
    import signal

    from tests.helpers import check_every_chunk_accounted, kill_group, pids_of

    run_dir, log_path = tmp_path / "run", tmp_path / "launch.log"
    launcher = start_zforce("launch", "debug", "--tls", "--run-dir", str(run_dir), "--env-steps", "20000",
                            "--set", "launch.max_wall_s=0", log_path=log_path)
    try:
        pid = wait_for(lambda: pids_of(log_path.read_text(), "recorder"), 60, "the recorder to start")[0]
        wait_for(lambda: "| weights v" in log_path.read_text(), 90, "the run's first progress line")
        os.kill(pid, signal.SIGSTOP)
        time.sleep(6.0)
        os.kill(pid, signal.SIGCONT)
        assert launcher.wait(240) == 0, log_path.read_text()[-3000:]
    finally:
        kill_group(launcher) if launcher.poll() is None else None
    summary = launcher_summary(run_dir)
    assert summary["lost"] == {} and summary["restarts"]["recorder"] == 0, summary
    check_every_chunk_accounted(run_dir)
