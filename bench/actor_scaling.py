"""Actor scaling: env steps/s the learner receives with 1, 2, 4, 8 actor processes, on one host
and across a host boundary (two network namespaces joined by a veth pair).

Every process is real (``python -m zforce.deploy.cli ...``). Host A (a network namespace this
script creates, 10.231.X.1) runs ``zforce router``, ``zforce learner`` and ``zforce record``;
the N actors run on host A too (``one-host``) or on host B (10.231.X.2, ``two-hosts``), where
they reach A only through the veth pair and the router, as actors on a second machine do. The
preset is ``halfcheetah-ppo`` (8 envs per actor, chunks of 64 steps; the PPO policy of
version 0 acts) with ``actor.steps_per_version = 0`` (no waiting for new weights) and the
learner's PPO updates off, so the figure
is what the actors, the bus and the learner's intake sustain, not how fast PPO trains. Each
actor runs ``--steps`` env steps and exits; the rate is the slope of the learner's own
``learner/received_steps`` (its stats in the MCAP log) between 20 % and 80 % of the total.

On this 2-core machine, N > 2 actors oversubscribe the cores (with the router, learner and
recorder beside them): the figure past N = 2 is the overhead of more processes than cores.
The two-hosts/one-host ratio at the same N is the measured cost of the host boundary (here a
veth pair in the same kernel: the TCP path, not a real NIC's bandwidth or latency).

    python bench/actor_scaling.py --out bench/results/actor_scaling.json     # needs root (ip netns)
    python bench/actor_scaling.py --quick
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import msgpack

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from bench._common import command, emit, machine, now_iso, progress  # noqa: E402
from tests.test_multihost import Hosts  # noqa: E402  (the namespace pair the multi-host tests use)

REPO = Path(__file__).resolve().parent.parent
PRESET = "halfcheetah-ppo"
PORT = 7447
SETS = ["actor.behaviour=ppo", "actor.steps_per_version=0", "learner.torch_threads=1", "learner.stats_interval_s=0.25", "learner.env_steps=1000000000000",
        "ppo.batch_steps=100000000", "learner.idle_update_s=1e9", "learner.max_policy_lag=1000000000"]


class Namespaces(Hosts):
    """Host A and host B (tests/test_multihost.py's two namespaces and veth pair), removed on exit."""

    def __enter__(self) -> "Namespaces":
        try:
            self.create()
        except BaseException:
            self.destroy()
            raise
        return self

    def __exit__(self, *exc) -> None:
        self.destroy()


class Started:
    """Processes inside the namespaces, each its own process group; all killed on exit."""

    def __init__(self, spaces: Namespaces, logs: Path):
        self.spaces, self.logs = spaces, logs
        logs.mkdir(parents=True, exist_ok=True)
        self.children: dict[str, subprocess.Popen] = {}

    def start(self, host: str, name: str, *args: str) -> subprocess.Popen:
        with open(self.logs / f"{name}.log", "w") as out:
            process = subprocess.Popen(
                ["ip", "netns", "exec", self.spaces.ns[host], sys.executable, "-m", "zforce.deploy.cli", *args],
                cwd=REPO, stdout=out, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, start_new_session=True,
                env=dict(os.environ, PYTHONUNBUFFERED="1", OMP_NUM_THREADS="1"))
        self.children[name] = process
        return process

    def wait_line(self, name: str, needle: str, timeout: float = 120) -> None:
        deadline = time.monotonic() + timeout
        path = self.logs / f"{name}.log"
        while time.monotonic() < deadline:
            if needle in path.read_text(errors="replace"):
                return
            if self.children[name].poll() is not None:
                break
            time.sleep(0.2)
        raise RuntimeError(f"{name}: no {needle!r}: {path.read_text(errors='replace')[-2000:]}")

    def stop(self, name: str, timeout: float = 90) -> int | None:
        process = self.children[name]
        if process.poll() is None:
            os.killpg(process.pid, signal.SIGINT)
            try:
                process.wait(timeout)
            except subprocess.TimeoutExpired:
                os.killpg(process.pid, signal.SIGKILL)
                process.wait()
        return process.returncode

    def __enter__(self) -> "Started":
        return self

    def __exit__(self, *exc) -> None:
        for process in self.children.values():
            if process.poll() is None:
                try:
                    os.killpg(process.pid, signal.SIGKILL)
                except ProcessLookupError:
                    pass
                process.wait()


def received_rate(run_dir: Path) -> dict:
    """The slope of the learner's received env steps between 20 % and 80 % of its final count."""
    from zforce.common.recording import read_log

    series = []
    for message in read_log(sorted(run_dir.glob("log-*.mcap")), topics=["zforce/*/stats/learner/*"]):
        metrics = msgpack.unpackb(message.payload, raw=False).get("metrics", {})
        if "learner/received_steps" in metrics:
            series.append((message.log_time_ns / 1e9, metrics["learner/received_steps"]))
    if len(series) < 3:
        raise RuntimeError(f"too few learner stats in {run_dir}")
    total = series[-1][1]
    low = next(p for p in series if p[1] >= 0.2 * total)
    high = next(p for p in series if p[1] >= 0.8 * total)
    return {"steps_per_s": (high[1] - low[1]) / max(high[0] - low[0], 1e-9), "received_steps": total}


def measure(root: Path, placement: str, n: int, steps: int) -> dict:
    run_dir = root / f"{placement}-{n}"
    sets = [a for s in SETS for a in ("--set", s)]
    with Namespaces() as spaces, Started(spaces, run_dir / "logs") as procs:
        endpoint = f"tcp/{spaces.addr['A']}:{PORT}"
        procs.start("A", "router", "router", "--listen", endpoint)
        procs.wait_line("router", "listening on", 60)
        time.sleep(1.0)
        # Client mode everywhere: every sample goes through the router, as across machines.
        client = ["--connect", endpoint, "--mode", "client", *sets]
        procs.start("A", "learner", "learner", PRESET, "--run-dir", str(run_dir), *client)
        procs.start("A", "recorder", "record", PRESET, "--run-dir", str(run_dir), *client)
        procs.wait_line("learner", "learner up")
        procs.wait_line("recorder", "recorder up")
        host = "A" if placement == "one-host" else "B"
        actors = [procs.start(host, f"actor{i}", "actor", PRESET, "--run-dir", str(run_dir), *client,
                              "--name", f"s{i}.0", "--seed", str(i), "--set", f"actor.max_env_steps={steps}")
                  for i in range(n)]
        codes = [actor.wait(60 + steps * n / 200) for actor in actors]
        time.sleep(2.0)
        learner_code = procs.stop("learner")
        recorder_code = procs.stop("recorder")
        procs.stop("router")
    out = received_rate(run_dir)
    book = json.loads((run_dir / "learner-ledger.json").read_text())
    booked = sum(len(seqs) for entry in book["actors"].values() for seqs in entry.values())
    out.update({"actors": n, "placement": placement, "actor_exit_codes": codes, "learner_exit": learner_code,
                "recorder_exit": recorder_code, "chunks_booked": booked, "rejected": book["rejected"],
                "due_steps": n * steps})
    return out


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true", help="N = 1, 2 and 8000 steps per actor")
    parser.add_argument("--actors", default="1,2,4,8")
    parser.add_argument("--steps", type=int, default=24000, help="env steps per actor")
    parser.add_argument("--out", type=Path)
    args = parser.parse_args()
    if os.geteuid() != 0:
        print("actor_scaling: needs root to create network namespaces (ip netns)", file=sys.stderr)
        return 2
    ns = [1, 2] if args.quick else [int(n) for n in args.actors.split(",")]
    steps = 8000 if args.quick else args.steps
    root = Path(tempfile.mkdtemp(prefix="actor-scaling-"))
    rows = {}
    for n in ns:
        for placement in ("one-host", "two-hosts"):  # taking turns: a slow spell hits both alike
            rows[f"{placement}-{n}"] = row = measure(root, placement, n, steps)
            progress(f"{placement} N={n}: {row['steps_per_s']:.0f} env steps/s received "
                     f"({row['received_steps']} of {row['due_steps']}; exits {row['actor_exit_codes']})")
    boundary = {str(n): rows[f"two-hosts-{n}"]["steps_per_s"] / rows[f"one-host-{n}"]["steps_per_s"] for n in ns}
    result = {"bench": "actor_scaling", "quick": args.quick, "preset": PRESET, "sets": SETS, "steps_per_actor": steps,
              "rows": rows, "two_hosts_over_one_host": boundary,
              "scaling_vs_1_actor": {p: {str(n): rows[f"{p}-{n}"]["steps_per_s"] / rows[f"{p}-{ns[0]}"]["steps_per_s"]
                                         for n in ns} for p in ("one-host", "two-hosts")},
              "command": command(), "machine": machine(), "date": now_iso()}
    shutil.rmtree(root, ignore_errors=True)
    emit(result, args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
