"""The bus: a thin layer over a Zenoh session with the project's delivery rules built in.

- Trajectories and weights are published RELIABLE with ``CongestionControl.BLOCK``: Zenoh's
  default (DROP) loses messages under load. Only stats use DROP.
- Subscribers receive into a bounded handler (FIFO blocks the sender's side when full, ring keeps
  the newest) and are drained by the caller's own loop, never worked on in Zenoh's dispatch
  thread, which is shared by every subscriber of the session.
- Every put carries an 8-byte attachment: the sender's wall-clock time in ns, which becomes the
  MCAP ``publish_time``.

Key expressions: ``zforce/<run>/<topic>/...``, built by :mod:`zforce.common.topics`.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import struct
import time
from typing import Callable, Iterator

import zenoh

from zforce.common.config import BusConfig
from zforce.common.topics import Topics

log = logging.getLogger(__name__)
@dataclasses.dataclass
class Received:
    key: str
    payload: bytes
    publish_time_ns: int
    receive_time_ns: int
    # Why the put's attachment (the sender's 8-byte time stamp) is unusable, "" when it is fine:
    # "missing_attachment", "bad_attachment" (wrong size) or "bad_publish_time" (negative).
    # Receivers count it as a rejection (data) or take the receive time (the recorder).
    attachment_error: str = ""


def zenoh_config(bus: BusConfig) -> zenoh.Config:
    config = zenoh.Config()
    config.insert_json5("mode", json.dumps(bus.mode))
    config.insert_json5("scouting/multicast/enabled", json.dumps(bus.multicast_scouting))
    if bus.listen:
        config.insert_json5("listen/endpoints", json.dumps(bus.listen))
    elif bus.mode != "client":
        # With no explicit listen endpoint a peer listens on loopback only, on a port the
        # OS picks; other peers learn it by gossip through whatever they connect to.
        config.insert_json5("listen/endpoints", json.dumps(["tcp/127.0.0.1:0"]))
    config.insert_json5("connect/endpoints", json.dumps(bus.connect))
    config.insert_json5("transport/shared_memory/enabled", json.dumps(bus.shared_memory))
    return config


def _stamp() -> bytes:
    return struct.pack("<q", time.time_ns())


def _sample_to_received(sample) -> Received:
    attachment = sample.attachment
    publish, error = 0, ""
    if attachment is None:
        error = "missing_attachment"
    else:
        raw = attachment.to_bytes()
        if len(raw) != 8:
            error = "bad_attachment"
        else:
            publish = struct.unpack("<q", raw)[0]
            if publish < 0:
                publish, error = 0, "bad_publish_time"
    return Received(str(sample.key_expr), sample.payload.to_bytes(), publish, time.time_ns(), error)


class Subscription:
    """A subscriber draining into a bounded handler; keep a reference or it is undeclared."""

    def __init__(self, session: zenoh.Session, key: str, capacity: int, ring: bool):
        handler = zenoh.handlers.RingChannel(capacity) if ring else zenoh.handlers.FifoChannel(capacity)
        self._subscriber = session.declare_subscriber(key, handler)

    def try_recv(self) -> Received | None:
        sample = self._subscriber.try_recv()
        return None if sample is None else _sample_to_received(sample)

    def recv(self, timeout_s: float) -> Received | None:
        """Next sample, or None after ``timeout_s``."""
        deadline = time.monotonic() + timeout_s
        while True:
            sample = self._subscriber.try_recv()
            if sample is not None:
                return _sample_to_received(sample)
            if time.monotonic() >= deadline:
                return None
            time.sleep(0.0005)

    def drain(self, limit: int = 1 << 30) -> Iterator[Received]:
        for _ in range(limit):
            sample = self._subscriber.try_recv()
            if sample is None:
                return
            yield _sample_to_received(sample)

    def close(self) -> None:
        self._subscriber.undeclare()


class Publisher:
    def __init__(self, session: zenoh.Session, key: str, reliable: bool):
        congestion = zenoh.CongestionControl.BLOCK if reliable else zenoh.CongestionControl.DROP
        self.key = key
        self._publisher = session.declare_publisher(
            key, congestion_control=congestion, reliability=zenoh.Reliability.RELIABLE)

    def put(self, payload: bytes) -> None:
        self._publisher.put(payload, attachment=_stamp())

    def close(self) -> None:
        self._publisher.undeclare()


class Bus:
    """One Zenoh session for one process, scoped to one run's key prefix."""

    def __init__(self, config: BusConfig, run: str):
        self.config = config
        self.run = run
        self.topics = Topics(run)
        self.session = zenoh.open(zenoh_config(config))
        self._keep: list = []

    def publisher(self, key: str, *, reliable: bool = True) -> Publisher:
        return Publisher(self.session, key, reliable)

    def subscribe(self, key: str, *, capacity: int = 1024, ring: bool = False) -> Subscription:
        return Subscription(self.session, key, capacity, ring)

    def serve(self, key: str, reply: Callable[[], bytes | None]) -> None:
        """Answer queries on ``key`` with ``reply()``'s bytes (nothing when it returns None)."""

        def on_query(query):
            payload = reply()
            if payload is not None:
                query.reply(key, payload, attachment=_stamp())

        self._keep.append(self.session.declare_queryable(key, on_query))

    def query(self, key: str, timeout_s: float = 2.0) -> list[Received]:
        out = []
        for reply in self.session.get(key, timeout=timeout_s):
            if reply.ok is not None:
                out.append(_sample_to_received(reply.ok))
        return out

    def token(self, key: str) -> None:
        """Declare a liveliness token: others see this process join, and leave when it dies."""
        self._keep.append(self.session.liveliness().declare_token(key))

    def alive(self, key: str, timeout_s: float = 1.0) -> list[str]:
        return [str(r.ok.key_expr) for r in self.session.liveliness().get(key, timeout=timeout_s)
                if r.ok is not None]

    def watch_liveliness(self, key: str, capacity: int = 1024):
        """A liveliness subscriber; its samples have kind PUT (joined) or DELETE (gone)."""
        subscriber = self.session.liveliness().declare_subscriber(
            key, zenoh.handlers.FifoChannel(capacity), history=True)
        self._keep.append(subscriber)
        return subscriber

    def close(self) -> None:
        for entity in self._keep:
            try:
                entity.undeclare()
            except Exception:  # already gone with a closing session
                pass
        self._keep.clear()
        self.session.close()
