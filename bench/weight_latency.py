"""Weight broadcast latency: from the sender's publish to an actor-like receiver's adoption.

The benchmark process plays the learner: it opens a ``common.bus.Bus`` (peer, listening on a
free port on 127.0.0.1), builds real policy weights with ``common.weights.to_message`` from a
``GaussianPolicy`` of the HalfCheetah size (obs 17, act 6) and publishes versioned weights on
``zforce/<run>/weights/policy`` at 20 Hz with the learner's own publisher (RELIABLE, BLOCK) and
``common.protocol.encode``, exactly as ``learner/learner.py`` does after an update.

The receiver is a separate process, ``bench/_weight_receiver.py``: it subscribes as the actor
does (``Bus.subscribe(key, capacity=4, ring=True)``), polls, decodes (sha256 checked) and adopts
with ``PolicyBehaviour.offer_weights`` (checks, then load), and writes every latency
(``time.time_ns()`` after adoption - the weights' ``time_ns``, the actor's own measure) to a
file. Both run on one machine, so their clocks agree.

Phases, one after another on the same path: ``tiny`` (the baseline: a ~100-byte stats message,
timed after decode), then policies with hidden layers [64, 64] (the presets' size, ~46 KB),
[256, 256] (~0.57 MB) and [1024, 1024] (~8.6 MB). The first few messages of each phase are a
warm-up and not counted (the first one also builds the model).

Ratio: p50 of the [64, 64] policy / p50 of the tiny message (and the same for every size).

    python bench/weight_latency.py [--quick] [--receivers 1|2]
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from bench._common import (Procs, command, emit, free_port, machine, now_iso, percentile, progress,  # noqa: E402
                           wait_alive)

RUN = "benchweights"
OBS_DIM, ACT_DIM = 17, 6  # HalfCheetah-v5
PHASES = [("tiny", None), ("policy_64x64", [64, 64]), ("policy_256x256", [256, 256]),
          ("policy_1024x1024", [1024, 1024])]
PHASE_STRIDE = 1_000_000  # version = phase index * stride + message index


def describe(values_ns: list[int]) -> dict:
    ms = [v / 1e6 for v in values_ns]
    if not ms:
        return {"count": 0}
    return {"count": len(ms), "p50_ms": round(percentile(ms, 50), 4), "p90_ms": round(percentile(ms, 90), 4),
            "p99_ms": round(percentile(ms, 99), 4), "mean_ms": round(statistics.fmean(ms), 4),
            "min_ms": round(min(ms), 4), "max_ms": round(max(ms), 4)}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true", help="a version that ends within a minute")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--receivers", type=int, default=1, choices=[1, 2])
    parser.add_argument("--rate-hz", type=float, default=20.0)
    parser.add_argument("--poll-ms", type=float, default=0.5, help="the receiver's polling interval")
    parser.add_argument("--keep", action="store_true", help="keep the folder with the latency files and logs")
    args = parser.parse_args()

    n_per_phase = 60 if args.quick else 200
    warmup = 5
    period = 1.0 / args.rate_hz

    import torch

    torch.set_num_threads(1)
    torch.manual_seed(args.seed)
    from zforce.common.bus import Bus
    from zforce.common.config import BusConfig
    from zforce.common.policy import GaussianPolicy
    from zforce.common.protocol import Stats, Weights, encode
    from zforce.common.weights import to_message

    work = Path(tempfile.mkdtemp(prefix="zforce-bench-weights-"))
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    load_at_start = os.getloadavg()
    progress(f"{len(PHASES)} phases x {warmup}+{n_per_phase} messages at {args.rate_hz:g} Hz, "
             f"{args.receivers} receiver(s); load average {load_at_start[0]:.2f}")
    sent: dict[str, dict] = {}
    result: dict = {}
    try:
        with Procs(work / "logs") as procs:
            bus = Bus(BusConfig(mode="peer", listen=[endpoint]), RUN)
            try:
                publisher = bus.publisher(bus.topics.weights("policy"))  # RELIABLE + BLOCK, as the learner
                names = [f"receiver{i}" for i in range(args.receivers)]
                for i, name in enumerate(names):
                    procs.start_python(name, [str(Path(__file__).resolve().parent / "_weight_receiver.py"),
                                              "--connect", endpoint, "--run", RUN, "--id", str(i),
                                              "--out", str(work / f"{name}.jsonl"), "--poll-ms", str(args.poll_ms),
                                              "--max-s", str(120 if args.quick else 400)])
                for i, name in enumerate(names):
                    wait_alive(bus, bus.topics.alive("weightreceiver", str(i)), name, procs)
                time.sleep(0.5)  # let the subscriber declarations settle

                for index, (label, hidden) in enumerate(PHASES):
                    if hidden is not None:
                        policy = GaussianPolicy(OBS_DIM, ACT_DIM, hidden)
                        template = to_message("policy", 0, policy, policy.model_config)
                    put_ns, encode_ns, sizes = [], [], []
                    start = time.monotonic()
                    for i in range(warmup + n_per_phase):
                        target = start + i * period
                        delay = target - time.monotonic()
                        if delay > 0:
                            time.sleep(delay)
                        version = index * PHASE_STRIDE + i
                        t0 = time.perf_counter_ns()
                        if hidden is None:
                            payload = encode(Stats(role="bench", id="weights", metrics={
                                "seq": version, "pad": "x" * 24}))
                        else:
                            payload = encode(Weights(name="policy", version=version, sha256=template.sha256,
                                                     data=template.data, config=template.config))
                        t1 = time.perf_counter_ns()
                        publisher.put(payload)
                        t2 = time.perf_counter_ns()
                        if i >= warmup:
                            encode_ns.append(t1 - t0)
                            put_ns.append(t2 - t1)
                            sizes.append(len(payload))
                    sent[label] = {"messages": n_per_phase, "payload_bytes": sizes[0],
                                   "sender_encode": describe(encode_ns), "sender_put": describe(put_ns),
                                   "hidden": hidden}
                    progress(f"phase {label}: sent {warmup}+{n_per_phase} messages of {sizes[0]:,} bytes")
                    time.sleep(0.5)
                    procs.check_alive(*names)
                for _ in range(3):
                    publisher.put(encode(Stats(role="bench", id="weights", metrics={"stop": True})))
                    if all(procs.wait(n, 1.0) is not None for n in names):
                        break
            finally:
                bus.close()
            codes = {n: procs.stop(n, timeout_s=10.0) for n in names}

        # ---------------------------------------------------------------- latencies
        phases_out = {}
        for index, (label, hidden) in enumerate(PHASES):
            per_receiver = {}
            pooled, pooled_recv = [], []
            for name in names:
                rows = [json.loads(line) for line in (work / f"{name}.jsonl").read_text().splitlines() if line]
                mine = [r for r in rows if r["version"] // PHASE_STRIDE == index
                        and r["version"] % PHASE_STRIDE >= warmup and not r["created"]]
                lat = [r["lat_ns"] for r in mine]
                recv = [r["recv_ns"] for r in mine]
                pooled += lat
                pooled_recv += recv
                per_receiver[name] = {"adopted": len(mine), "adoption": describe(lat)}
            phases_out[label] = {
                **sent[label],
                "adopted_per_receiver": {n: r["adopted"] for n, r in per_receiver.items()},
                "latency": describe(pooled),
                "until_received": describe(pooled_recv),
                "per_receiver": per_receiver if len(names) > 1 else None,
            }

        base = phases_out["tiny"]["latency"]
        ratios = {label: round(p["latency"]["p50_ms"] / base["p50_ms"], 3)
                  for label, p in phases_out.items() if label != "tiny" and p["latency"].get("count")}
        ratios_p99 = {label: round(p["latency"]["p99_ms"] / base["p99_ms"], 3)
                      for label, p in phases_out.items() if label != "tiny" and p["latency"].get("count")}
        main_phase = phases_out["policy_64x64"]["latency"]
        result = {
            "benchmark": "weight_latency",
            "quick": args.quick,
            "figures": {
                "halfcheetah_policy_64x64": {"p50_ms": main_phase.get("p50_ms"), "p99_ms": main_phase.get("p99_ms"),
                                             "bytes": phases_out["policy_64x64"]["payload_bytes"]},
                "policy_256x256": {k: phases_out["policy_256x256"]["latency"].get(k) for k in ("p50_ms", "p99_ms")},
                "policy_1024x1024": {k: phases_out["policy_1024x1024"]["latency"].get(k) for k in ("p50_ms", "p99_ms")},
                "measurement": ("per message: time.time_ns() in the receiver after decode (sha256) and "
                                "PolicyBehaviour.offer_weights, minus the weights' time_ns (set by encode in the "
                                "sender); the same clock, one machine. 'until_received' stops at the "
                                "subscriber's try_recv. Warm-up messages and the model-building first "
                                "message are not counted."),
                "phases": phases_out,
                "exit_codes": codes,
            },
            "baseline": {
                "definition": ("a ~100-byte stats message over the same path (same publisher on "
                               "weights/policy, RELIABLE + BLOCK, same capacity-1 ring subscriber, same "
                               "polling, decoded) with nothing to adopt: what the bus and the polling "
                               "cost by themselves"),
                **{k: base.get(k) for k in ("p50_ms", "p99_ms", "mean_ms", "count")},
                "bytes": phases_out["tiny"]["payload_bytes"],
            },
            "ratio": ratios.get("policy_64x64"),
            "ratio_definition": "p50 latency of the 64x64 (HalfCheetah preset) policy / p50 of the tiny message",
            "ratios_p50": ratios,
            "ratios_p99": ratios_p99,
            "setup": {"rate_hz": args.rate_hz, "messages_per_phase": n_per_phase, "warmup_per_phase": warmup,
                      "receivers": args.receivers, "receiver_poll_ms": args.poll_ms,
                      "bus": "Zenoh peer mode, sender listening on a free port on 127.0.0.1, receiver "
                             "connecting; shared memory on (bus default)",
                      "note": ("a real actor polls once per env step, not every poll_ms: with 16 HalfCheetah "
                               "envs (~2.3 ms per step) its measured adoption latency is about half a step "
                               "higher on average")},
            "loadavg_at_start": load_at_start,
            "machine": machine(),
            "date": now_iso(),
            "seeds": {"seed": args.seed, "note": "torch.manual_seed for the policies' initial weights"},
            "command": command(),
            "work_dir": str(work) if args.keep else None,
        }
    finally:
        if not args.keep:
            shutil.rmtree(work, ignore_errors=True)
    progress(f"64x64 policy: p50 {result['figures']['halfcheetah_policy_64x64']['p50_ms']} ms, "
             f"p99 {result['figures']['halfcheetah_policy_64x64']['p99_ms']} ms; tiny p50 "
             f"{result['baseline']['p50_ms']} ms; ratio {result['ratio']}")
    emit(result)
    return 0


if __name__ == "__main__":
    sys.exit(main())
