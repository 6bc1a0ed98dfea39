"""The learner shell: what every training method shares (bus, weights, stats, checkpoints, ledger).

A method (PPO, imitation, ...) is a :class:`Method`: it trains, and says what it has; the
shell does the rest, the same way for each. The loop (``run``)::

    method = METHODS[learner.method](config, run_dir)       # initial weights, version 0
    --resume: method.restore(latest checkpoint or None, first version per stream)
    journal = this incarnation's ledger journal (learner/journal.py)
    per stream: note the version (published-<stream>.json), serve weights/<stream>/latest
    method.start(bus, stop)                    # e.g. wait for evaluation actors
    per stream: put the weights
    while not stopped:
        feed traj/** and episodes/** to method.offer_traj / offer_episode (its ``inputs``)
        metrics = method.step(idle_s)
        per stream whose version moved: note, serve, put its weights
        method.checkpoint_due(): fsync the journal, then write method.state() as a checkpoint
        every learner.stats_interval_s (and when ``done`` or ``holds`` turns): stats
    method.finish(drain); final checkpoint; the merged ledger file; final stats

Errors the operator must fix (a file that cannot be written: full disk, read-only folder) end
the learner with one log line naming the file and exit code 3; checkpoints are written
atomically, so the previous one stays loadable.
"""

from __future__ import annotations

import json
import logging
import time
from pathlib import Path
from typing import Callable, Protocol

import torch

from zforce.common.bus import Bus, Received
from zforce.common.config import RunConfig
from zforce.common.process import StopFlag, drain_until_quiet
from zforce.common.protocol import HOLD, Stats, Weights, encode
from zforce.common.weights import (CheckpointError, load_checkpoint, note_published,
                                   save_checkpoint, version_after)
from zforce.learner.intake import Ledger
from zforce.learner.journal import FOLDER as JOURNAL_FOLDER
from zforce.learner.journal import Journal, WriteFailed, journal_paths, merge_journals
from zforce.learner.refill import Refill

log = logging.getLogger(__name__)

EXIT_WRITE_FAILED = 3
JOURNAL_INTERVAL_S = 0.25


class Method(Protocol):
    """One training method inside the shell. Subclass it: the methods below the attributes have
    no-op defaults; ``versions``, ``weights``, ``step``, ``state`` and ``stats`` are the method's own.

    A method is made as ``cls(config, run_dir)`` (the registry, ``learner/methods.py``, names
    the class for each ``learner.method``). Versions are the method's: it starts each stream at 0 (or where ``restore`` says) and raises
    one by one when it has new weights; the shell publishes a stream when its version moved."""

    streams: tuple[str, ...]      # the weight streams it publishes (weights/<stream>)
    checkpoint_name: str          # checkpoints/<name>-v<version of streams[0]>.safetensors
    inputs: tuple[str, ...] = ()  # what it takes from the bus: "traj" (traj/**), "episodes" (episodes/**)
    resumed_from: int | None = None  # the checkpoint version it was restored from
    # Per actor, the seq through which earlier incarnations resolved every chunk (a restored
    # checkpoint's last_seq): the shell's gap bookkeeping (learner/refill.py) starts above it.
    resolved_before: dict[str, int] = {}

    @property
    def done(self) -> bool:
        """True once its budget is met: said in the stats (learner/done); the launcher stops the run."""
        return False

    @property
    def holds(self) -> dict[str, bool]:
        """Per behaviour it can hold, whether it asks that behaviour's actors to wait (the mbrl
        learner while it owes more model updates than it may): said in every stats message
        (learner/hold/<behaviour>, False in the final one), at once when one changes;
        actors/hold.py. By default it holds no behaviour (no keys)."""
        return {}

    @property
    def ledger(self) -> Ledger | None:
        """The ledger of what it took in (journaled and written at a clean stop), None for none."""
        return None

    def versions(self) -> dict[str, int]:
        """The current version of each stream."""
        ...

    def weights(self, stream: str) -> Weights:
        """The current weights of ``stream`` as a message (its version is ``versions()[stream]``)."""
        ...

    def restore(self, meta: dict | None, states: dict | None, first_versions: dict[str, int]) -> None:
        """--resume: continue from a checkpoint (``meta``/``states`` as ``state`` wrote them, or
        None when the learner before died before its first), publishing each stream from
        ``first_versions`` on (above every version the run published: versions never repeat)."""

    def start(self, bus: Bus, stop: StopFlag) -> None:
        """Called once the weights are served and before they are first put."""

    def offer_traj(self, received: Received) -> None:
        """One sample of traj/** (``inputs`` has "traj")."""

    def offer_episode(self, received: Received) -> None:
        """One sample of episodes/** (``inputs`` has "episodes")."""

    def step(self, idle_s: float) -> dict | None:
        """Train a little if it can; its metrics, or None when there was nothing to do.
        ``idle_s``: seconds since an input last arrived or a step last did something."""
        ...

    def checkpoint_due(self) -> bool:
        """True once per checkpoint the method wants (after the step that made it due)."""
        return False

    def state(self) -> tuple[dict[str, dict[str, torch.Tensor]], dict]:
        """Tensors (per group) and JSON metadata of a checkpoint ``restore`` continues from."""
        ...

    def stats(self) -> dict:
        """Its metrics for the stats message (learner/updates, learner/budget, losses, ...)."""
        ...

    def finish(self, drain: Callable[[], int]) -> None:
        """The learner stops: ``drain()`` takes in what is still arriving (returns how many)."""

    def ledger_header(self) -> dict:
        """What the ledger file says beside the outcomes (version, updates, rejected, counts)."""
        return {}


def _write(what: Path, action: Callable[[], object]):
    """Run a write; an OSError becomes :class:`WriteFailed` naming the file."""
    try:
        return action()
    except OSError as exc:
        raise WriteFailed(exc.filename or what, exc) from None


class WeightsOutlet:
    """One weight stream: versions noted in ``published-<stream>.json`` before they go out,
    the newest served on ``weights/<stream>/latest``, each new one put on ``weights/<stream>``."""

    def __init__(self, checkpoint_dir: Path, stream: str):
        self.checkpoint_dir = checkpoint_dir
        self.stream = stream
        self.version: int | None = None
        self.latest: bytes | None = None
        self._publisher = None

    def attach(self, bus: Bus) -> None:
        self._publisher = bus.publisher(bus.topics.weights(self.stream))
        bus.serve(bus.topics.latest(self.stream), lambda: self.latest)

    def offer(self, message: Weights) -> bool:
        """Note and serve ``message`` if its version is new; True then (the caller puts it)."""
        if message.version == self.version:
            return False
        if self.version is not None and message.version < self.version:
            raise RuntimeError(f"weights/{self.stream}: version {message.version} after {self.version}")
        # Written down before it is served or published, so that a resumed learner skips past it.
        _write(self.checkpoint_dir / f"published-{self.stream}.json",
               lambda: note_published(self.checkpoint_dir, self.stream, message.version))
        self.latest = encode(message)
        self.version = message.version
        return True

    def put(self) -> None:
        if self._publisher is not None and self.latest is not None:
            self._publisher.put(self.latest)


# ------------------------------------------------------------------------------------ resume
def has_learner_trace(run_dir: Path) -> bool:
    """Did a learner ever start in this run folder (checkpoints/, a journal)?"""
    return (Path(run_dir) / "checkpoints").is_dir() or bool(journal_paths(run_dir))


def resume_point(run_dir: Path, name: str) -> tuple[dict, dict] | None:
    """The latest ``name`` checkpoint of the run folder, or None when a learner ran there but
    died before its first. A folder with no trace of a learner is refused (SystemExit): a
    ``--resume`` there is a mistyped folder, not a restart."""
    checkpoints = Path(run_dir) / "checkpoints"
    if not (checkpoints / f"latest-{name}.json").exists():
        if has_learner_trace(run_dir):
            log.warning("--resume: no %s checkpoint in %s yet (the learner before died before its first): "
                        "starting from the initial weights", name, checkpoints)
            return None
        raise SystemExit(f"--resume: no checkpoint in {checkpoints} and no trace of an earlier learner in "
                         f"{run_dir} (no checkpoints/ folder, no {JOURNAL_FOLDER}/): is it the right --run-dir?")
    try:
        return load_checkpoint(checkpoints, name)
    except (CheckpointError, FileNotFoundError) as exc:
        raise SystemExit(f"--resume: {exc}") from None


def open_method(cls, config: RunConfig, run_dir: Path, resume: bool = False) -> Method:
    """Make a method and, for --resume, restore it from the run folder (see ``resume_point``)."""
    method = cls(config, run_dir)
    if resume:
        checkpoints = Path(run_dir) / "checkpoints"
        point = resume_point(run_dir, method.checkpoint_name)
        meta, states = point if point is not None else (None, None)
        saved = (meta or {}).get("versions", {})
        first = {stream: version_after(checkpoints, stream, saved.get(stream, meta["version"]) if meta else -1)
                 for stream in method.streams}
        method.restore(meta, states, first)
    return method


def write_checkpoint(method: Method, checkpoint_dir: Path, keep: int, journal: Journal | None = None) -> Path:
    """The journal made durable first (every chunk the checkpoint records as booked is then in
    some journal), then the method's state as a checkpoint."""
    if journal is not None:
        if method.ledger is not None:
            journal.write(method.ledger)
        journal.sync()
    states, meta = method.state()
    versions = method.versions()
    meta = {**meta, "versions": versions}
    version = versions[method.streams[0]]
    # A failed write() names no file: name the checkpoint being written.
    what = checkpoint_dir / f"{method.checkpoint_name}-v{version:06d}.safetensors"
    path = _write(what, lambda: save_checkpoint(checkpoint_dir, method.checkpoint_name, version, states, meta,
                                                keep=keep))
    log.info("checkpoint %s", path.name)
    return path


def ledger_name(resumed: bool, resumed_from: int | None) -> str:
    if not resumed:
        return "learner-ledger.json"
    return f"learner-ledger-resumed-{'none' if resumed_from is None else resumed_from}.json"


def write_ledger(method: Method, run_dir: Path, resumed: bool) -> Path:
    """The ledger file of a clean stop: the method's header, and the outcomes of every learner
    incarnation of the run folder (their journals merged; ``incarnations`` says which gave what)."""
    actors, sources = merge_journals(journal_paths(run_dir))
    book = {**method.ledger_header(), "actors": actors, "incarnations": sources}
    path = Path(run_dir) / ledger_name(resumed, method.resumed_from)
    _write(path, lambda: path.write_text(json.dumps(book)))
    return path


# ------------------------------------------------------------------------------------ the loop
def run(config: RunConfig, run_dir: Path, learner_id: str = "0", resume: bool = False) -> int:
    """The learner role: 0 after a clean stop, 3 when a file could not be written."""
    from zforce.learner.methods import method_class

    torch.set_num_threads(config.learner.torch_threads)
    run_dir = Path(run_dir)
    try:
        return _run(method_class(config.learner.method), config, run_dir, learner_id, resume)
    except WriteFailed as exc:
        log.error("%s; the learner stops (the last checkpoint written stays loadable)", exc)
        return EXIT_WRITE_FAILED


def _run(cls, config: RunConfig, run_dir: Path, learner_id: str, resume: bool) -> int:
    method = open_method(cls, config, run_dir, resume)
    checkpoints = run_dir / "checkpoints"
    journal = Journal(run_dir, learner_id, method.resumed_from) if method.ledger is not None else None
    stop = StopFlag()
    bus = Bus(config.bus, config.name)
    try:
        outlets = {stream: WeightsOutlet(checkpoints, stream) for stream in method.streams}
        for stream, outlet in outlets.items():
            outlet.offer(method.weights(stream))
            outlet.attach(bus)
        stats_pub = bus.publisher(bus.topics.stats("learner", learner_id), reliable=False)
        subscriptions = []
        # Data subscriptions recover what they missed while this learner was paused or slow from
        # the publishers' history (bus.recovery_s); what is gone beyond it goes out as lost/*.
        # Chunks also by seq (learner/refill.py): from the actors' own history, then the log.
        refill = None
        if "traj" in method.inputs:
            offer_traj = method.offer_traj
            if method.ledger is not None:
                refill = Refill(bus, run_dir, method.offer_traj, method.ledger.seen, method.resolved_before)

                def offer_traj(received: Received) -> None:
                    refill.note(received)
                    method.offer_traj(received)

            subscriptions.append((bus.subscribe(bus.topics.traj(), capacity=config.learner.queue_chunks,
                                                recover=True), offer_traj))
        if "episodes" in method.inputs:
            subscriptions.append((bus.subscribe(bus.topics.episodes(), capacity=4096, recover=True),
                                  method.offer_episode))
        bus.token(bus.topics.alive("learner", learner_id))
        method.start(bus, stop)
        for outlet in outlets.values():
            outlet.put()  # the first versions, now that whoever must log them is there
        log.info("learner up: %s, %s", config.learner.method,
                 ", ".join(f"{s} v{v}" for s, v in method.versions().items()))
        started = time.monotonic()

        def publish_stats(final: bool = False) -> None:
            versions = method.versions()
            metrics = {**method.stats(),
                       "learner/version": versions[method.streams[0]],
                       "learner/resumed_from": -1 if method.resumed_from is None else method.resumed_from,
                       "learner/uptime_s": time.monotonic() - started,
                       "learner/final": final, "learner/done": method.done,
                       **{HOLD + b: held and not final for b, held in method.holds.items()}}
            if len(versions) > 1:
                metrics.update({f"learner/version/{s}": v for s, v in versions.items()})
            for subscription, _ in subscriptions:
                metrics.update({f"lost/learner/{key.split('/', 2)[2]}": n for key, n in subscription.misses().items()
                                if refill is None or not key.startswith(bus.topics.traj(""))})
            if refill is not None:  # chunks: the seq bookkeeping is exact (Zenoh's count is not, once refilled)
                metrics.update({**refill.lost(final), **refill.metrics()})
            stats_pub.put(encode(Stats(role="learner", id=learner_id, metrics=metrics)))

        def drain(limit: int = 4096) -> int:
            n = 0
            for subscription, offer in subscriptions:
                for received in subscription.drain(limit):
                    offer(received)
                    n += 1
            return n

        def publish_moved() -> None:
            for stream, outlet in outlets.items():
                if outlet.offer(method.weights(stream)):
                    outlet.put()

        last_stats = last_journal = 0.0
        last_activity = time.monotonic()
        said = (False, dict.fromkeys(method.holds, False))   # (done, holds) as the last stats said them
        while not stop:
            got = drain()
            if got:
                last_activity = time.monotonic()
                if method.holds != said[1]:   # arrivals began a hold: say it before training on
                    said = (method.done, method.holds)
                    publish_stats()
                    last_stats = time.monotonic()
            metrics = method.step(idle_s=time.monotonic() - last_activity)
            if metrics is not None:
                last_activity = time.monotonic()
                publish_moved()
                if method.checkpoint_due():
                    write_checkpoint(method, checkpoints, config.learner.keep_checkpoints, journal)
            elif got == 0:
                time.sleep(0.002)
            if refill is not None and refill.round():
                last_activity = time.monotonic()
            now = time.monotonic()
            if journal is not None and now - last_journal >= JOURNAL_INTERVAL_S:
                journal.write(method.ledger)
                last_journal = now
            state = (method.done, method.holds)
            if now - last_stats >= config.learner.stats_interval_s or state != said:
                said = state
                publish_stats()
                last_stats = now
        if refill is not None:  # what is still on its way first, then what never came, from the log
            drain_until_quiet(drain)
            refill.final()
        method.finish(drain)
        publish_moved()
        write_checkpoint(method, checkpoints, config.learner.keep_checkpoints, journal)
        if journal is not None:
            journal.close()
            write_ledger(method, run_dir, resume)
        publish_stats(final=True)
        log.info("learner stopped: %s", ", ".join(f"{s} v{v}" for s, v in method.versions().items()))
    finally:
        bus.close()
    return 0


__all__ = ["Method", "WeightsOutlet", "WriteFailed", "open_method", "resume_point", "run", "write_checkpoint",
           "write_ledger"]
