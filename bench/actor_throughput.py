"""Env steps/s of ONE actor process against a bare gymnasium loop doing the same work.

Figure: a real ``zforce actor`` process (HalfCheetah-v5, 16 envs, PPO policy with the learner's
weights, publishing every chunk and episode over Zenoh, reliable/BLOCK) while a real
``zforce learner`` (serving weights, taking in every chunk, never updating) and a real
``zforce record`` (writing every sample to MCAP) run beside it. Its rate comes from its own
stats messages on the bus: ``actor/env_steps`` against the stats' publish time, from the end of
a warm-up to its last regular stats message.

Baseline: in this benchmark process, never concurrently with the zforce processes (once BEFORE
they start and once AFTER they have all stopped; the higher rate is the baseline), the same 16 ``gym.make("HalfCheetah-v5")`` environments stepped in a plain loop
with the same ``GaussianPolicy`` architecture ([64, 64]), one batched ``policy.act`` per step,
the same action clipping, torch threads 1, no chunks, no publishing.

Ratio: actor / bare (target >= 0.8). On a 2-core machine the learner and the recorder compete
with the actor for CPU; their CPU use during the window is reported too.

    python bench/actor_throughput.py [--quick] [--keep]
"""

from __future__ import annotations

import argparse
import os
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from bench._common import Procs, command, cpu_seconds, emit, machine_busy_seconds, steal_seconds, free_port, machine, now_iso, progress, wait_alive  # noqa: E402

ENV_ID = "HalfCheetah-v5"
NUM_ENVS = 16
HIDDEN = [64, 64]
TARGET = 0.8


def stats_sample(received, message, cpu: dict) -> dict:
    """One point of the actor's progress, from one of its stats messages."""
    return {"t_ns": received.publish_time_ns or message.time_ns,
            "steps": int(message.metrics["actor/env_steps"]),
            "final": bool(message.metrics.get("actor/final")),
            "rate": message.metrics.get("rate/env_steps_per_s"), "cpu": cpu}


def bare_loop(seed: int, duration_s: float, warmup_s: float, segments: int) -> dict:
    """The baseline: plain gymnasium + batched policy, nothing else."""
    import gymnasium as gym
    import numpy as np
    import torch

    from zforce.common.policy import GaussianPolicy

    torch.set_num_threads(1)
    torch.manual_seed(seed)
    envs = [gym.make(ENV_ID) for _ in range(NUM_ENVS)]
    try:
        obs = np.stack([env.reset(seed=seed + i)[0] for i, env in enumerate(envs)]).astype(np.float32)
        policy = GaussianPolicy(obs.shape[1], envs[0].action_space.shape[0], HIDDEN)
        generator = torch.Generator().manual_seed(seed)
        low, high = envs[0].action_space.low, envs[0].action_space.high

        def run(seconds: float) -> tuple[int, float]:
            steps, start = 0, time.perf_counter()
            while time.perf_counter() - start < seconds:
                actions, _ = policy.act(obs, generator)
                actions = np.clip(actions, low, high)
                for i, env in enumerate(envs):
                    o, _, terminated, truncated, _ = env.step(actions[i])
                    if terminated or truncated:
                        o, _ = env.reset()
                    obs[i] = o
                steps += NUM_ENVS
            return steps, time.perf_counter() - start

        run(warmup_s)
        machine0, self0, wall0 = machine_busy_seconds(), cpu_seconds(os.getpid()), time.monotonic()
        rates = []
        total_steps = total_s = 0.0
        for k in range(segments):
            steps, seconds = run(duration_s / segments)
            rates.append(steps / seconds)
            total_steps += steps
            total_s += seconds
            progress(f"bare loop segment {k + 1}/{segments}: {rates[-1]:,.0f} env steps/s")
        machine1, self1, wall1 = machine_busy_seconds(), cpu_seconds(os.getpid()), time.monotonic()
        others = None
        if None not in (machine0, machine1, self0, self1):
            others = round(max(0.0, (machine1 - machine0 - (self1 - self0)) / (wall1 - wall0)), 3)
        return {"env_steps_per_s": total_steps / total_s, "other_processes_cores": others, "segment_rates": [round(r, 1) for r in rates],
                "env_steps": int(total_steps), "seconds": round(total_s, 3), "warmup_s": warmup_s}
    finally:
        for env in envs:
            env.close()


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true", help="a version that ends within a minute")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--keep", action="store_true", help="keep the run folder (logs, MCAP)")
    args = parser.parse_args()

    bare_s, bare_warmup, segments = (5.0, 1.0, 2) if args.quick else (24.0, 2.0, 3)
    actor_target_s = 15.0 if args.quick else 75.0
    skip_stats = 1 if args.quick else 3  # regular stats messages counted as warm-up

    load_at_start = os.getloadavg()
    progress(f"bare loop BEFORE the processes (none running): {NUM_ENVS} x {ENV_ID}, {bare_s:.0f} s; "
             f"load average {load_at_start[0]:.2f}")
    bare_before = bare_loop(args.seed, bare_s, bare_warmup, segments)
    progress(f"bare loop before: {bare_before['env_steps_per_s']:,.0f} env steps/s")

    # Size the actor's run from the bare rate: about actor_target_s at ratio 1.
    max_env_steps = int(bare_before["env_steps_per_s"] * actor_target_s) // NUM_ENVS * NUM_ENVS
    run_dir = Path(tempfile.mkdtemp(prefix="zforce-bench-actor-"))
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    run_name = "benchactor"
    common_sets = [
        f"name={run_name}", f"seed={args.seed}", f"env.id={ENV_ID}", f"env.num_envs={NUM_ENVS}",
        f"ppo.hidden={HIDDEN}", "ppo.batch_steps=100000000", "ppo.minibatch_size=64",
        "learner.idle_update_s=1e9", "learner.torch_threads=1", "actor.torch_threads=1",
        "actor.steps_per_version=0", "actor.stats_interval_s=1.0",
    ]
    sets = [a for s in common_sets for a in ("--set", s)]
    preset = "halfcheetah-ppo"
    actor_name = "a0.0"

    from zforce.common.bus import Bus
    from zforce.common.config import BusConfig
    from zforce.common.protocol import ProtocolError, Stats, decode
    from zforce.common.recording import read_log, summarize

    samples: list[dict] = []
    result: dict = {}
    try:
        with Procs(run_dir / "logs") as procs:
            procs.start("learner", "learner", preset, "--run-dir", str(run_dir), "--listen", endpoint, *sets)
            bus = Bus(BusConfig(mode="peer", connect=[endpoint]), run_name)
            try:
                stats_sub = bus.subscribe(bus.topics.stats("actor"), capacity=4096)
                wait_alive(bus, bus.topics.alive("learner"), "the learner", procs)
                procs.start("recorder", "record", preset, "--run-dir", str(run_dir), "--connect", endpoint, *sets)
                wait_alive(bus, bus.topics.alive("recorder"), "the recorder", procs)
                procs.start("actor", "actor", preset, "--run-dir", str(run_dir), "--connect", endpoint,
                            "--name", actor_name, "--seed", str(args.seed),
                            "--set", f"actor.max_env_steps={max_env_steps}", *sets)
                pids = {n: procs.children[n].pid for n in ("actor", "learner", "recorder")}
                deadline = time.monotonic() + 60.0 + 4.0 * actor_target_s
                last_report = 0.0
                while procs.children["actor"].poll() is None:
                    if time.monotonic() > deadline:
                        progress("actor still running past its deadline: stopping it (SIGINT)")
                        procs.stop("actor", timeout_s=30.0)
                        break
                    procs.check_alive("learner", "recorder")
                    got = False
                    for received in stats_sub.drain():
                        try:
                            message = decode(received.payload)
                        except ProtocolError:
                            continue
                        if isinstance(message, Stats) and message.id == actor_name:
                            got = True
                            samples.append(stats_sample(received, message, {
                                **{n: cpu_seconds(p) for n, p in pids.items()}, "bench": cpu_seconds(os.getpid()),
                                "machine": machine_busy_seconds(), "steal": steal_seconds()}))
                    if got and time.monotonic() - last_report > 5.0:
                        last_report = time.monotonic()
                        s = samples[-1]
                        progress(f"actor: {s['steps']:,}/{max_env_steps:,} env steps, "
                                 f"last interval {s['rate'] or 0:,.0f}/s")
                    time.sleep(0.05)
                actor_code = procs.wait("actor", 30.0)
                # the final stats messages may still be on their way
                time.sleep(0.3)
                for received in stats_sub.drain():
                    try:
                        message = decode(received.payload)
                    except ProtocolError:
                        continue
                    if isinstance(message, Stats) and message.id == actor_name:
                        samples.append(stats_sample(received, message, {}))
            finally:
                bus.close()
            learner_code = procs.stop("learner", timeout_s=60.0)
            recorder_code = procs.stop("recorder", timeout_s=60.0)
            progress(f"exit codes: actor {actor_code}, learner {learner_code}, recorder {recorder_code}")

        progress(f"bare loop AFTER the processes stopped: {bare_s:.0f} s")
        bare_after = bare_loop(args.seed, bare_s, bare_warmup, segments)
        progress(f"bare loop after: {bare_after['env_steps_per_s']:,.0f} env steps/s")
        bare_rate = max(bare_before["env_steps_per_s"], bare_after["env_steps_per_s"])

        regular = [s for s in samples if not s["final"]]
        if len(regular) < skip_stats + 2:
            raise RuntimeError(f"only {len(regular)} regular stats messages from the actor; "
                               f"actor log:\n{procs.log_tail('actor')}")
        first, last = regular[skip_stats], regular[-1]
        window_s = (last["t_ns"] - first["t_ns"]) / 1e9
        actor_rate = (last["steps"] - first["steps"]) / window_s
        interval_rates = [(b["steps"] - a["steps"]) / ((b["t_ns"] - a["t_ns"]) / 1e9)
                          for a, b in zip(regular[skip_stats:], regular[skip_stats + 1:])]
        cpu_share = {}
        for name in ("actor", "learner", "recorder", "bench", "machine", "steal"):
            a, b = first["cpu"].get(name), last["cpu"].get(name)
            if a is not None and b is not None:
                cpu_share[name] = round((b - a) / window_s, 3)
        if "machine" in cpu_share:  # what processes not started by this benchmark used
            cpu_share["others"] = round(max(0.0, cpu_share["machine"] - sum(
                v for k, v in cpu_share.items() if k not in ("machine", "steal"))), 3)

        # Cross-check against what the recorder wrote: every env step the actor made is in a chunk.
        summary = summarize(run_dir)
        recorded = summary["actors"].get(actor_name, {})
        final_steps = max((s["steps"] for s in samples if s["final"]), default=None)
        mcap_stats = [m for m in read_log(run_dir, topics=[f"zforce/{run_name}/stats/actor/{actor_name}"])]

        ratio = actor_rate / bare_rate
        result = {
            "benchmark": "actor_throughput",
            "quick": args.quick,
            "figures": {
                "actor_env_steps_per_s": round(actor_rate, 1),
                "cpu_note": ("cores used in the window per process; 'machine' = all busy time incl. "
                             "hypervisor steal, 'steal' = cycles given to other guests, 'others' = "
                             "machine minus this benchmark's processes (other work sharing the cores)"),
                "measurement": ("actor/env_steps from the actor's own stats messages (bus, publish "
                                f"time), from its regular stats message #{skip_stats + 1} to its last "
                                "regular one; learner and recorder processes running"),
                "window_s": round(window_s, 2),
                "window_env_steps": last["steps"] - first["steps"],
                "interval_rates_min_median_max": [round(min(interval_rates), 1),
                                                  round(statistics.median(interval_rates), 1),
                                                  round(max(interval_rates), 1)] if interval_rates else None,
                "cpu_cores_used_in_window": cpu_share,
                "actor_total_env_steps": final_steps,
                "actor_max_env_steps": max_env_steps,
                "recorded_chunks": recorded.get("chunks"),
                "recorded_env_steps": recorded.get("steps"),
                "recorded_missing_seq": len(recorded.get("missing_seq", [])) if recorded else None,
                "recorded_actor_stats_messages": len(mcap_stats),
                "exit_codes": {"actor": actor_code, "learner": learner_code, "recorder": recorder_code},
            },
            "baseline": {
                "definition": (f"bare gymnasium loop in the benchmark process, never concurrent with the "
                               f"zforce processes: measured once BEFORE they start and once AFTER they all "
                               f"stopped; env_steps_per_s is the higher of the two (conservative). "
                               f"{NUM_ENVS} x gym.make('{ENV_ID}'), GaussianPolicy hidden {HIDDEN}, one "
                               "batched policy.act per step, same action clipping, torch threads 1, no "
                               "chunks, no publishing"),
                "env_steps_per_s": round(bare_rate, 1),
                "before": {**bare_before, "env_steps_per_s": round(bare_before["env_steps_per_s"], 1)},
                "after": {**bare_after, "env_steps_per_s": round(bare_after["env_steps_per_s"], 1)},
            },
            "ratio": round(ratio, 4),
            "ratio_definition": "actor_env_steps_per_s / baseline env_steps_per_s",
            "ratio_vs_bare_before": round(actor_rate / bare_before["env_steps_per_s"], 4),
            "ratio_vs_bare_after": round(actor_rate / bare_after["env_steps_per_s"], 4),
            "loadavg_at_start": load_at_start,
            "target": f">= {TARGET}",
            "meets_target": ratio >= TARGET,
            "setup": {"env_id": ENV_ID, "num_envs": NUM_ENVS, "policy_hidden": HIDDEN, "behaviour": "ppo",
                      "chunk_length": 64, "bus": "Zenoh peer mode over tcp/127.0.0.1, "
                      "learner listening on a free port", "processes": ["learner (no updates)", "recorder", "actor"],
                      "note": ("the learner (decoding and queueing every chunk) and the recorder (MCAP, "
                               "zstd) run during the actor measurement and share the machine's cores "
                               "with it; see cpu_cores_used_in_window. With updates off the learner's "
                               "queue grows without bound and Intake.drop_stale, called on every "
                               "loop pass, scans all of it, so the learner's CPU use grows over the run "
                               "(more than a learner that trains would spend on intake)")},
            "machine": machine(),
            "date": now_iso(),
            "seeds": {"seed": args.seed, "actor_seed": args.seed, "bare_env_seeds": f"{args.seed}..{args.seed + NUM_ENVS - 1}"},
            "command": command(),
            "run_dir": str(run_dir) if args.keep else None,
        }
    finally:
        if not args.keep:
            shutil.rmtree(run_dir, ignore_errors=True)
    progress(f"actor {result['figures']['actor_env_steps_per_s']:,.0f} env steps/s vs bare "
             f"{result['baseline']['env_steps_per_s']:,.0f}: ratio {result['ratio']:.3f}")
    emit(result)
    return 0


if __name__ == "__main__":
    sys.exit(main())
