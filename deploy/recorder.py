"""The recorder role: every key under ``zforce/<run>/**`` to MCAP, bytes as received.

Its own process, so a slow disk never slows the learner. Two paths in, so that nothing can
stall it:

- data keys (traj, episodes, weights, starts): one recovering FIFO subscription each
  (``Bus.subscribe(recover=True)``); never dropped, what is missed while the recorder is
  paused or restarting is fetched from the publishers' history, and what is gone beyond it is
  reported as ``lost/recorder/<key tail>`` in its stats and logged.
- everything else (stats, including its own, and unknown keys): a bounded queue fed by a
  callback that drops and counts overflow (``recorder/dropped/<kind>``), so a flood on some key
  cannot fill a FIFO and block Zenoh's delivery, and with it the recorder's own stats put.

Liveliness changes (a process joining or dying) are recorded too, as ``alive`` messages on the
token's key. The open MCAP chunk is flushed on a timer and whenever the bus goes quiet, so a
``kill -9`` loses at most about ``recorder.flush_interval_s`` of data and the file stays readable
up to its last chunk. A recorder restarted in a folder skips trajectory chunks already in its
files (publishers' history re-sends them), counting ``recorder/duplicates_skipped``. A write that
fails (disk full, read-only) ends it with one log line and exit code 3.
"""

from __future__ import annotations

import collections
import logging
import time
from pathlib import Path

import msgpack
import zenoh

from zforce.common.bus import Bus
from zforce.common.config import RunConfig, to_dict
from zforce.common.process import StopFlag, drain_until_quiet
from zforce.common.history import SeenChunks, published_count, refetch as refetch_from
from zforce.common.protocol import Stats, encode, peek
from zforce.common.recording import RunLog, read_log
from zforce.common.topics import split

log = logging.getLogger(__name__)

# Keys whose samples must all be recorded; the rest (stats, unknown) may be dropped, counted.
DATA_SEGMENTS = ("traj", "episodes", "weights", "starts")
EXIT_CANNOT_WRITE = 3


def recorded_chunks(run_dir: Path, stem: str = "log") -> set[tuple[str, int]]:
    """(actor, seq) of every trajectory chunk already in the folder's log files (a restarted
    recorder's predecessors); a cut or damaged file contributes what is readable."""
    paths = sorted(Path(run_dir).glob(f"{stem}-*.mcap"))
    seen: set[tuple[str, int]] = set()
    if paths:
        for message in read_log(paths, topics=["zforce/*/traj/**"]):
            header = peek(message.payload)
            if header is not None and header.actor is not None and header.seq is not None:
                seen.add((header.actor, header.seq))
    return seen


REFETCH_EVERY_S = 2.0    # how often missing chunks are asked for again
MAX_ACTOR_COUNTS = 256  # per-actor chunk counts in one stats message (the protocol caps it at 512 metrics)


def _is_data(key: str) -> bool:
    parts = split(key)
    return parts is not None and parts[1] in DATA_SEGMENTS


def _cannot_write(exc: OSError, path) -> int:
    log.error("recorder: cannot write %s: %s", exc.filename or path, exc.strerror or exc)
    return EXIT_CANNOT_WRITE


def run_recorder(config: RunConfig, run_dir: Path, recorder_id: str = "0") -> int:
    stop = StopFlag()
    cfg = config.recorder
    run_dir = Path(run_dir)
    seen = SeenChunks(recorded_chunks(run_dir))
    try:
        run_log = RunLog(run_dir, stem="log", config=to_dict(config), chunk_size=cfg.chunk_kib * 1024,
                         flush_interval_s=cfg.flush_interval_s, max_file_bytes=cfg.max_file_mib << 20)
    except OSError as exc:
        return _cannot_write(exc, run_dir)
    bus = Bus(config.bus, config.name)
    topics = bus.topics
    data_subs = [bus.subscribe(topics.key(segment, "**"), capacity=cfg.queue_samples, recover=True)
                 for segment in DATA_SEGMENTS]
    other_sub = bus.subscribe_dropping(topics.all(), capacity=cfg.other_queue_samples, skip=_is_data)
    liveliness = bus.watch_liveliness(topics.alive())
    stats_pub = bus.publisher(topics.stats("recorder", recorder_id), reliable=False)
    bus.token(topics.alive("recorder", recorder_id))
    log.info("recorder up: writing %s (%d chunks already recorded in this folder)",
             run_log.paths[-1] if run_log.paths else run_dir, len(seen))
    started = time.monotonic()
    last_stats = 0.0
    rejected: collections.Counter = collections.Counter()
    duplicates = 0
    reported_lost: dict[str, int] = {}
    prefix = topics.key("")
    live_actors: set[str] = set()
    waiting: dict[str, set[int]] = {}  # per actor, the seqs missing at the last refetch round
    refetched = 0
    last_refetch = time.monotonic()

    def write(received) -> None:
        nonlocal duplicates
        if received.attachment_error:  # recorded anyway, stamped with the receive time
            rejected[received.attachment_error] += 1
        if received.key.startswith(topics.key("traj", "")):
            header = peek(received.payload)
            if header is not None and header.actor is not None and header.seq is not None:
                if not seen.add(header.actor, header.seq):  # re-sent from a history: recorded before
                    duplicates += 1
                    return
        elif received.key.startswith(topics.key("stats", "actor", "")):
            if (published := published_count(topics, received)) is not None:
                seen.published(*published[:2])
        run_log.write(received.key, received.payload, log_time_ns=received.receive_time_ns,
                      publish_time_ns=received.publish_time_ns or received.receive_time_ns)

    def drain() -> int:
        n = 0
        for subscription in (*data_subs, other_sub):
            for received in subscription.drain(4096):
                write(received)
                n += 1
        while (sample := liveliness.try_recv()) is not None:
            event = "put" if sample.kind == zenoh.SampleKind.PUT else "delete"
            key = str(sample.key_expr)
            if key.startswith(topics.key("alive", "actor", "")):
                name = key[len(topics.key("alive", "actor", "")):]
                (live_actors.add if event == "put" else live_actors.discard)(name)
            payload = msgpack.packb({"v": 1, "kind": "alive", "key": key, "event": event})
            now = time.time_ns()
            run_log.write(key, payload, log_time_ns=now, publish_time_ns=now)
            n += 1
        return n

    def refetch() -> int:
        """Ask each live actor's chunk history for the seqs this folder lacks (common/history.py):
        Zenoh's recovery gives up after its fixed query timeout; the (actor, seq) bookkeeping
        knows exactly what is missing and asks again, every REFETCH_EVERY_S, until it is there
        or out of the actor's history."""
        got = 0
        for actor in seen.actors():
            if actor not in live_actors:
                continue  # a dead actor's history is gone with it; asking would only wait
            # Only what was missing a round ago too: a chunk can still be on its way.
            gaps = set(seen.gaps(actor))
            due, waiting[actor] = sorted(gaps & waiting.get(actor, set())), gaps
            if due:
                log.info("recorder: asking %s's history for %d missing chunks (seq %d..%d)", actor, len(due),
                         due[0], due[-1])
            found, bad = refetch_from(bus, topics, actor, due)
            if bad:
                rejected["bad_refetch"] += bad
            for received in found:
                before = len(seen)
                write(received)
                got += len(seen) - before
        return got

    def lost(final: bool = False) -> dict[str, int]:
        out: collections.Counter = collections.Counter()
        for subscription in data_subs:
            for key, count in subscription.misses().items():
                tail = key[len(prefix):] if key.startswith(prefix) else key
                if not tail.startswith("traj/"):  # chunks: the seq bookkeeping below is exact
                    out[f"lost/recorder/{tail}"] += count
        for actor, count in seen.missing(final).items():
            out[f"lost/recorder/traj/{actor}"] = count
        for name, count in out.items():
            if count != reported_lost.get(name):
                log.warning("recorder: %d samples of %s missed beyond recovery (bus.recovery_s = %g s)",
                            count, name[len("lost/recorder/"):], config.bus.recovery_s)
                reported_lost[name] = count
        return dict(out)

    def publish_stats(final: bool = False, drain_cut: bool = False) -> bytes:
        elapsed = max(time.monotonic() - started, 1e-9)
        metrics = {
            "recorder/messages": run_log.messages_written, "recorder/bytes": run_log.bytes_written,
            "rate/recorder_mb_per_s": run_log.bytes_written / elapsed / 1e6,
            "recorder/files": len(run_log.paths), "recorder/duplicates_skipped": duplicates,
            "recorder/final": final, "recorder/refetched": refetched,
            **({"recorder/stopped_while_receiving": True} if drain_cut else {}),
            **{f"recorder/dropped/{kind}": n for kind, n in other_sub.dropped.items()},
            **{f"recorder/rejected/{reason}": n for reason, n in rejected.items()},
            **(losses := lost(final)), "recorder/lost": sum(losses.values()),
            # The actors of this launch (the newest entries; stats hold at most 512 metrics).
            **{f"recorder/chunks/{actor}": n for actor, n in list(seen.counts().items())[-MAX_ACTOR_COUNTS:]}}
        payload = encode(Stats(role="recorder", id=recorder_id, metrics=metrics))
        stats_pub.put(payload)
        return payload

    code = 0
    unflushed = 0
    try:
        while not stop:
            got = drain()
            unflushed += got
            if got == 0:
                if unflushed:  # the bus went quiet: make what we hold durable now
                    run_log.flush()
                    unflushed = 0
                time.sleep(0.005)
            if time.monotonic() - last_refetch >= REFETCH_EVERY_S:
                refetched += refetch()
                last_refetch = time.monotonic()
            if time.monotonic() - last_stats >= 1.0:
                publish_stats()
                last_stats = time.monotonic()
        # The launcher stops the recorder last; a sender still publishing after every role of the
        # run stopped (outside the run) cannot hold it here: that is said in its final stats.
        drain_cut = not drain_until_quiet(drain)
        refetched += refetch()  # the actors that are still up can still fill a last gap
        # The final word (what was lost, dropped, skipped) goes into the log directly: our own
        # put reaches our subscription through Zenoh, but not before we stop draining.
        now = time.time_ns()
        run_log.write(stats_pub.key, publish_stats(final=True, drain_cut=drain_cut), log_time_ns=now,
                      publish_time_ns=now)
    except OSError as exc:
        code = _cannot_write(exc, run_log.paths[-1] if run_log.paths else run_dir)
    finally:
        try:
            run_log.close()
        except OSError as exc:
            if code == 0:
                code = _cannot_write(exc, run_log.paths[-1] if run_log.paths else run_dir)
        bus.close()
    log.info("recorder stopped: %d messages, %.1f MB in %s; %d duplicates skipped, dropped %s, "
             "rejected %s, lost %s", run_log.messages_written, run_log.bytes_written / 1e6,
             ", ".join(str(p) for p in run_log.paths), duplicates, dict(other_sub.dropped),
             dict(rejected), lost(final=True) or "none")
    return code
