"""The fault matrix: one real ``zforce launch debug`` run per fault, and what each one lost.

Each row starts a whole run (learner, recorder, 2 actors over Zenoh on 127.0.0.1), waits until
it trains, injects one fault, lets the run finish, and then checks the run folder against itself
(``--preset debug-mbrl``: the model-based loop, one MPC and one exploration actor, the model
and the policy stream; "actor" faults hit the MPC actor, the first started):

- ``published``: per actor incarnation, the chunks it says it published (its last stats message
  in the log, ``actor/chunks_published``; a killed incarnation's last report is a lower bound);
- ``in log``: distinct ``(actor, seq)`` in the MCAP log (``zforce inspect``'s reading);
- ``in ledgers``: distinct ``(actor, seq)`` in the union of the learner's ledgers and journals;
- ``lost``: published but not in the log, plus in the log but in no ledger. Goal: 0 in every row.

The outcome column is the launcher's exit code and stop reason, the restarts it made, and what
it reported as lost (``summary.json["lost"]``); for debug-mbrl also the replay ratio as run
(``mbrl/updates_per_chunk``, the preset asks 0.5) and the model updates still owed at the end.

    python bench/faults.py             # every fault (about 6 minutes on 2 cores)
    python bench/faults.py --quick     # kill -9 of an actor and a junk burst (about 30 s)
    python bench/faults.py --only "SIGSTOP recorder 20 s"
    python bench/faults.py --preset debug-mbrl --env-steps 20000

Progress on stderr; the last stdout line is one JSON object (bench/results/faults.json); ``--table``
prints the README's markdown table from such a file.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import msgpack

from _common import command, emit, free_port, machine, now_iso, progress
from zforce.common.bus import Bus
from zforce.common.config import BusConfig
from zforce.common.protocol import Stats, Weights, decode, encode, peek
from zforce.common.recording import read_log, summarize
from zforce.common.weights import bytes_to_state, state_to_bytes
from zforce.learner.journal import journal_paths, read_journal

REPO = Path(__file__).resolve().parent.parent
# Each preset's weight streams; its run name (the topics' <run>) is its own name.
PRESETS = {"debug": ("policy",), "debug-mbrl": ("policy", "model")}
RUN = "debug"                      # the preset of this invocation (main sets it)
STOP_S = 20.0


# ------------------------------------------------------------------------------- processes
def role_pids(run_dir: Path) -> dict[str, list[int]]:
    """The live processes of a run, by role (``learner``, ``record``, ``actor``), from /proc."""
    out: dict[str, list[int]] = {}
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            argv = (entry / "cmdline").read_bytes().split(b"\0")
        except OSError:
            continue
        argv = [a.decode(errors="replace") for a in argv if a]
        if "zforce.deploy.cli" not in argv or str(run_dir) not in argv:
            continue
        role = argv[argv.index("zforce.deploy.cli") + 1]
        if role != "launch":
            out.setdefault(role, []).append(int(entry.name))
    return out


def signal_role(run_dir: Path, role: str, sig: int) -> int:
    pids = sorted(role_pids(run_dir).get(role, []))
    if not pids:
        raise RuntimeError(f"no live {role} process in {run_dir}")
    os.kill(pids[0], sig)
    return pids[0]


def pause_role(run_dir: Path, role: str, seconds: float = STOP_S) -> None:
    pid = signal_role(run_dir, role, signal.SIGSTOP)
    try:
        time.sleep(seconds)
    finally:
        try:
            os.kill(pid, signal.SIGCONT)
        except ProcessLookupError:
            pass  # the launcher found it hung (its liveliness token went) and killed it


# ------------------------------------------------------------------------------- attacks
def with_bus(port: int, action) -> None:
    bus = Bus(BusConfig(connect=[f"tcp/127.0.0.1:{port}"]), RUN)
    try:
        time.sleep(0.5)  # let the session join the mesh
        action(bus)
    finally:
        bus.close()


def junk_burst(bus: Bus, puts: int = 200_000) -> None:
    """Many tiny puts on keys nobody uses, DROP congestion, as fast as the session takes them."""
    junk = bus.publisher(bus.topics.key("junk", "x"), reliable=False)
    stats = bus.publisher(bus.topics.stats("junk", "x"), reliable=False)
    for i in range(puts):
        (junk if i % 2 else stats).put(b"j")


def poisoned_weights(bus: Bus) -> None:
    """Well-formed weights messages that lie, on every stream the run has (debug: policy;
    debug-mbrl: the model the MPC actor plans with, and the policy): NaN tensors with a correct
    digest, wrong shapes."""
    for stream in PRESETS[RUN]:
        reply = bus.query(bus.topics.latest(stream), timeout_s=5.0)
        held = decode(reply[0].payload)
        state = bytes_to_state(held.data)
        publisher = bus.publisher(bus.topics.weights(stream))
        nan = {k: (v * float("nan")) if v.is_floating_point() else v for k, v in state.items()}
        wrong = {k: v.reshape(-1)[:1].clone() for k, v in state.items()}
        for forged in (nan, wrong):
            data = state_to_bytes(forged)
            publisher.put(encode(Weights(name=stream, version=held.version + 1000, data=data,
                                         sha256=hashlib.sha256(data).hexdigest(), config=held.config)))
            time.sleep(0.2)


def poisoned_stats(bus: Bus) -> None:
    """Stats with strings, NaN and infinities where numbers belong, a forged learner/done, and
    learner/hold/<behaviour> that is no bool (the actors refuse it: rejected/hold_bad_value)."""
    lies = {"learner/received_steps": "many", "learner/updates": float("nan"), "learner/version": float("inf"),
            "learner/done": True, "learner/hold/mpc": 1, "learner/hold/explore": 1, "actor/env_steps": "x", "rate/env_steps_per_s": -1e308,
            "lost/recorder/traj/a0.0": "none"}
    for role, id in (("learner", "0"), ("actor", "a0.0"), ("recorder", "0")):
        publisher = bus.publisher(bus.topics.stats(role, id), reliable=False)
        for _ in range(20):
            publisher.put(encode(Stats(role=role, id=id, metrics=dict(lies))))
            time.sleep(0.01)


def garbage_traj(bus: Bus) -> None:
    evil = bus.publisher(bus.topics.traj("evil"))
    for payload in [b"", b"\x00garbage", os.urandom(300), msgpack.packb({"v": 1, "kind": "traj", "actor": "a0.0",
                                                                          "seq": 0})] * 5:
        evil.put(payload)


FAULTS = {
    "kill -9 actor": lambda run_dir, port: signal_role(run_dir, "actor", signal.SIGKILL),
    "kill -9 learner": lambda run_dir, port: signal_role(run_dir, "learner", signal.SIGKILL),
    "kill -9 recorder": lambda run_dir, port: signal_role(run_dir, "record", signal.SIGKILL),
    f"SIGSTOP actor {STOP_S:.0f} s": lambda run_dir, port: pause_role(run_dir, "actor"),
    f"SIGSTOP learner {STOP_S:.0f} s": lambda run_dir, port: pause_role(run_dir, "learner"),
    f"SIGSTOP recorder {STOP_S:.0f} s": lambda run_dir, port: pause_role(run_dir, "record"),
    "junk burst (200k puts)": lambda run_dir, port: with_bus(port, junk_burst),
    "poisoned weights": lambda run_dir, port: with_bus(port, poisoned_weights),
    "poisoned stats": lambda run_dir, port: with_bus(port, poisoned_stats),
    "garbage on traj/": lambda run_dir, port: with_bus(port, garbage_traj),
}
QUICK = ["kill -9 actor", "junk burst (200k puts)"]


# ------------------------------------------------------------------------------- accounting
def published_per_actor(run_dir: Path) -> dict[str, int]:
    """What each actor incarnation published: the count its own log ends with ("actor a0.0
    stopped: ... N chunks") when it stopped cleanly, else the highest ``actor/chunks_published``
    it reported on the bus (a lower bound for a killed incarnation)."""
    out: dict[str, int] = {}
    for path in (run_dir / "logs").glob("a*.log"):
        match = re.search(r"actor (\S+) stopped: \d+ env steps, (\d+) chunks", path.read_text(errors="replace"))
        if match:
            out[match.group(1)] = int(match.group(2))
    stopped = set(out)
    for message in read_log(run_dir, topics=[f"zforce/{RUN}/stats/actor/*"]):
        try:
            stats = decode(message.payload)
        except Exception:
            continue
        value = stats.metrics.get("actor/chunks_published")
        if (isinstance(value, int) and not isinstance(value, bool) and message.key.endswith("/" + stats.id)
                and stats.id not in stopped):
            out[stats.id] = max(out.get(stats.id, 0), value)
    return out


def ledger_pairs(run_dir: Path) -> set[tuple[str, int]]:
    """Every (actor, seq) any learner incarnation booked: its ledgers, and the journals (which
    hold a killed incarnation's outcomes too)."""
    pairs: set[tuple[str, int]] = set()
    for path in run_dir.glob("learner-ledger*.json"):
        for actor, outcomes in json.loads(path.read_text()).get("actors", {}).items():
            for seqs in outcomes.values():
                pairs.update((actor, seq) for seq in seqs)
    for path in journal_paths(run_dir):
        for actor, seqs in read_journal(path)[1].items():
            pairs.update((actor, seq) for seq in seqs)
    return pairs


def log_pairs(run_dir: Path) -> set[tuple[str, int]]:
    pairs = set()
    for message in read_log(run_dir, topics=[f"zforce/{RUN}/traj/*"]):
        header = peek(message.payload)
        if header is not None and header.actor is not None and header.seq is not None:
            if message.key.endswith("/" + header.actor) and header.actor.startswith("a"):
                pairs.add((header.actor, header.seq))
    return pairs


def account(run_dir: Path) -> dict:
    published = published_per_actor(run_dir)
    in_log = log_pairs(run_dir)
    in_ledgers = ledger_pairs(run_dir)
    not_logged = sum(1 for actor, n in published.items() for seq in range(n) if (actor, seq) not in in_log)
    not_booked = len(in_log - in_ledgers)
    inspect = summarize(run_dir)
    return {"published": sum(published.values()), "in_log": len(in_log), "in_ledgers": len(in_log & in_ledgers),
            "published_not_in_log": not_logged, "in_log_not_in_ledgers": not_booked,
            "lost": not_logged + not_booked,
            "log_missing_seq": sum(len(a["missing_seq"]) for a in inspect["actors"].values()),
            "log_truncated": inspect["truncated"]}


# ------------------------------------------------------------------------------- one row
def run_row(fault: str, out_dir: Path, env_steps: int, settle_s: float) -> dict:
    run_dir = out_dir / fault.replace(" ", "_").replace("/", "").replace("(", "").replace(")", "")
    shutil.rmtree(run_dir, ignore_errors=True)
    port = free_port()
    log_path = out_dir / f"{run_dir.name}.log"
    argv = [sys.executable, "-m", "zforce.deploy.cli", "launch", RUN, "--run-dir", str(run_dir),
            "--env-steps", str(env_steps), "--set", f"launch.port={port}", "--set", "launch.max_wall_s=240"]
    progress(f"{fault}: starting {run_dir}")
    started = time.monotonic()
    with open(log_path, "w") as out:
        launcher = subprocess.Popen(argv, cwd=REPO, stdout=out, stderr=subprocess.STDOUT, start_new_session=True)
    injected: dict = {}
    try:
        deadline = time.monotonic() + 90
        while "weights v" not in log_path.read_text() and time.monotonic() < deadline and launcher.poll() is None:
            time.sleep(0.2)
        time.sleep(settle_s)
        injected["at_s"] = round(time.monotonic() - started, 1)
        if launcher.poll() is not None:
            injected["error"] = "the run ended before the fault could be injected"

        def inject() -> None:
            try:
                FAULTS[fault](run_dir, port)
            except Exception as exc:  # the fault could not be injected: the row says so
                injected["error"] = f"fault not injected: {exc!r}"

        thread = threading.Thread(target=inject, daemon=True)
        thread.start()
        thread.join(STOP_S + 60)
        code = launcher.wait(300)
    except subprocess.TimeoutExpired:
        os.killpg(launcher.pid, signal.SIGKILL)
        code = launcher.wait()
        injected["error"] = "the launcher did not finish within its time: killed"
    finally:
        for pids in role_pids(run_dir).values():  # nothing of the run may outlive it
            for pid in pids:
                injected.setdefault("left_running", []).append(pid)
                os.kill(pid, signal.SIGKILL)
    wall = time.monotonic() - started
    summary = json.loads((run_dir / "summary.json").read_text()) if (run_dir / "summary.json").exists() else {}
    learner = summary.get("learner") or {}
    row = {"fault": fault, "exit_code": code, "stop_reason": summary.get("stop_reason"),
           "restarts": summary.get("restarts"), "reported_lost": summary.get("lost"),
           "wall_s": round(wall, 1), **injected, **account(run_dir)}
    if "mbrl/updates_per_chunk" in learner:  # the model-based loop: the replay ratio as run
        row.update({"updates_per_chunk": learner["mbrl/updates_per_chunk"],
                    "updates_owed": learner.get("mbrl/updates_owed"),
                    "updates_at_finish": learner.get("count/updates_at_finish", 0),
                    # the most owed since the learner first caught up (None: it never did), and how
                    # long each actor waited for it (learner/hold/<behaviour>)
                    "updates_owed_max": learner.get("mbrl/updates_owed_max"),
                    "hold_waited_s": {name: stats.get("mpc/hold_waited_s", stats.get("explore/hold_waited_s"))
                                      for name, stats in (summary.get("actors") or {}).items()},
                    "rejected_by_actors": {name: {k: v for k, v in stats.items() if k.startswith("rejected/") and v}
                                           for name, stats in (summary.get("actors") or {}).items()}})
    # What the run itself reported lost counts even where this script's own reading finds less.
    row["lost"] = max(row["lost"], sum((row["reported_lost"] or {}).values()))
    progress(f"{fault}: exit {code}, lost {row['lost']} ({row['published']} published, {row['in_log']} in log, "
             f"{row['in_ledgers']} booked) in {wall:.0f} s")
    return row


# ------------------------------------------------------------------------------- table
def table(result: dict) -> str:
    ratio = any("updates_per_chunk" in row for row in result["rows"])
    lines = ["| fault | outcome | restarts | published | in log | booked by the learner | lost |"
             + (" model updates a chunk (owed at the end; most owed during the run) |" if ratio else ""),
             "|---|---|---|---|---|---|---|" + ("---|" if ratio else "")]
    for row in result["rows"]:
        made = row.get("restarts") or {}
        restarts = ", ".join([f"actor slot {slot}: {n}" for slot, n in (made.get("actors") or {}).items()]
                             + [f"{role}: {made[role]}" for role in ("learner", "recorder") if made.get(role)]) or "none"
        outcome = f"exit {row['exit_code']}" + ("" if row["exit_code"] == 0 else f": {row.get('stop_reason') or '?'}")
        if row.get("reported_lost"):
            outcome += f"; reported lost {row['reported_lost']}"
        if row.get("error"):
            outcome += f"; {row['error']}"
        lines.append(f"| {row['fault']} | {outcome} | {restarts} | {row['published']} | {row['in_log']} | "
                     f"{row['in_ledgers']} | {row['lost']} |"
                     + (f" {row['updates_per_chunk']:.2f} ({row['updates_owed']}; {row.get('updates_owed_max')}) |"
                        if ratio else ""))
    return "\n".join(lines)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help=f"only {', '.join(QUICK)}, smaller budget")
    parser.add_argument("--preset", choices=PRESETS, default="debug",
                        help="the run each fault hits (debug-mbrl: the model-based loop)")
    parser.add_argument("--only", action="append", default=[], help="run only this fault (repeatable)")
    parser.add_argument("--env-steps", type=int, default=0, help="budget per run (default 100000; quick 12000)")
    parser.add_argument("--out", help="scratch folder for the run folders (default: a temporary one)")
    parser.add_argument("--table", metavar="JSON", help="print the README table from a result file and exit")
    args = parser.parse_args()
    global RUN
    RUN = args.preset
    if args.table:
        print(table(json.loads(Path(args.table).read_text().strip().splitlines()[-1])))
        return 0
    faults = args.only or (QUICK if args.quick else list(FAULTS))
    unknown = [f for f in faults if f not in FAULTS]
    if unknown:
        parser.error(f"unknown fault {unknown[0]!r} (known: {', '.join(FAULTS)})")
    env_steps = args.env_steps or (12_000 if args.quick else 100_000)
    out_dir = Path(args.out) if args.out else Path(tempfile.mkdtemp(prefix="zforce-faults-"))
    out_dir.mkdir(parents=True, exist_ok=True)
    rows = [run_row(fault, out_dir, env_steps, settle_s=2.0 if args.quick else 5.0) for fault in faults]
    emit({"benchmark": "faults", "command": command(), "date": now_iso(), "machine": machine(),
          "env_steps": env_steps, "preset": RUN, "rows": rows,
          "lost_total": sum(row["lost"] for row in rows),
          "all_completed": all(row["exit_code"] == 0 for row in rows)})
    return 0


if __name__ == "__main__":
    sys.exit(main())
