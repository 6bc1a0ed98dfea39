"""Sustained trajectory throughput through the bus into the recorder's MCAP log, with zero loss.

Processes (all real, ``python -m zforce.deploy.cli ...``, Zenoh peer mode on 127.0.0.1): one learner
(the trajectories' real consumer: it decodes, validates and queues every chunk; updates are off,
see the note in the JSON), one recorder, and two actor processes with the random behaviour
(no weights needed), HalfCheetah-v5, 8 envs each, ``actor.record_state = true`` (qpos/qvel per
step make the chunks about 3x bigger) and a fixed ``actor.max_env_steps``.

Phases, each with its own fresh learner (so all carry the same learner load), run A1, B, A2
(``--quick``: A1, B):

A. baseline: two actors with NO recorder running. Their aggregate production rate (chunks/s)
   comes from their own stats messages (``actor/chunks_published`` against the stats' publish
   time) over the window where both run, after a warm-up; the baseline is the mean of A1 and A2,
   which bracket B, so a load that drifts on a shared machine biases the ratio less.
B. figure: the recorder starts, then actors ``b0``/``b1`` (same seeds, so byte-identical
   trajectories). After they exit, the learner and then the recorder are stopped with SIGINT,
   and the MCAP file is read back: chunks per actor, ``missing_seq``, duplicates, and the chunk
   count against each actor's final ``actor/chunks_published``. MB/s and chunks/s come from the
   MCAP ``log_time`` (receive time) of the traj messages, over the window where both actors were
   publishing (and over the whole recording window, reported too).

Ratio: recorded chunks/s (B, MCAP) / produced chunks/s without a recorder (A): what writing every
sample to disk costs the actors' sustained throughput on this machine (on 2 cores the recorder
competes with them for CPU). Bytes per chunk are identical in A and B, so the MB/s ratio is the
same number.

    python bench/bus_recorder.py [--quick] [--keep]
"""

from __future__ import annotations

import argparse
import collections
import json
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from bench._common import CpuMeter, Procs, command, emit, free_port, machine, now_iso, progress, wait_alive  # noqa: E402

ENV_ID = "HalfCheetah-v5"
NUM_ENVS = 8
CHUNK_LENGTH = 64
RUN = "benchbus"


def interp(series: list[tuple[int, int]], t: int) -> float:
    """Linear interpolation of a monotone (time_ns, count) series at ``t`` (clamped)."""
    if t <= series[0][0]:
        return float(series[0][1])
    for (t0, c0), (t1, c1) in zip(series, series[1:]):
        if t0 <= t <= t1:
            return c0 + (c1 - c0) * (t - t0) / max(t1 - t0, 1)
    return float(series[-1][1])


def aggregate_rate(samples: dict[str, list[dict]], skip: int) -> dict:
    """Sum over actors of chunks/s and env steps/s in the window where every actor is past its
    warm-up (its first ``skip`` regular stats messages) and before its last regular one."""
    regular = {a: [s for s in ss if not s["final"]] for a, ss in samples.items()}
    for actor, ss in regular.items():
        if len(ss) < skip + 2:
            raise RuntimeError(f"actor {actor}: only {len(ss)} regular stats messages")
    start = max(ss[skip]["t_ns"] for ss in regular.values())
    end = min(ss[-1]["t_ns"] for ss in regular.values())
    if end - start < 1e9:
        raise RuntimeError("the actors' steady windows overlap by less than a second; raise max_env_steps")
    chunks = steps = 0.0
    for ss in regular.values():
        c_series = [(s["t_ns"], s["chunks"]) for s in ss[skip:]]
        s_series = [(s["t_ns"], s["steps"]) for s in ss[skip:]]
        chunks += interp(c_series, end) - interp(c_series, start)
        steps += interp(s_series, end) - interp(s_series, start)
    seconds = (end - start) / 1e9
    return {"chunks_per_s": chunks / seconds, "env_steps_per_s": steps / seconds, "window_s": seconds,
            "window_start_ns": start, "window_end_ns": end}


class StatsWatch:
    """Actor stats from the bus: (publish time, chunks_published, env_steps, final) per actor."""

    def __init__(self, bus):
        from zforce.common.protocol import ProtocolError, Stats, decode

        self._decode, self._error, self._stats = decode, ProtocolError, Stats
        self.sub = bus.subscribe(bus.topics.stats("actor"), capacity=8192)
        self.samples: dict[str, list[dict]] = collections.defaultdict(list)

    def poll(self) -> None:
        for received in self.sub.drain():
            try:
                message = self._decode(received.payload)
            except self._error:
                continue
            if isinstance(message, self._stats):
                m = message.metrics
                self.samples[message.id].append({
                    "t_ns": received.publish_time_ns or message.time_ns,
                    "chunks": int(m["actor/chunks_published"]), "steps": int(m["actor/env_steps"]),
                    "final": bool(m.get("actor/final"))})

    def final_chunks(self, actor: str) -> int | None:
        finals = [s["chunks"] for s in self.samples.get(actor, []) if s["final"]]
        return finals[-1] if finals else None


def run_actors(procs: Procs, watch: StatsWatch, names: list[str], seeds: list[int], args_common: list[str],
               max_env_steps: int, endpoint: str, run_dir: Path, timeout_s: float, services: list[str],
               cpu: CpuMeter) -> dict:
    for name, seed in zip(names, seeds):
        process = procs.start(name, "actor", "halfcheetah-ppo", "--run-dir", str(run_dir), "--connect", endpoint,
                              "--name", name, "--seed", str(seed), "--set", f"actor.max_env_steps={max_env_steps}",
                              *args_common)
        cpu.pids[name] = process.pid
    deadline = time.monotonic() + timeout_s
    last_report = time.monotonic()
    while any(procs.children[n].poll() is None for n in names):
        if time.monotonic() > deadline:
            progress("actors still running past their deadline: stopping them (SIGINT)")
            for n in names:
                procs.stop(n, timeout_s=30.0)
            break
        procs.check_alive(*services)
        watch.poll()
        if all(watch.samples.get(n) and not watch.samples[n][-1]["final"] for n in names):
            cpu.sample()  # while every actor is past start-up and still running
        if time.monotonic() - last_report > 5.0:
            last_report = time.monotonic()
            parts = [f"{n} {watch.samples[n][-1]['steps']:,}" for n in names if watch.samples.get(n)]
            progress(f"actors: {', '.join(parts)} / {max_env_steps:,} env steps")
        time.sleep(0.05)
    codes = {n: procs.wait(n, 30.0) for n in names}
    # Final stats go out with DROP, twice, 50 ms apart: give them a moment to arrive.
    end = time.monotonic() + 2.0
    while time.monotonic() < end and any(watch.final_chunks(n) is None for n in names):
        watch.poll()
        time.sleep(0.05)
    watch.poll()
    return codes


def run_phase(procs: Procs, label: str, actors: list[str], seeds: list[int], sets: list[str],
              max_env_steps: int, run_dir: Path, with_recorder: bool, skip: int) -> dict:
    """A fresh learner (and recorder), two actors to the end, then learner and recorder stopped."""
    from zforce.common.bus import Bus
    from zforce.common.config import BusConfig

    run_dir.mkdir(parents=True, exist_ok=True)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    learner, recorder = f"learner_{label}", f"recorder_{label}"
    services = [learner] + ([recorder] if with_recorder else [])
    procs.start(learner, "learner", "halfcheetah-ppo", "--run-dir", str(run_dir), "--listen", endpoint, *sets)
    bus = Bus(BusConfig(mode="peer", connect=[endpoint]), RUN)
    try:
        watch = StatsWatch(bus)
        wait_alive(bus, bus.topics.alive("learner"), learner, procs, watch=(learner,))
        if with_recorder:
            procs.start(recorder, "record", "halfcheetah-ppo", "--run-dir", str(run_dir), "--connect", endpoint, *sets)
            wait_alive(bus, bus.topics.alive("recorder"), recorder, procs, watch=tuple(services))
        cpu = CpuMeter({n: procs.children[n].pid for n in services})
        codes = run_actors(procs, watch, actors, seeds, sets, max_env_steps, endpoint, run_dir,
                           60.0 + max_env_steps / 500.0, services, cpu)
    finally:
        bus.close()
    for name in services:  # learner first, then the recorder, as the launcher does
        codes[name] = procs.stop(name, timeout_s=60.0)
    rate = aggregate_rate({n: watch.samples[n] for n in actors}, skip)
    progress(f"phase {label}: {rate['chunks_per_s']:,.1f} chunks/s, {rate['env_steps_per_s']:,.0f} env steps/s "
             f"over {rate['window_s']:.1f} s (actor stats); exit codes {codes}")
    return {"watch": watch, "codes": codes, "rate": rate, "cpu_cores": cpu.cores(), "run_dir": run_dir}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true", help="a version that ends within a minute")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--keep", action="store_true", help="keep the run folder (logs, MCAP)")
    args = parser.parse_args()

    max_env_steps = 48_000 if args.quick else 300_000
    skip = 1 if args.quick else 2
    seeds = [args.seed, args.seed + 1000]
    root = Path(tempfile.mkdtemp(prefix="zforce-bench-bus-"))
    common_sets = [
        f"name={RUN}", f"seed={args.seed}", f"env.id={ENV_ID}", f"env.num_envs={NUM_ENVS}",
        "actor.behaviour=random", "actor.record_state=true", f"actor.chunk_length={CHUNK_LENGTH}",
        "actor.steps_per_version=0", "actor.stats_interval_s=0.5", "actor.torch_threads=1",
        "learner.torch_threads=1",
        # No PPO update: random chunks carry no log-probs, which PPO needs (see the JSON note).
        "ppo.batch_steps=100000000", "ppo.minibatch_size=64", "learner.idle_update_s=1e9",
    ]
    sets = [a for s in common_sets for a in ("--set", s)]

    from zforce.common.recording import read_log, summarize

    load_at_start = os.getloadavg()
    progress(f"2 actors x {NUM_ENVS} x {ENV_ID}, random, record_state, {max_env_steps:,} env steps each; "
             f"load average {load_at_start[0]:.2f}")
    result: dict = {}
    try:
        with Procs(root / "logs") as procs:
            progress("phase A1 (baseline): fresh learner, actors a0, a1, NO recorder")
            baselines = [run_phase(procs, "A1", ["a0", "a1"], seeds, sets, max_env_steps, root / "A1", False, skip)]
            progress("phase B (figure): fresh learner, recorder, actors b0, b1")
            phase_b = run_phase(procs, "B", ["b0", "b1"], seeds, sets, max_env_steps, root / "B", True, skip)
            if not args.quick:  # A-B-A: the baseline brackets the figure, against drifting load
                progress("phase A2 (baseline again): fresh learner, actors c0, c1, NO recorder")
                baselines.append(run_phase(procs, "A2", ["c0", "c1"], seeds, sets, max_env_steps,
                                           root / "A2", False, skip))
        watch = phase_b["watch"]
        run_dir = phase_b["run_dir"]
        rate_b_stats = phase_b["rate"]
        rate_a = {k: sum(p["rate"][k] for p in baselines) / len(baselines)
                  for k in ("chunks_per_s", "env_steps_per_s", "window_s")}
        codes_a = {k: v for p in baselines for k, v in p["codes"].items()}
        codes_b = phase_b["codes"]

        # ---------------------------------------------------------------- read the log back
        summary = summarize(run_dir)
        import msgpack

        seqs: dict[str, set] = collections.defaultdict(set)
        times: list[tuple[int, str, int]] = []  # (log_time, actor, bytes)
        for message in read_log(run_dir, topics=[f"zforce/{RUN}/traj/**"]):
            body = msgpack.unpackb(message.payload, raw=False)
            seqs[body["actor"]].add(body["seq"])
            times.append((message.log_time_ns, body["actor"], len(message.payload)))
        times.sort()
        recorded_finals = {}
        for message in read_log(run_dir, topics=[f"zforce/{RUN}/stats/actor/*"]):
            body = msgpack.unpackb(message.payload, raw=False)
            if body["metrics"].get("actor/final"):
                recorded_finals[body["id"]] = body["metrics"]["actor/chunks_published"]

        per_actor = {}
        lost_total = 0
        for actor in ("b0", "b1"):
            published = watch.final_chunks(actor)
            if published is None:
                published = recorded_finals.get(actor)
            info = summary["actors"].get(actor, {"chunks": 0, "missing_seq": [], "duplicate_seq": []})
            lost = len(set(range(published)) - seqs[actor]) if published is not None else None
            lost_total += lost or 0
            per_actor[actor] = {"published": published, "recorded_chunks": info["chunks"],
                                "missing_seq": info["missing_seq"][:20], "duplicate_seq": info["duplicate_seq"][:20],
                                "lost": lost, "extra_beyond_published": len(seqs[actor] - set(range(published or 0))),
                                "counts_equal": published == info["chunks"]}
        zero_loss = (lost_total == 0 and all(a["counts_equal"] and not a["missing_seq"] and not a["duplicate_seq"]
                                            and a["published"] is not None for a in per_actor.values()))

        # The learners' ledgers: every chunk of every actor, both phases, reached the consumer too.
        ledger_check = {}
        for phase, actors in [(p, ("a0", "a1") if i == 0 else ("c0", "c1")) for i, p in enumerate(baselines)] + [
                (phase_b, ("b0", "b1"))]:
            ledger_path = phase["run_dir"] / "learner-ledger.json"
            book = json.loads(ledger_path.read_text()) if ledger_path.exists() else {"actors": {}}
            for actor in actors:
                got = {s for v in book["actors"].get(actor, {}).values() for s in v}
                published = phase["watch"].final_chunks(actor)
                ledger_check[actor] = {"published": published, "at_learner": len(got),
                                       "missing": None if published is None else len(set(range(published)) - got)}

        # Rates from the MCAP log times: the whole recording window and the both-publishing window.
        first = {a: min(t for t, x, _ in times if x == a) for a in ("b0", "b1")}
        last = {a: max(t for t, x, _ in times if x == a) for a in ("b0", "b1")}
        t0, t1 = min(first.values()), max(last.values())
        s0, s1 = max(first.values()), min(last.values())
        total_bytes = sum(b for _, _, b in times)
        whole_s = (t1 - t0) / 1e9
        steady = [(t, b) for t, _, b in times if s0 <= t <= s1]
        steady_s = (s1 - s0) / 1e9
        mean_bytes = total_bytes / len(times)
        fig_chunks = len(steady) / steady_s
        fig_mb = sum(b for _, b in steady) / steady_s / 1e6
        mcap_bytes = sum(Path(f).stat().st_size for f in summary["files"])
        base_chunks = rate_a["chunks_per_s"]
        ratio = fig_chunks / base_chunks

        result = {
            "benchmark": "bus_recorder",
            "quick": args.quick,
            "figures": {
                "recorded_mb_per_s": round(fig_mb, 3),
                "recorded_chunks_per_s": round(fig_chunks, 1),
                "recorded_env_steps_per_s": round(fig_chunks * CHUNK_LENGTH, 0),
                "measurement": ("traj payload bytes (msgpack, as on the wire) and messages in the MCAP "
                                "log, by log_time (receive time), over the window where both actors "
                                "were publishing (first chunk of the later actor to last chunk of the "
                                "earlier one)"),
                "window_s": round(steady_s, 2),
                "whole_recording": {"mb_per_s": round(total_bytes / whole_s / 1e6, 3),
                                    "chunks_per_s": round(len(times) / whole_s, 1), "window_s": round(whole_s, 2),
                                    "chunks": len(times), "payload_mb": round(total_bytes / 1e6, 3)},
                "mean_chunk_bytes": round(mean_bytes, 1),
                "mcap_file_mb": round(mcap_bytes / 1e6, 3),
                "loss": lost_total,
                "zero_loss": zero_loss,
                "per_actor": per_actor,
                "mcap_truncated": summary["truncated"],
                "phase_b_actor_stats": {"chunks_per_s": round(rate_b_stats["chunks_per_s"], 1),
                                        "env_steps_per_s": round(rate_b_stats["env_steps_per_s"], 0),
                                        "window_s": round(rate_b_stats["window_s"], 2),
                                        "note": "phase B measured like the baseline (actor stats): cross-check"},
                "learner_ledger": ledger_check,
                "cpu_cores_used": {**{f"A{i + 1}": p["cpu_cores"] for i, p in enumerate(baselines)},
                                   "B": phase_b["cpu_cores"],
                                   "note": ("per process, while both actors of the phase were running; 'machine' is the "
                                            "whole machine's busy cores incl. hypervisor steal, 'steal' the "
                                            "cycles given to other guests, 'others' machine minus this "
                                            "benchmark's processes (other work sharing the cores)")},
                "exit_codes": {**codes_a, **codes_b},
            },
            "baseline": {
                "definition": ("phase A (full run: A1 before and A2 after the figure's phase B, mean of "
                               "the two; --quick: A1 only), same machine, a fresh learner configured the "
                               "same, same actor config and seeds (so byte-identical chunks), but NO "
                               "recorder running: the two actors' "
                               "aggregate production rate from their own stats messages "
                               "(actor/chunks_published vs. publish time), over the window where both "
                               "were past warm-up; MB/s = chunks/s x the mean chunk size recorded in B"),
                "chunks_per_s": round(base_chunks, 1),
                "mb_per_s": round(base_chunks * mean_bytes / 1e6, 3),
                "env_steps_per_s": round(rate_a["env_steps_per_s"], 0),
                "window_s": round(rate_a["window_s"], 2),
                "phases": {f"A{i + 1}": {"chunks_per_s": round(p["rate"]["chunks_per_s"], 1),
                                         "env_steps_per_s": round(p["rate"]["env_steps_per_s"], 0),
                                         "window_s": round(p["rate"]["window_s"], 2)}
                           for i, p in enumerate(baselines)},
            },
            "ratio": round(ratio, 4),
            "ratio_definition": ("recorded chunks/s with the recorder (B, from MCAP) / produced chunks/s "
                                 "without it (A); the same for MB/s"),
            "setup": {"actors": 2, "env_id": ENV_ID, "num_envs_per_actor": NUM_ENVS, "behaviour": "random",
                      "record_state": True, "chunk_length": CHUNK_LENGTH, "max_env_steps_per_actor": max_env_steps,
                      "bus": "Zenoh peer mode over tcp/127.0.0.1 (shared memory on), traj RELIABLE + BLOCK",
                      "note": ("each phase has its own fresh learner, so both carry the same learner "
                               "load. The learner runs with updates off (ppo.batch_steps=1e8, "
                               "learner.idle_update_s=1e9): it decodes, validates and queues every "
                               "chunk, but a PPO update on random-behaviour chunks (no logp) would "
                               "raise in learner/ppo.py build_batch. Its queue then grows without bound "
                               "and Intake.drop_stale scans it on every loop pass, so its CPU use grows "
                               "over a phase (see cpu_cores_used)")},
            "loadavg_at_start": load_at_start,
            "machine": machine(),
            "date": now_iso(),
            "seeds": {"seed": args.seed, "actor_seeds": seeds},
            "command": command(),
            "run_dir": str(root) if args.keep else None,
        }
    finally:
        if not args.keep:
            shutil.rmtree(root, ignore_errors=True)
    progress(f"recorded {result['figures']['recorded_mb_per_s']:.2f} MB/s, "
             f"{result['figures']['recorded_chunks_per_s']:,.1f} chunks/s, loss {result['figures']['loss']}; "
             f"baseline {base_chunks:,.1f} chunks/s; ratio {ratio:.3f}")
    emit(result)
    return 0 if result["figures"]["zero_loss"] else 1


if __name__ == "__main__":
    sys.exit(main())
