"""The recorder role: every key under ``zforce/<run>/**`` to MCAP, bytes as received.

Its own process, so a slow disk never slows the learner. Liveliness changes (a process joining
or dying) are recorded too, as ``alive`` messages on the token's key. The open MCAP chunk is
flushed on a timer and whenever the bus goes quiet, so a ``kill -9`` loses at most about
``recorder.flush_interval_s`` of data and the file stays readable up to its last chunk.
"""

from __future__ import annotations

import logging
import time
from pathlib import Path

import msgpack
import zenoh

from zforce.common.bus import Bus
from zforce.common.config import RunConfig, to_dict
from zforce.common.process import StopFlag, drain_until_quiet
from zforce.common.protocol import Stats, encode
from zforce.common.recording import RunLog

log = logging.getLogger(__name__)


def run_recorder(config: RunConfig, run_dir: Path, recorder_id: str = "0") -> int:
    stop = StopFlag()
    cfg = config.recorder
    run_log = RunLog(Path(run_dir), stem="log", config=to_dict(config), chunk_size=cfg.chunk_kib * 1024,
                     flush_interval_s=cfg.flush_interval_s, max_file_bytes=cfg.max_file_mib << 20)
    bus = Bus(config.bus, config.name)
    subscription = bus.subscribe(bus.topics.all(), capacity=cfg.queue_samples)
    liveliness = bus.watch_liveliness(bus.topics.alive())
    stats_pub = bus.publisher(bus.topics.stats("recorder", recorder_id), reliable=False)
    bus.token(bus.topics.alive("recorder", recorder_id))
    log.info("recorder up: writing %s", run_log.paths[-1] if run_log.paths else run_dir)
    started = time.monotonic()
    last_stats = 0.0

    def drain() -> int:
        n = 0
        for received in subscription.drain(4096):
            run_log.write(received.key, received.payload, log_time_ns=received.receive_time_ns,
                          publish_time_ns=received.publish_time_ns or received.receive_time_ns)
            n += 1
        while (sample := liveliness.try_recv()) is not None:
            event = "put" if sample.kind == zenoh.SampleKind.PUT else "delete"
            key = str(sample.key_expr)
            payload = msgpack.packb({"v": 1, "kind": "alive", "key": key, "event": event})
            now = time.time_ns()
            run_log.write(key, payload, log_time_ns=now, publish_time_ns=now)
            n += 1
        return n

    def publish_stats() -> None:
        elapsed = max(time.monotonic() - started, 1e-9)
        stats_pub.put(encode(Stats(role="recorder", id=recorder_id, metrics={
            "recorder/messages": run_log.messages_written, "recorder/bytes": run_log.bytes_written,
            "rate/recorder_mb_per_s": run_log.bytes_written / elapsed / 1e6,
            "recorder/files": len(run_log.paths)})))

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
            if time.monotonic() - last_stats >= 1.0:
                publish_stats()
                last_stats = time.monotonic()
        drain_until_quiet(drain)  # the launcher stops the recorder last
    finally:
        run_log.close()
        bus.close()
    log.info("recorder stopped: %d messages, %.1f MB in %s", run_log.messages_written,
             run_log.bytes_written / 1e6, ", ".join(str(p) for p in run_log.paths))
    return 0
