"""``zforce launch``: start learner, recorder and N actors from one config, watch, stop in order.

Start order: learner (it listens on 127.0.0.1), recorder (connects; it must be subscribed before
any data flows), then the actors. Stop order: actors (they flush unfinished chunks), learner (it
drains, checkpoints, writes its ledger), recorder (it drains, closes the MCAP file). Children run
in their own process group, so a Ctrl-C reaches only the launcher, which then stops them in that
order. An actor that dies is restarted as a new incarnation (bounded retries, logged).
"""

from __future__ import annotations

import dataclasses
import json
import logging
import signal
import socket
import subprocess
import time
from pathlib import Path

from zforce.common.bus import Bus
from zforce.common.config import BusConfig, RunConfig, dumps_toml, to_dict
from zforce.common.protocol import EpisodeSummary, ProtocolError, Stats, decode
from zforce.deploy.processes import log_tail, spawn_role, stop_processes

log = logging.getLogger(__name__)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def default_run_dir(config: RunConfig) -> Path:
    return Path(config.run_dir or f"runs/{config.name}-{time.strftime('%Y%m%d-%H%M%S')}")


@dataclasses.dataclass
class Child:
    role: str
    name: str
    process: subprocess.Popen
    slot: int = -1
    incarnation: int = 0


class Launcher:
    def __init__(self, config: RunConfig, run_dir: Path, resume: bool = False):
        self.config = config
        self.run_dir = run_dir
        self.resume = resume
        self.children: dict[str, Child] = {}
        self.restarts: dict[int, int] = {}
        self.stopping = False
        self.stop_reason = ""
        self.actor_stats: dict[str, dict] = {}
        self.learner_stats: dict = {}
        self.recorder_stats: dict = {}
        self.returns: list[float] = []
        self.episodes = 0
        self.events: list[dict] = []

    # ---------------------------------------------------------------------------- children
    def _spawn(self, role: str, name: str, extra: list[str], slot: int = -1, incarnation: int = 0) -> Child:
        process = spawn_role(role, name, self.run_dir, extra)
        child = Child(role, name, process, slot, incarnation)
        self.children[name] = child
        self.events.append({"t": time.time(), "event": "start", "name": name, "pid": process.pid})
        return child

    def _next_incarnation(self, slot: int) -> int:
        """Incarnations count up per slot for the life of the run folder, across launches
        (``--resume``), so an actor name, and so every (actor, seq), is never reused."""
        path = self.run_dir / "incarnations.json"
        counters = json.loads(path.read_text()) if path.exists() else {}
        incarnation = counters.get(str(slot), -1) + 1
        counters[str(slot)] = incarnation
        path.write_text(json.dumps(counters))
        return incarnation

    def _spawn_actor(self, slot: int) -> Child:
        incarnation = self._next_incarnation(slot)
        name = f"a{slot}.{incarnation}"
        seed = self.config.seed * 1_000_003 + slot * 7919 + incarnation * 104_729
        return self._spawn("actor", name, ["--connect", self.endpoint, "--name", name, "--seed", str(seed)],
                           slot=slot, incarnation=incarnation)

    def _log_path(self, child: Child) -> Path:
        return self.run_dir / "logs" / f"{child.name}.log"

    def _stop(self, children: list[Child], timeout_s: float = 60.0) -> None:
        stop_processes({child.name: child.process for child in children}, timeout_s)

    # ---------------------------------------------------------------------------- bus
    def _watch(self) -> None:
        for received in self.stats_sub.drain(10_000):
            try:
                message = decode(received.payload)
            except ProtocolError:
                continue
            if isinstance(message, Stats):
                if message.role == "actor":
                    self.actor_stats[message.id] = message.metrics
                elif message.role == "learner":
                    self.learner_stats = message.metrics
                elif message.role == "recorder":
                    self.recorder_stats = message.metrics
        for received in self.episode_sub.drain(10_000):
            try:
                message = decode(received.payload)
            except ProtocolError:
                continue
            if isinstance(message, EpisodeSummary):
                self.returns.append(message.episode_return)
                self.returns = self.returns[-100:]
                self.episodes += 1

    def _wait_for(self, key: str, what: str, timeout_s: float = 60.0) -> None:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self.bus.alive(key, timeout_s=0.5):
                return
            for child in self.children.values():
                if child.process.poll() is not None:
                    raise SystemExit(f"{child.name} exited with {child.process.returncode} during start-up; "
                                     f"see {self._log_path(child)}\n{log_tail(self._log_path(child))}")
            time.sleep(0.1)
        raise SystemExit(f"{what} did not come up within {timeout_s:.0f} s")

    def progress(self, elapsed: float) -> str:
        steps = sum(int(s.get("actor/env_steps") or 0) for s in self.actor_stats.values())
        rate = sum(float(s.get("rate/env_steps_per_s") or 0) for name, s in self.actor_stats.items()
                   if name in self.children and self.children[name].process.poll() is None)
        ls = self.learner_stats
        mean_return = sum(self.returns) / len(self.returns) if self.returns else float("nan")
        live = sum(1 for c in self.children.values() if c.role == "actor" and c.process.poll() is None)
        return (f"[{elapsed:7.1f}s] env steps {steps:,} ({rate:,.0f}/s) | learner received "
                f"{int(ls.get('learner/received_steps', 0)):,} | episodes {self.episodes} | return "
                f"{mean_return:.2f} | updates {ls.get('learner/updates', 0)} | weights v{ls.get('learner/version', 0)}"
                f" | rejected {ls.get('learner/rejected', 0)} dropped {ls.get('learner/dropped', 0)}"
                f" | actors {live}/{self.config.launch.actors} | recorded {self.recorder_stats.get('recorder/messages', 0)}")

    # ---------------------------------------------------------------------------- main loop
    def run(self) -> int:
        cfg = self.config
        self.run_dir.mkdir(parents=True, exist_ok=True)
        (self.run_dir / "config.toml").write_text(dumps_toml(cfg))
        (self.run_dir / "config.json").write_text(json.dumps(to_dict(cfg), indent=1))
        port = cfg.launch.port or free_port()
        self.endpoint = f"tcp/127.0.0.1:{port}"
        print(f"zforce: run {cfg.name} in {self.run_dir} (bus {self.endpoint})", flush=True)
        self.bus = Bus(BusConfig(mode="peer", connect=[self.endpoint]), cfg.name)
        self.stats_sub = self.bus.subscribe(self.bus.topics.stats(), capacity=4096, ring=True)
        self.episode_sub = self.bus.subscribe(self.bus.topics.episodes(), capacity=65536)

        def on_signal(signum, frame):
            if not self.stopping:
                self.stopping, self.stop_reason = True, f"signal {signal.Signals(signum).name}"
                print("\nzforce: stopping (actors, then learner, then recorder) ...", flush=True)

        signal.signal(signal.SIGINT, on_signal)
        signal.signal(signal.SIGTERM, on_signal)
        code = 0
        try:
            self._spawn("learner", "learner", ["--listen", self.endpoint] + (["--resume"] if self.resume else []))
            self._wait_for(self.bus.topics.alive("learner"), "the learner")
            self._spawn("record", "recorder", ["--connect", self.endpoint])
            self._wait_for(self.bus.topics.alive("recorder"), "the recorder")
            for slot in range(cfg.launch.actors):
                self._spawn_actor(slot)
            code = self._supervise()
        finally:
            actors = [c for c in self.children.values() if c.role == "actor"]
            self._stop(actors)
            self._stop([c for c in self.children.values() if c.role == "learner"])
            self._stop([c for c in self.children.values() if c.role == "record"])
            self._watch()
            summary = {"run_dir": str(self.run_dir), "stop_reason": self.stop_reason,
                       "learner": self.learner_stats, "actors": self.actor_stats,
                       "recorder": self.recorder_stats, "restarts": self.restarts,
                       "exit_codes": {n: c.process.returncode for n, c in self.children.items()},
                       "events": self.events}
            (self.run_dir / "summary.json").write_text(json.dumps(summary, indent=1, default=str))
            self.bus.close()
            failed = [n for n, c in self.children.items() if c.role != "actor" and c.process.returncode not in (0,)]
            if failed and code == 0:
                code = 1
                print(f"zforce: {', '.join(failed)} exited with an error; see {self.run_dir / 'logs'}", flush=True)
        print(f"zforce: run folder {self.run_dir} ({self.stop_reason})", flush=True)
        return code

    def _supervise(self) -> int:
        cfg = self.config
        started = time.monotonic()
        last_progress = 0.0
        while not self.stopping:
            time.sleep(0.1)
            self._watch()
            elapsed = time.monotonic() - started
            for child in list(self.children.values()):
                code = child.process.poll()
                if code is None:
                    continue
                if child.role != "actor":
                    self.stopping, self.stop_reason = True, f"{child.name} exited with {code}"
                    print(f"zforce: {child.name} exited with {code}; stopping the run "
                          f"(its log, {self._log_path(child)}, ends:)\n{log_tail(self._log_path(child))}", flush=True)
                    return 1
                if code != 0:
                    self.events.append({"t": time.time(), "event": "exit", "name": child.name, "code": code})
                    del self.children[child.name]
                    used = self.restarts.get(child.slot, 0)
                    if used >= cfg.launch.max_restarts:
                        log.error("actor slot %d died %d times: not restarting", child.slot, used + 1)
                        print(f"zforce: actor slot {child.slot} died too often; running without it", flush=True)
                        continue
                    self.restarts[child.slot] = used + 1
                    print(f"zforce: {child.name} died (exit {code}); restarting slot {child.slot} "
                          f"({used + 1}/{cfg.launch.max_restarts})", flush=True)
                    self._spawn_actor(child.slot)
            if self.learner_stats.get("learner/done"):  # the learner owns the stop condition
                budget = self.learner_stats.get("learner/budget")
                self.stopping, self.stop_reason = True, "the learner finished its training budget" + (
                    f" ({budget})" if isinstance(budget, str) else "")
            elif cfg.launch.max_wall_s and elapsed >= cfg.launch.max_wall_s:
                self.stopping, self.stop_reason = True, f"wall-clock limit {cfg.launch.max_wall_s:.0f} s"
            elif not any(c.role == "actor" and c.process.poll() is None for c in self.children.values()):
                self.stopping, self.stop_reason = True, "no actor left running"
            if time.monotonic() - last_progress >= cfg.launch.progress_interval_s:
                print(self.progress(elapsed), flush=True)
                last_progress = time.monotonic()
        print(self.progress(time.monotonic() - started), flush=True)
        return 0
