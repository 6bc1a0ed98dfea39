"""Bus capacity: K publisher processes sending trajectory chunks through a Zenoh router to the
learner and the recorder, at zero loss, beside raw Zenoh between processes in the same run.

Every process is real and separate, on 127.0.0.1, all in client mode through one router
(``zforce router``), as a run spread over machines is:

- **zforce** (the figure): the learner's intake in its own process (``--worker intake``:
  ``learner/intake.py`` on a recovering subscription, as the learner shell runs it: decode,
  validate against the env's spec, identity, ledger; no training, and no learner method trains
  on pixel trajectories) and ``zforce record`` (every sample to MCAP), and K publisher processes (``--worker pub``) that
  put valid ``TrajectoryChunk`` payloads as fast as the bus takes them, through the project's
  own ``Bus`` publisher (reliable, congestion control BLOCK: a slow receiver pushes back, it
  does not drop). Each publisher says how many it put (its final ``actor/chunks_published``
  stats, as an actor does) and the 50th/99th percentile of its put latency (back-pressure shows
  there). Afterwards the MCAP log and the intake's ledger are read back: every (publisher, seq)
  must be in both, or the run counts its loss.
- **raw** (the baseline): K processes putting the same payload bytes with plain zenoh
  (``declare_publisher``, BLOCK, reliable) through the same kind of router to one subscriber
  process that only counts them (two processes per hop, no decoding, no disk).

Cases: ``state`` (HalfCheetah-v5 state chunks of 250 steps, about 31 kB), ``pixels`` (64x64 RGB
chunks of 50 steps, about 0.63 MB) and ``mb`` (64x64 RGB chunks of 84 steps, about 1.05 MB,
the target's size). ``ratio`` = zforce MB/s / raw MB/s at the same K and case. Target: at least
0.5 at 1 MB payloads, zero loss. On this 2-core machine K = 8 publishers share two cores with
the router, learner and recorder: past K = 2 the figure shows the CPU, not the network.

    python bench/bus_capacity.py --out bench/results/bus_capacity.json
    python bench/bus_capacity.py --security tls --cases state,mb --out bench/results/bus_capacity-tls.json
    python bench/bus_capacity.py --quick           # K = 1, 2; state and mb; 4 s each
    TMPDIR=/dev/shm python bench/bus_capacity.py ...  # the run folders in memory: the disk out

Beside the disk probe, the same run measures the recorder's write path alone (``RunLog.write``
of 1 MB payloads in this process, into the same folder, with its time split between the file
write, the chunk CRC and zstd): ``runlog_write`` and each row's ``zforce_over_runlog``.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import statistics
import struct
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from bench._common import Procs, command, emit, free_port, machine, now_iso, progress  # noqa: E402

RUN = "benchcap"
CASES = {  # name: (obs, image size, chunk length)
    "state": ("state", 64, 250),
    "pixels": ("pixels", 64, 50),
    "mb": ("pixels", 64, 84),
}
ENV_ID = "HalfCheetah-v5"


def _payload(case: str, seq: int, name: str) -> bytes:
    import numpy as np

    from zforce.common.config import EnvConfig
    from zforce.common.envs import env_spec
    from zforce.common.protocol import TrajectoryChunk, encode

    obs, size, steps = CASES[case]
    spec = env_spec(EnvConfig(id=ENV_ID, obs=obs, image_size=size))
    rng = np.random.default_rng(seq)
    frames = rng.integers(0, 255, size=(steps + 1, *spec.obs_shape), dtype=np.uint8) if spec.pixels else \
        rng.normal(size=(steps + 1, *spec.obs_shape)).astype(np.float32)
    chunk = TrajectoryChunk(actor=name, seq=seq, env_index=0, episode=seq, t0=0, policy_version=0, behaviour="random",
                            env_id=ENV_ID, obs=frames, actions=np.zeros((steps, *spec.act_shape), np.float32),
                            rewards=np.zeros(steps, np.float32), terminated=np.zeros(steps, bool),
                            truncated=np.zeros(steps, bool), logp=np.zeros(steps, np.float32))
    return encode(chunk)


# ----------------------------------------------------------------------------- workers
def _bus_config(endpoint: str, tls_dir: str, role: str):
    from zforce.common.config import BusConfig

    return BusConfig(mode="client", connect=[endpoint], tls_dir=tls_dir, tls_role=role if tls_dir else "")


def worker_pub(endpoint: str, case: str, name: str, duration: float, tls_dir: str = "") -> None:
    """Put valid chunks through zforce's Bus for ``duration`` s, as actor ``name`` does."""
    import msgpack

    from zforce.common.bus import Bus
    from zforce.common.config import BusConfig
    from zforce.common.protocol import Stats, encode

    bus = Bus(_bus_config(endpoint, tls_dir, "actor"), RUN)
    template = msgpack.unpackb(_payload(case, 0, name), raw=False)
    traj = bus.publisher(bus.topics.traj(name))
    stats = bus.publisher(bus.topics.stats("actor", name), reliable=False)
    bus.token(bus.topics.alive("actor", name))
    time.sleep(1.0)  # the router forwards to the subscribers it knows of
    latencies, seq, bytes_sent = [], 0, 0
    start = time.monotonic()
    while time.monotonic() - start < duration:
        template["seq"] = template["episode"] = seq
        payload = msgpack.packb(template, use_bin_type=True)
        t0 = time.perf_counter()
        traj.put(payload)
        latencies.append(time.perf_counter() - t0)
        seq += 1
        bytes_sent += len(payload)
    elapsed = time.monotonic() - start
    for _ in range(3):  # unreliable stats: say it more than once
        stats.put(encode(Stats(role="actor", id=name, metrics={"actor/chunks_published": seq, "actor/final": True})))
        time.sleep(0.2)
    time.sleep(1.0)
    bus.close()
    latencies.sort()
    print(json.dumps({"name": name, "chunks": seq, "bytes": bytes_sent, "seconds": elapsed,
                      "put_p50_ms": 1e3 * latencies[len(latencies) // 2] if latencies else None,
                      "put_p99_ms": 1e3 * latencies[int(len(latencies) * 0.99)] if latencies else None}), flush=True)


def _raw_session(endpoint: str, tls_dir: str, role: str):
    """A plain zenoh session with the transport settings zforce's Bus uses (shared memory,
    TLS), so that the only difference to the figure is zforce's own layer."""
    import zenoh

    from zforce.common.bus import zenoh_config

    return zenoh.open(zenoh_config(_bus_config(endpoint, tls_dir, role)))


def worker_rawpub(endpoint: str, case: str, name: str, duration: float, tls_dir: str = "") -> None:
    import zenoh

    session = _raw_session(endpoint, tls_dir, "actor")
    payload = _payload(case, 0, name)
    # On an actor's own traj key: the TLS router's ACL lets the actor certificate put there.
    publisher = session.declare_publisher(f"zforce/{RUN}/traj/{name}", congestion_control=zenoh.CongestionControl.BLOCK,
                                          reliability=zenoh.Reliability.RELIABLE)
    time.sleep(1.0)
    n, start = 0, time.monotonic()
    while time.monotonic() - start < duration:
        publisher.put(payload, attachment=struct.pack("<q", n))
        n += 1
    elapsed = time.monotonic() - start
    time.sleep(1.0)
    session.close()
    print(json.dumps({"name": name, "chunks": n, "bytes": n * len(payload), "seconds": elapsed}), flush=True)


def worker_rawsub(endpoint: str, out: str, key: str, tls_dir: str = "") -> None:
    """Count every sample under ``key`` until SIGINT; write per-publisher counts to ``out``."""
    session = _raw_session(endpoint, tls_dir, "recorder")
    counts: dict[str, list] = {}
    stop = []
    signal.signal(signal.SIGINT, lambda *_: stop.append(1))

    def on_sample(sample):
        entry = counts.setdefault(str(sample.key_expr), [0, 0, None, None])
        entry[0] += 1
        entry[1] += len(sample.payload)
        now = time.monotonic()
        entry[2] = entry[2] or now
        entry[3] = now

    subscriber = session.declare_subscriber(key, on_sample)
    Path(out + ".ready").write_text("1")
    while not stop:
        time.sleep(0.05)
    subscriber.undeclare()
    session.close()
    Path(out).write_text(json.dumps(counts))


def worker_intake(endpoint: str, case: str, out: str, tls_dir: str = "") -> None:
    """The learner's intake (learner/intake.py: decode, validate against the env's spec, identity,
    duplicates, ledger, bounded queue) on a recovering subscription, as the learner shell runs
    it, in its own process; until SIGINT, then (actor -> seqs booked, rejections) to ``out``.
    (No learner method trains on pixel trajectories, so the bench runs the intake, not PPO.)"""
    from zforce.common.bus import Bus
    from zforce.common.config import BusConfig, EnvConfig
    from zforce.common.envs import env_spec
    from zforce.learner.intake import Intake

    obs, size, steps = CASES[case]
    spec = env_spec(EnvConfig(id=ENV_ID, obs=obs, image_size=size))
    intake = Intake(spec, max_policy_lag=1 << 30, capacity_steps=64 * steps, need_logp=False)
    bus = Bus(_bus_config(endpoint, tls_dir, "learner"), RUN)
    subscription = bus.subscribe(bus.topics.traj(), capacity=4096, recover=True)
    bus.token(bus.topics.alive("learner", "bench"))
    stop = []
    signal.signal(signal.SIGINT, lambda *_: stop.append(1))
    Path(out + ".ready").write_text("1")
    while not stop:
        got = 0
        for received in subscription.drain(1024):
            intake.offer(received.payload, 0, key=received.key, attachment_error=received.attachment_error)
            got += 1
        if intake.queued_steps > 32 * steps:
            intake.consumed(intake.take(16 * steps))  # a learner's batches leave the queue
        if not got:
            time.sleep(0.001)
    bus.close()
    Path(out).write_text(json.dumps({"seen": {a: sorted(s) for a, s in intake.ledger.seen.items()},
                                     "rejected": dict(intake.rejected)}))


def disk_write_mb_per_s(folder: Path, total_mb: int = 2048) -> float:
    """Sustained sequential write to ``folder``'s disk: ``total_mb`` in 1 MB blocks, then
    fdatasync (the page cache alone would flatter it; the recorder writes for minutes)."""
    path = folder / "disk-probe.bin"
    block = os.urandom(1 << 20)
    start = time.perf_counter()
    with open(path, "wb", buffering=0) as f:
        for _ in range(total_mb):
            f.write(block)
        os.fdatasync(f.fileno())
    seconds = time.perf_counter() - start
    path.unlink()
    return total_mb * (1 << 20) / 1e6 / seconds


def runlog_write(folder: Path, total_mb: int = 800) -> dict:
    """The recorder's write path alone, in this process, into ``folder``: ``RunLog.write`` of
    1 MB random payloads (what zstd cannot shrink, as the bench's frames), with the share of its
    time in the file write, the chunk CRC and zstd (cProfile's own time of each)."""
    import cProfile
    import pstats

    from zforce.common.recording import RunLog

    directory = folder / "runlog-probe"
    payload = os.urandom(1 << 20)
    profile = cProfile.Profile()
    log = RunLog(directory)
    start = time.perf_counter()
    profile.enable()
    for i in range(total_mb):
        log.write(f"zforce/{RUN}/traj/probe", payload, log_time_ns=i, publish_time_ns=i)
    log.close()
    profile.disable()
    seconds = time.perf_counter() - start
    shutil.rmtree(directory, ignore_errors=True)
    own = {}  # the C functions' own time, by name
    for (_, _, name), (_, _, tottime, _, _) in pstats.Stats(profile).stats.items():
        own[name] = own.get(name, 0.0) + tottime
    total = sum(own.values())
    share = lambda *names: sum(t for n, t in own.items() if any(x in n for x in names)) / total  # noqa: E731
    return {"mb_per_s": total_mb * (1 << 20) / 1e6 / seconds,
            "share": {"file_write": share("'write' of '_io.BufferedWriter'"), "crc32": share("zlib.crc32"),
                      "zstd": share("ZstdCompressor"), "buffer_copies": share("'write' of '_io.BytesIO'")}}


# ----------------------------------------------------------------------------- one measurement
def _wait_file(path: Path, timeout: float) -> None:
    deadline = time.monotonic() + timeout
    while not path.exists():
        if time.monotonic() > deadline:
            raise RuntimeError(f"timed out waiting for {path}")
        time.sleep(0.1)


def _tls_args(tls_dir: str) -> list[str]:
    return ["--tls", tls_dir] if tls_dir else []


def _router(procs: Procs, tls_dir: str) -> str:
    """A ``zforce router`` on a free port (with ``tls_dir``: mutual TLS and the role ACL); its endpoint."""
    endpoint = f"{'tls' if tls_dir else 'tcp'}/127.0.0.1:{free_port()}"
    procs.start("router", "router", "--listen", endpoint, *_tls_args(tls_dir))
    _wait_log(procs.log_dir / "router.log", "listening on", 60)
    time.sleep(0.5)
    return endpoint


def _publishers(procs: Procs, kind: str, endpoint: str, case: str, k: int, duration: float, tag: str,
                tls_dir: str = "") -> list[dict]:
    names = [f"p{i}{tag}" for i in range(k)]
    children = [procs.start_python(name, [__file__, "--worker", kind, "--endpoint", endpoint, "--case", case,
                                          "--name", name, "--duration", str(duration), *_tls_args(tls_dir)])
                for name in names]
    for child in children:
        child.wait(duration + 120)
    results = []
    for name in names:
        lines = [line for line in (procs.log_dir / f"{name}.log").read_text().splitlines() if line.startswith("{")]
        if not lines:
            raise RuntimeError(f"publisher {name} said nothing: {(procs.log_dir / f'{name}.log').read_text()[-2000:]}")
        results.append(json.loads(lines[-1]))
    return results


def _aggregate(results: list[dict]) -> dict:
    seconds = max(r["seconds"] for r in results)
    chunks, total = sum(r["chunks"] for r in results), sum(r["bytes"] for r in results)
    out = {"chunks": chunks, "mb": total / 1e6, "seconds": seconds, "chunks_per_s": chunks / seconds,
           "mb_per_s": total / 1e6 / seconds, "payload_kb": total / max(chunks, 1) / 1e3}
    if "put_p50_ms" in results[0]:
        out["put_p50_ms"] = statistics.median(r["put_p50_ms"] for r in results)
        out["put_p99_ms"] = max(r["put_p99_ms"] for r in results)
    return out


def measure_zforce(root: Path, case: str, k: int, duration: float, consumers=("intake", "recorder"),
                   tls_dir: str = "") -> dict:
    from zforce.common.protocol import peek
    from zforce.common.recording import read_log

    run_dir = root / f"zforce-{case}-{k}"
    with Procs(run_dir / "logs") as procs:
        endpoint = _router(procs, tls_dir)
        sink_path = run_dir / "intake.json"
        stopping = []
        if "intake" in consumers:
            stopping.append(procs.start_python("intake", [__file__, "--worker", "intake", "--endpoint", endpoint,
                                                          "--case", case, "--out", str(sink_path),
                                                          *_tls_args(tls_dir)]))
        if "recorder" in consumers:
            stopping.append(procs.start("recorder", "record", "debug", "--run-dir", str(run_dir), "--connect",
                                        endpoint, "--mode", "client", "--set", f"name={RUN}",
                                        *_tls_args(tls_dir)))
            _wait_log(procs.log_dir / "recorder.log", "recorder up", 120)
        if "intake" in consumers:
            _wait_file(Path(str(sink_path) + ".ready"), 120)
        if "count" in consumers:  # plain zenoh counting what zforce's publishers put: their own cost
            stopping.append(procs.start_python("count", [__file__, "--worker", "rawsub", "--endpoint", endpoint,
                                                         "--out", str(run_dir / "count.json"), "--key",
                                                         f"zforce/{RUN}/traj/**", *_tls_args(tls_dir)]))
            _wait_file(run_dir / "count.json.ready", 60)
        results = _publishers(procs, "pub", endpoint, case, k, duration, "", tls_dir)
        time.sleep(3.0)  # what is in flight lands
        for process in stopping:  # the learner first: the recorder stops last
            process.send_signal(signal.SIGINT)
            process.wait(120)
    recorded: dict[str, set[int]] = {}
    for message in read_log(sorted(run_dir.glob("log-*.mcap")), topics=[f"zforce/{RUN}/traj/**"]):
        header = peek(message.payload)
        if header is not None and header.seq is not None:
            recorded.setdefault(header.actor, set()).add(header.seq)
    book = json.loads(sink_path.read_text()) if "intake" in consumers else {"seen": {}, "rejected": {}}
    lost_log = lost_learner = 0
    for r in results:
        name, due = r["name"], set(range(r["chunks"]))
        if "recorder" in consumers:
            lost_log += len(due - recorded.get(name, set()))
        if "intake" in consumers:
            lost_learner += len(due - set(book["seen"].get(name, [])))
    out = _aggregate(results)
    out.update({"consumers": list(consumers), "lost_in_log": lost_log, "lost_at_learner": lost_learner,
                "learner_rejected": book["rejected"]})
    return out


def _wait_log(path: Path, needle: str, timeout: float) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if path.exists() and needle in path.read_text(errors="replace"):
            return
        time.sleep(0.2)
    raise RuntimeError(f"timed out waiting for {needle!r} in {path}: {path.read_text(errors='replace')[-2000:]}")


def measure_raw(root: Path, case: str, k: int, duration: float, tls_dir: str = "") -> dict:
    run_dir = root / f"raw-{case}-{k}"
    counts_path = run_dir / "counts.json"
    with Procs(run_dir / "logs") as procs:
        endpoint = _router(procs, tls_dir)
        sub = procs.start_python("rawsub", [__file__, "--worker", "rawsub", "--endpoint", endpoint,
                                            "--out", str(counts_path), "--key", f"zforce/{RUN}/traj/**",
                                            *_tls_args(tls_dir)])
        _wait_file(Path(str(counts_path) + ".ready"), 60)
        results = _publishers(procs, "rawpub", endpoint, case, k, duration, "r", tls_dir)
        time.sleep(1.0)
        sub.send_signal(signal.SIGINT)
        sub.wait(60)
    counts = json.loads(counts_path.read_text())
    received = sum(c[0] for c in counts.values())
    out = _aggregate(results)
    out["lost"] = out["chunks"] - received
    return out


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--cases", default="state,pixels,mb")
    parser.add_argument("--publishers", default="1,2,4,8")
    parser.add_argument("--duration", type=float, default=10.0, help="seconds each publisher puts")
    parser.add_argument("--out", type=Path)
    parser.add_argument("--consumers", default="intake,recorder",
                        help="which receivers run: intake,recorder (the figure), or one of them alone")
    parser.add_argument("--keep", action="store_true")
    parser.add_argument("--worker", choices=["pub", "rawpub", "rawsub", "intake"], help=argparse.SUPPRESS)
    parser.add_argument("--endpoint", help=argparse.SUPPRESS)
    parser.add_argument("--case", help=argparse.SUPPRESS)
    parser.add_argument("--name", help=argparse.SUPPRESS)
    parser.add_argument("--key", default=f"zforce/{RUN}/traj/**", help=argparse.SUPPRESS)
    parser.add_argument("--tls", default="", help=argparse.SUPPRESS)
    parser.add_argument("--security", choices=["plain", "tls", "both"], default="plain",
                        help="tls: mutual TLS and the router's role ACL (certificates from zforce certs)")
    args = parser.parse_args()
    if args.worker == "pub":
        worker_pub(args.endpoint, args.case, args.name, args.duration, args.tls)
        return 0
    if args.worker == "rawpub":
        worker_rawpub(args.endpoint, args.case, args.name, args.duration, args.tls)
        return 0
    if args.worker == "intake":
        worker_intake(args.endpoint, args.case, str(args.out), args.tls)
        return 0
    if args.worker == "rawsub":
        worker_rawsub(args.endpoint, str(args.out), args.key, args.tls)
        return 0
    cases = ["state", "mb"] if args.quick else args.cases.split(",")
    ks = [1, 2] if args.quick else [int(k) for k in args.publishers.split(",")]
    duration = 4.0 if args.quick else args.duration
    root = Path(tempfile.mkdtemp(prefix="bus-capacity-"))
    disk = disk_write_mb_per_s(root)
    progress(f"disk: {disk:.0f} MB/s sustained sequential write (1 MB blocks, fdatasync) in {root}")
    runlog = runlog_write(root)
    progress(f"recorder's write path alone (RunLog.write, 1 MB, one process): {runlog['mb_per_s']:.0f} MB/s; "
             + ", ".join(f"{k} {v:.0%}" for k, v in runlog["share"].items()))
    rows = {}
    securities = ["plain", "tls"] if args.security == "both" else [args.security]
    tls_dir = ""
    if "tls" in securities:
        from zforce.deploy.security import make_certs

        tls_dir = str(root / "certs")
        make_certs(Path(tls_dir), hosts=["127.0.0.1", "localhost"])
    for security in securities:
        certs = tls_dir if security == "tls" else ""
        for case in cases:
            for k in ks:
                # Raw and zforce take turns, so that a slow spell of the machine hits both alike.
                raw = measure_raw(root / security, case, k, duration, certs)
                zf = measure_zforce(root / security, case, k, duration, tuple(args.consumers.split(",")), certs)
                ratio = zf["mb_per_s"] / raw["mb_per_s"] if raw["mb_per_s"] else None
                name = f"{case}-{k}" + ("-tls" if certs else "")
                rows[name] = {"case": case, "publishers": k, "tls": bool(certs), "zforce": zf, "raw": raw,
                              "ratio": ratio}
                progress(f"{name}: zforce {zf['mb_per_s']:.1f} MB/s ({zf['chunks_per_s']:.0f} chunks/s, put p99 "
                         f"{zf['put_p99_ms']:.1f} ms, lost log {zf['lost_in_log']} intake {zf['lost_at_learner']}) | "
                         f"raw {raw['mb_per_s']:.1f} MB/s (lost {raw['lost']}) | ratio {ratio:.2f}")
    for row in rows.values():  # the recorder cannot write faster than the disk takes it
        row["zforce_over_disk"] = row["zforce"]["mb_per_s"] / disk
        row["zforce_over_runlog"] = row["zforce"]["mb_per_s"] / runlog["mb_per_s"]
    result = {"bench": "bus_capacity", "quick": args.quick, "duration_s": duration, "rows": rows,
              "disk_write_mb_per_s": disk, "runlog_write": runlog,
              "target": {"case": "mb", "ratio": 0.5, "lost": 0},
              "consumers": args.consumers, "command": command(), "machine": machine(), "date": now_iso(),
              "run_folder": str(root) if args.keep else None}
    if not args.keep:
        shutil.rmtree(root, ignore_errors=True)
    emit(result, args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
