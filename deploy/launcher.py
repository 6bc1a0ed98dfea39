"""``zforce launch``: start learner, recorder and N actors from one config, supervise, stop in order.

The launcher's own Zenoh session listens on the run's endpoint (``tcp/127.0.0.1:<port>``) and
every child connects to it; Zenoh's gossip then meshes the children directly. The hub is the
launcher because it is the one process that lives as long as the run: with the learner as the
hub (as before), a dead learner took the endpoint with it and a restarted one had nothing to
join through.

With ``bus.tls_dir`` (``zforce launch --tls``) the launcher's session is instead a TLS router on
``tls/127.0.0.1:<port>`` enforcing the access control of deploy/security.py, and every child is
its client with its own role's certificate (``--set bus.tls_role=...``): no child talks to
another except through the router's ACL.

Start order: learner, recorder (it must be subscribed before any data flows), then the actors.
Stop order: actors (they flush unfinished chunks), learner (drains, checkpoints, writes its
ledger), recorder (drains, closes the MCAP file). Children run in their own process group, so a
Ctrl-C reaches only the launcher, which then stops them in that order.

Supervision: a child that dies is restarted, at most ``launch.max_restarts`` times per actor
slot, for the learner and for the recorder: an actor as a new incarnation (a new name), the
learner with ``--resume`` and the recorder (its log continues the file numbering), each with a
fresh ``--instance`` id whose stats alone the launcher then reads. A child whose liveliness
token goes while its process still runs (hung, e.g. SIGSTOP: the token goes after Zenoh's lease)
is killed and so restarted. A child that exits with 3 (its disk is full or not writable) is not
restarted: the run stops with exit 3.

Exit codes: 0 the run completed; 1 it could not reach its budget (every actor gone, learner or
recorder restarts exhausted, zero updates trained, a role failed); 3 a disk is full or not
writable; 4 the run completed but data was lost (a ``lost/*`` metric > 0). ``summary.json``
says why, with the restarts, the losses and the final counts.
"""

from __future__ import annotations

import dataclasses
import fcntl
import json
import logging
import os
import secrets
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import zenoh

from zforce.common.bus import Bus, BusOpenError
from zforce.common.config import BusConfig, RunConfig, dumps_toml, to_dict
from zforce.common.files import atomic_write_text
from zforce.deploy.processes import log_tail, signal_group, spawn_role, stop_processes
from zforce.deploy.watch import RunView, progress_line

log = logging.getLogger(__name__)

EXIT_OK, EXIT_FAILED, EXIT_DISK, EXIT_LOST = 0, 1, 3, 4
DISK_EXIT = 3          # what a role exits with when its disk is full or not writable
# A role that crashes on a full or read-only disk instead of exiting 3 says so in its log's last
# lines (Python's OSError text); the launcher treats that the same way, so it never restarts in a loop.
DISK_ERRNOS = ("[Errno 28]", "[Errno 30]", "[Errno 122]")  # ENOSPC, EROFS, EDQUOT
RECORDER_UP_S = 60.0  # how long the stop waits for a restarted recorder's token
HANG_GRACE_S = 2.0     # a token gone this long while the process runs: it is hung, not exiting
# ... unless it sent its final stats first: it is exiting (its token goes with its bus, and the
# interpreter's teardown after that took over 2 s on a loaded 2-core machine: CI saw two
# finishing actors killed as hung and restarted). It is killed only after this long.
EXIT_GRACE_S = 30.0
ACTORS_STOP_S = 120.0  # the actors' stop: their flush wait (actor.flush_timeout_s) and a recorder restart
RECORDER_FRESH_S = 3.0  # the recorder's stats (every second) are this recent: it is up, not paused
STATS_SILENT_S = 20.0  # no stats from a live child for this long: warn (it may be hung or starved)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def default_run_dir(config: RunConfig) -> Path:
    return Path(config.run_dir or f"runs/{config.name}-{time.strftime('%Y%m%d-%H%M%S')}")


class RunFolderBusy(SystemExit):
    """Another launch holds the run folder's lock."""


def lock_run_dir(run_dir: Path):
    """Create ``run_dir`` and hold ``<run_dir>/.lock`` (``fcntl.flock``) for the caller's life.

    Returns the open lock file (closing it releases the lock; so does the process's death).
    Raises :class:`RunFolderBusy` when another launch holds it, ``OSError`` when the folder
    cannot be made or written. A lock rather than an existence check: two launches that check at
    the same moment both see an empty folder."""
    run_dir.mkdir(parents=True, exist_ok=True)
    lock = open(run_dir / ".lock", "a+")  # not "w": the holder's pid must survive our open
    try:
        fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        lock.seek(0)
        holder = lock.read().strip() or "another process"
        lock.close()
        raise RunFolderBusy(f"zforce: run folder {run_dir} is in use by another launch ({holder}): "
                            f"wait for it to end, or choose another --run-dir") from None
    lock.seek(0)
    lock.truncate()
    lock.write(f"pid {os.getpid()}\n")
    lock.flush()
    return lock


def disk_message(exc: OSError, what: str) -> str:
    where = f" ({exc.filename})" if exc.filename else ""
    return f"zforce: cannot write {what}{where}: {exc.strerror or exc} (disk full or not writable)"


def is_disk_error(code: int, log_tail_text: str) -> bool:
    return code == DISK_EXIT or any(errno in log_tail_text for errno in DISK_ERRNOS)


@dataclasses.dataclass
class Child:
    role: str            # the CLI command: "actor", "learner", "record"
    name: str            # its log's name: a0.1, learner, recorder
    process: subprocess.Popen
    token: str           # its liveliness key
    slot: int = -1
    incarnation: int = 0
    instance: str = ""   # learner/recorder: the --instance id its stats come under
    started: float = 0.0
    gone_since: float | None = None   # when its token went while the process still ran
    warned_silent: bool = False
    log_offset: int = 0               # where this incarnation's lines begin in its log

    @property
    def label(self) -> str:
        return self.name if self.role == "actor" else f"{self.name}/{self.instance}"


class Launcher:
    def __init__(self, config: RunConfig, run_dir: Path, resume: bool = False):
        self.config = config
        self.run_dir = run_dir
        self.resume = resume
        self.children: dict[str, Child] = {}       # the live ones, by name
        self.restarts: dict = {"actors": {}, "learner": 0, "recorder": 0}
        self.given_up: set[int] = set()            # actor slots out of restarts
        self.exit_codes: dict[str, int] = {}
        self.instances: dict[str, list[str]] = {"learner": [], "recorder": []}
        self.stopping = False
        self.stop_reason = ""
        self._warned_shared_actor_cert = False
        self.code = EXIT_OK
        self.view = RunView(time.monotonic)
        self.updates_first: int | None = None      # the learner's update count when this launch began
        self.updates_last = 0
        self.events: list[dict] = []

    # ---------------------------------------------------------------------------- outcome
    def _fail(self, code: int, reason: str, detail: str = "") -> None:
        """Stop the run; the first failure names the reason and the exit code. ``detail`` (a
        child's log tail) goes to the terminal only."""
        if not self.stopping or self.code == EXIT_OK:
            self.stop_reason = reason
        self.stopping = True
        if self.code == EXIT_OK:
            self.code = code
        print(f"zforce: {reason}" + (f"\n{detail}" if detail else ""), file=sys.stderr, flush=True)

    # ---------------------------------------------------------------------------- children
    def _counter(self, key: str) -> int:
        """Incarnations count up per actor slot (and per learner/recorder) for the life of the run
        folder, across launches (``--resume``), so an actor name, and so every (actor, seq), is
        never reused."""
        path = self.run_dir / "incarnations.json"
        try:
            counters = json.loads(path.read_text()) if path.exists() else {}
            value = counters.get(key, -1) + 1
        except (ValueError, AttributeError, TypeError):  # edited by hand or not ours: names could repeat
            raise SystemExit(f"zforce: {path} is not a map of counters; restore it or move it away") from None
        counters[key] = value
        atomic_write_text(path, json.dumps(counters))
        return value

    def _spawn(self, role: str, name: str, extra: list[str], token: str, **fields) -> Child:
        log_path = self.run_dir / "logs" / f"{name}.log"
        offset = log_path.stat().st_size if log_path.exists() else 0
        process = spawn_role(role, name, self.run_dir, extra)
        child = Child(role, name, process, token, started=time.monotonic(), log_offset=offset, **fields)
        self.children[name] = child
        self.events.append({"t": time.time(), "event": "start", "name": child.label, "pid": process.pid})
        return child

    def _instance(self, role: str) -> str:
        # A counter for people, a random part so that nobody can publish as the next incarnation.
        instance = f"{self._counter(role)}-{secrets.token_hex(3)}"
        self.instances[role].append(instance)
        self.view.expect(role, instance)
        return instance

    def _spawn_learner(self, resume: bool) -> Child:
        instance = self._instance("learner")
        print(f"zforce: starting the learner as instance {instance}" + (" (--resume)" if resume else ""), flush=True)
        extra = ["--connect", self.endpoint, "--instance", instance, *self._tls("learner")] + (
            ["--resume"] if resume else [])
        return self._spawn("learner", "learner", extra, self.bus.topics.alive("learner", instance),
                           instance=instance)

    def _spawn_recorder(self) -> Child:
        instance = self._instance("recorder")
        print(f"zforce: starting the recorder as instance {instance}", flush=True)
        return self._spawn("record", "recorder", ["--connect", self.endpoint, "--instance", instance,
                                                  *self._tls("recorder")],
                           self.bus.topics.alive("recorder", instance), instance=instance)

    def _spawn_actor(self, slot: int) -> Child:
        incarnation = self._counter(str(slot))
        name = f"a{slot}.{incarnation}"
        seed = self.config.seed * 1_000_003 + slot * 7919 + incarnation * 104_729
        self.view.expect("actor", name)
        extra = ["--connect", self.endpoint, "--name", name, "--seed", str(seed), *self._tls(self._actor_role(name))]
        behaviours = self.config.launch.behaviours
        if behaviours:  # slot i runs behaviours[i % len]: e.g. MPC and exploration actors side by side
            extra += ["--set", f'actor.behaviour="{behaviours[slot % len(behaviours)]}"']
        return self._spawn("actor", name, extra, self.bus.topics.alive("actor", name), slot=slot,
                           incarnation=incarnation)

    def _actor_role(self, name: str) -> str:
        """The certificate an actor uses: ``actor-<name>`` where the TLS folder has one (the ACL
        then lets it publish only under its own name), else the shared ``actor`` (any name)."""
        if not self.config.bus.tls_dir:
            return "actor"
        if (Path(self.config.bus.tls_dir) / f"actor-{name}.pem").exists():
            return f"actor-{name}"
        if not self._warned_shared_actor_cert:
            print(f"zforce: no actor-{name} certificate in {self.config.bus.tls_dir}: actor {name} uses the shared "
                  f"actor certificate, which may publish under any actor name", flush=True)
            self._warned_shared_actor_cert = True
        return "actor"

    def _tls(self, role: str) -> list[str]:
        """A child's certificate (the run's config.toml already says bus.tls_dir and mode client)."""
        return ["--set", f'bus.tls_role="{role}"'] if self.config.bus.tls_dir else []

    def _log_path(self, child: Child) -> Path:
        return self.run_dir / "logs" / f"{child.name}.log"

    def _tail(self, child: Child) -> str:
        """The last lines this incarnation wrote (a restart appends to its predecessor's log)."""
        return log_tail(self._log_path(child), start=child.log_offset)

    def _stop(self, children: list[Child], timeout_s: float = 60.0, while_waiting=None) -> None:
        stop_processes({child.label: child.process for child in children}, timeout_s, while_waiting)
        for child in children:
            self.exit_codes[child.label] = child.process.returncode

    # ---------------------------------------------------------------------------- bus
    def _watch(self) -> None:
        for received in self.stats_sub.drain(10_000):
            self.view.take_stats(received)
        for received in self.episode_sub.drain(10_000):
            self.view.take_episode(received)
        while (sample := self.alive_sub.try_recv()) is not None:
            key = str(sample.key_expr)
            for child in self.children.values():
                if child.token == key:
                    gone = sample.kind == zenoh.SampleKind.DELETE
                    child.gone_since = (child.gone_since or time.monotonic()) if gone else None
        updates = self.view.stats_of("learner").get("learner/updates")
        if updates is not None:
            if self.updates_first is None:
                self.updates_first = updates
            self.updates_last = max(self.updates_last, updates)

    def _check_hung(self, children: list[Child] | None = None) -> None:
        """Kill a child (of ``children``, default all) whose token is gone while its process
        runs; the exit path restarts it."""
        now = time.monotonic()
        for child in list(self.children.values()) if children is None else children:
            if child.process.poll() is not None:
                continue
            role = "recorder" if child.role == "record" else child.role
            id = child.name if role == "actor" else child.instance
            source = self.view.sources.get((role, id))
            exiting = source is not None and source.metrics.get(f"{role}/final") is True
            if child.gone_since is not None and now - child.gone_since >= (EXIT_GRACE_S if exiting else HANG_GRACE_S):
                print(f"zforce: {child.label} stopped answering (its liveliness token is gone but the "
                      f"process runs" + (f" {EXIT_GRACE_S:.0f} s after its final stats" if exiting else "")
                      + "): killing it", flush=True)
                self.events.append({"t": time.time(), "event": "hung", "name": child.label})
                signal_group(child.process, signal.SIGKILL)
                child.gone_since = None
                continue
            last = source.last_monotonic if source and source.last_monotonic else child.started
            if now - last >= STATS_SILENT_S and not child.warned_silent:
                print(f"zforce: warning: no stats from {child.label} for {now - last:.0f} s", flush=True)
                child.warned_silent = True
            elif now - last < STATS_SILENT_S:
                child.warned_silent = False

    def _wait_for(self, child: Child, what: str, timeout_s: float = 60.0) -> bool:
        """Wait for ``child``'s liveliness token. A child killed by a signal meanwhile (kill -9
        during start-up) is restarted as during the run, and the wait goes on for whichever
        process now has the role; one that exits with a code of its own failed to start (a
        refused config or --resume): a restart would fail again, so the launch stops."""
        deadline = time.monotonic() + timeout_s
        role = child.role
        while time.monotonic() < deadline and not self.stopping:
            current = next((c for c in self.children.values() if c.role == role), None)
            if current is not None and self.bus.alive(current.token, timeout_s=0.5):
                return True
            for other in list(self.children.values()):
                code = other.process.poll()
                if code is not None and code < 0:
                    self._on_exit(other, code)  # killed: restarted within launch.max_restarts
                elif code is not None:
                    del self.children[other.name]
                    self.exit_codes[other.label] = code
                    tail = self._tail(other)
                    disk = is_disk_error(code, tail)
                    self._fail(EXIT_DISK if disk else EXIT_FAILED,
                               f"{other.name} exited with {code} during start-up"
                               + (" (disk full or not writable)" if disk else "")
                               + f"; see {self._log_path(other)}", tail)
                    return False
            time.sleep(0.1)
        if not self.stopping:
            self._fail(EXIT_FAILED, f"{what} did not come up within {timeout_s:.0f} s")
        return False

    def progress(self, elapsed: float) -> str:
        live = {c.name for c in self.children.values() if c.role == "actor"}
        return progress_line(self.view, elapsed, live, self.config.launch.actors)

    # ---------------------------------------------------------------------------- main loop
    def run(self) -> int:
        cfg = self.config
        self.run_dir.mkdir(parents=True, exist_ok=True)
        atomic_write_text(self.run_dir / "config.toml", dumps_toml(cfg))
        atomic_write_text(self.run_dir / "config.json", json.dumps(to_dict(cfg), indent=1))
        port = cfg.launch.port or free_port()
        secured = bool(cfg.bus.tls_dir)
        self.endpoint = f"{'tls' if secured else 'tcp'}/127.0.0.1:{port}"
        print(f"zforce: run {cfg.name} in {self.run_dir} (bus {self.endpoint}"
              + (f", mutual TLS with {cfg.bus.tls_dir} and access control" if secured else "") + ")", flush=True)
        try:
            if secured:
                from zforce.deploy.router import router_access_control

                hub = BusConfig(mode="router", listen=[self.endpoint], tls_dir=cfg.bus.tls_dir, tls_role="router")
                self.bus = Bus(hub, cfg.name, router_access_control(hub))
            else:
                self.bus = Bus(BusConfig(mode="peer", listen=[self.endpoint]), cfg.name)
        except BusOpenError as exc:  # most often launch.port is taken
            raise SystemExit(f"zforce: {exc}: is launch.port = {port} in use? Choose another, or 0 for a "
                             f"free one") from None
        self.stats_sub = self.bus.subscribe(self.bus.topics.stats(), capacity=4096, ring=True)
        self.episode_sub = self.bus.subscribe(self.bus.topics.episodes(), capacity=65536)
        self.alive_sub = self.bus.watch_liveliness(self.bus.topics.alive())

        def on_signal(signum, frame):
            if not self.stopping:
                self.stopping, self.stop_reason = True, f"signal {signal.Signals(signum).name}"
                print("\nzforce: stopping (actors, then learner, then recorder) ...", flush=True)

        signal.signal(signal.SIGINT, on_signal)
        signal.signal(signal.SIGTERM, on_signal)
        try:
            if (self._wait_for(self._spawn_learner(self.resume), "the learner")
                    and self._wait_for(self._spawn_recorder(), "the recorder")):
                for slot in range(cfg.launch.actors):
                    self._spawn_actor(slot)
                self._supervise()
        except OSError as exc:  # the launcher's own writes: a child's log, incarnations.json
            self._fail(EXIT_DISK, disk_message(exc, f"into the run folder {self.run_dir}"))
        finally:
            self._recorder_up_before_the_actors_stop()
            self._stop_actors()
            roles = [c for c in self.children.values() if c.role != "actor"]
            self._stop([c for c in roles if c.role == "learner"])
            self._stop([c for c in roles if c.role == "record"])
            self._watch()
            self.bus.close()
            failed = [c.label for c in roles if c.process.returncode != 0]
            if failed and self.code == EXIT_OK:
                self._fail(EXIT_FAILED, f"{', '.join(failed)} exited with an error while stopping; "
                                        f"see {self.run_dir / 'logs'}")
            self._finish()
        return self.code

    def _recorder_up_before_the_actors_stop(self) -> None:
        """A recorder restarted just before the end is still importing when the actors are told
        to stop; an actor that sees no recorder leaves at once, and with it the history the new
        recorder would fetch what it missed from. So the actors stop only once it is up (or has
        died past its restarts, or RECORDER_UP_S passed since its last start). A recorder that
        hangs or dies meanwhile is killed and restarted as during the run (``_keep_the_recorder``)."""
        if self.config.actor.flush_timeout_s <= 0:
            return
        recorder, deadline = None, 0.0
        while True:
            current = next((c for c in self.children.values() if c.role == "record"), None)
            if current is None:
                return  # gone past its restarts: the failure is said already
            if current is not recorder:
                recorder, deadline = current, time.monotonic() + RECORDER_UP_S
            self._keep_the_recorder()
            # Up: its token is there and its stats are fresh (a SIGSTOPped recorder keeps its
            # token until Zenoh's lease runs out, but says nothing).
            source = self.view.sources.get(("recorder", recorder.instance))
            fresh = source is not None and source.last_monotonic and \
                time.monotonic() - source.last_monotonic < RECORDER_FRESH_S
            if fresh and recorder.gone_since is None and self.bus.alive(recorder.token, timeout_s=0.5):
                return
            if time.monotonic() >= deadline:
                print(f"zforce: warning: {recorder.label} did not come up within {RECORDER_UP_S:.0f} s; "
                      "stopping the actors anyway", flush=True)
                return
            time.sleep(0.1)

    def _keep_the_recorder(self) -> None:
        """While the run stops: the actors' stop waits for the recorder to have their chunks, so
        a recorder that hangs (its token gone, HANG_GRACE_S) is killed, and one that dies is
        restarted within launch.max_restarts, as during the run; without it a SIGSTOPped
        recorder held every actor for actor.flush_timeout_s and the chunks it had not written
        were lost with it."""
        self._watch()
        for child in [c for c in self.children.values() if c.role == "record"]:
            self._check_hung([child])
            code = child.process.poll()
            if code is not None:
                self._on_exit(child, code)

    def _stop_actors(self) -> None:
        """SIGINT every actor and wait for them (each waits, up to actor.flush_timeout_s, for the
        recorder to have its chunks) while keeping the recorder alive; SIGKILL what is left."""
        self._stop([c for c in self.children.values() if c.role == "actor"], ACTORS_STOP_S,
                   while_waiting=self._keep_the_recorder)

    def _finish(self) -> None:
        """The exit code and summary.json, once every child has stopped."""
        trained = self.updates_last - (self.updates_first or 0)
        done = self.view.stats_of("learner").get("learner/done") is True  # e.g. resumed at its budget
        if self.code == EXIT_OK and trained <= 0 and not done:
            self._fail(EXIT_FAILED, "the learner trained zero updates in this launch")
        lost = self.view.lost()
        gone = {k: v for k, v in lost.items() if v > 0}
        if gone:
            print("zforce: data lost beyond recovery: " + ", ".join(f"{k} = {v:,}" for k, v in gone.items()), flush=True)
            if self.code == EXIT_OK:
                self.code = EXIT_LOST
        else:
            print("zforce: lost 0 (no process reported lost data)", flush=True)
        actors = self.view.actors()
        ls, rs = self.view.stats_of("learner"), self.view.stats_of("recorder")
        owed = ls.get("mbrl/updates_owed", 0)  # the mbrl learner's; a count, as its ratio is a rate (watch.READ)
        if owed:  # not data lost: training the run asked for and did not get
            print(f"zforce: the learner ends owing {owed:,.0f} model updates "
                  f"({ls.get('learner/updates', 0):,} made, {ls.get('mbrl/updates_per_chunk', 0):.2f} a chunk)",
                  flush=True)
        summary = {
            "run_dir": str(self.run_dir), "stop_reason": self.stop_reason, "exit_code": self.code,
            "lost": lost, "restarts": self.restarts, "instances": self.instances,
            "counts": {"env_steps": sum(s.get("actor/env_steps", 0) for s in actors.values()),
                       "episodes": self.view.episodes,
                       "learner_received_steps": ls.get("learner/received_steps", 0),
                       "updates_this_launch": max(trained, 0), "updates": ls.get("learner/updates", 0),
                       "version": ls.get("learner/version", 0),
                       "recorded_messages": rs.get("recorder/messages", 0)},
            "launcher": self.view.counters(),
            "learner": ls, "actors": actors, "recorder": rs,
            "exit_codes": self.exit_codes, "events": self.events,
        }
        try:
            atomic_write_text(self.run_dir / "summary.json", json.dumps(summary, indent=1, default=str))
        except OSError as exc:
            print(disk_message(exc, "the run's summary"), flush=True)
            if self.code == EXIT_OK:
                self.code = EXIT_DISK
        print(f"zforce: run folder {self.run_dir} ({self.stop_reason}; exit {self.code})", flush=True)

    def _supervise(self) -> None:
        cfg = self.config
        started = time.monotonic()
        last_progress = 0.0
        while not self.stopping:
            time.sleep(0.1)
            self._watch()
            self._check_hung()
            elapsed = time.monotonic() - started
            for child in list(self.children.values()):
                code = child.process.poll()
                if code is not None and not self.stopping:
                    self._on_exit(child, code)
            if self.stopping:
                break
            if self.view.stats_of("learner").get("learner/done") is True:  # the learner owns the stop condition
                budget = self.view.stats_of("learner").get("learner/budget")
                self.stopping, self.stop_reason = True, "the learner finished its training budget" + (
                    f" ({budget})" if budget else "")
            elif cfg.launch.max_wall_s and elapsed >= cfg.launch.max_wall_s:
                self.stopping, self.stop_reason = True, f"wall-clock limit {cfg.launch.max_wall_s:.0f} s"
            elif not any(c.role == "actor" for c in self.children.values()):
                if self.given_up:
                    self._fail(EXIT_FAILED, "no actor left running: every slot died more than "
                                            f"launch.max_restarts = {cfg.launch.max_restarts} times")
                else:
                    self.stopping, self.stop_reason = True, "every actor finished on its own"
            if time.monotonic() - last_progress >= cfg.launch.progress_interval_s:
                print(self.progress(elapsed), flush=True)
                last_progress = time.monotonic()
        print(self.progress(time.monotonic() - started), flush=True)

    def _on_exit(self, child: Child, code: int) -> None:
        """A child exited while the run goes on: restart it within its bound, or stop the run."""
        cfg = self.config
        self.children.pop(child.name, None)
        self.exit_codes[child.label] = code
        self.events.append({"t": time.time(), "event": "exit", "name": child.label, "code": code})
        tail = self._tail(child)
        if is_disk_error(code, tail):  # a restart would only fail again
            self._fail(EXIT_DISK, f"{child.label} stopped: disk full or not writable (exit {code}); "
                                  f"its log, {self._log_path(child)}, ends:", tail)
            return
        if child.role == "actor":
            if code == 0:
                return  # it finished on its own (actor.max_env_steps or max_episodes)
            used = self.restarts["actors"].get(str(child.slot), 0)
            if used >= cfg.launch.max_restarts:
                log.error("actor slot %d died %d times: not restarting", child.slot, used + 1)
                print(f"zforce: actor slot {child.slot} died too often; running without it", flush=True)
                self.given_up.add(child.slot)
                return
            self.restarts["actors"][str(child.slot)] = used + 1
            print(f"zforce: {child.name} died (exit {code}); restarting slot {child.slot} "
                  f"({used + 1}/{cfg.launch.max_restarts})", flush=True)
            self._spawn_actor(child.slot)
            return
        role = "learner" if child.role == "learner" else "recorder"
        used = self.restarts[role]
        if used >= cfg.launch.max_restarts:
            self._fail(EXIT_FAILED, f"the {role} died (exit {code}) and its restarts are exhausted "
                                    f"(launch.max_restarts = {cfg.launch.max_restarts}); its log, "
                                    f"{self._log_path(child)}, ends:", tail)
            return
        self.restarts[role] = used + 1
        print(f"zforce: the {role} died (exit {code}); restarting it ({used + 1}/{cfg.launch.max_restarts}); "
              f"its log ends:\n{tail}", flush=True)
        if role == "learner":
            self._spawn_learner(resume=True)
        else:
            self._spawn_recorder()
