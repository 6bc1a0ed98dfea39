"""The bus: a thin layer over a Zenoh session with the project's delivery rules built in.

- Trajectories and weights are published RELIABLE with ``CongestionControl.BLOCK``: Zenoh's
  default (DROP) loses messages under load. Only stats use DROP.
- Subscribers receive into a bounded handler (FIFO blocks the sender's side when full, ring keeps
  the newest) and are drained by the caller's own loop, never worked on in Zenoh's dispatch
  thread, which is shared by every subscriber of the session. :class:`DroppingSubscription`
  is the exception for lossy traffic: a tiny callback that drops and counts overflow.
- Reliable publishers keep a history of ``bus.recovery_s`` (sized in samples by
  :func:`history_samples`); ``subscribe(..., recover=True)`` fetches what it missed from it and
  counts what is gone (:meth:`Subscription.misses`). Both are Zenoh's ``zenoh.ext`` advanced
  publisher and subscriber; no session timestamping is needed (the history is bounded by count).
- Every put carries an 8-byte attachment: the sender's wall-clock time in ns, which becomes the
  MCAP ``publish_time``.

Key expressions: ``zforce/<run>/<topic>/...``, built by :mod:`zforce.common.topics`.
"""

from __future__ import annotations

import collections
import dataclasses
import json
import logging
import math
import os
import re
import struct
import threading
import time
from pathlib import Path
from typing import Callable, Iterable, Iterator

import zenoh
import zenoh.ext as zenoh_ext

from zforce.common.config import BusConfig, ConfigError
from zforce.common.topics import Topics, kind_of

log = logging.getLogger(__name__)

# Period of a reliable publisher's heartbeat (sent only when it published since the last one).
HEARTBEAT_S = 1.0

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


TLS_ROLES = ("router", "learner", "recorder", "actor")  # the certificates `zforce certs` makes


class BusSecurityError(ConfigError):
    """A TLS or usrpwd file that is missing, unreadable or wrong; the message names the file."""


class BusOpenError(RuntimeError):
    """The session could not be opened: no router at the endpoint, or it refused this process."""


def _read(path: Path, what: str) -> bytes:
    try:
        return path.read_bytes()
    except FileNotFoundError:
        raise BusSecurityError(f"{path}: no such file ({what}; `zforce certs --out DIR` makes them)") from None
    except OSError as exc:
        raise BusSecurityError(f"{path}: cannot read {what}: {exc.strerror or exc}") from None


def _certificate(path: Path, what: str):
    from cryptography import x509

    pem = _read(path, what)
    try:
        return x509.load_pem_x509_certificate(pem)
    except ValueError:
        raise BusSecurityError(f"{path}: not a PEM certificate ({what})") from None


def certificate_common_name(path: Path) -> str:
    from cryptography.x509.oid import NameOID

    names = _certificate(Path(path), "a certificate").subject.get_attributes_for_oid(NameOID.COMMON_NAME)
    return str(names[0].value) if names else ""


def tls_files(tls_dir: str, role: str) -> tuple[Path, Path, Path]:
    """``(ca.pem, <role>.pem, <role>.key)`` in ``tls_dir``, checked before Zenoh sees them: each
    readable and PEM, the certificate's CN the role, signed by ca.pem, the key its own."""
    from cryptography.exceptions import InvalidSignature
    from cryptography.hazmat.primitives import serialization

    if not role:
        raise BusSecurityError("bus.tls_role: empty; which certificate in bus.tls_dir does this process use?")
    folder = Path(tls_dir)
    if not folder.is_dir():
        raise BusSecurityError(f"{folder}: bus.tls_dir is not a folder (`zforce certs --out {folder}` makes one)")
    ca_path, cert_path, key_path = folder / "ca.pem", folder / f"{role}.pem", folder / f"{role}.key"
    ca = _certificate(ca_path, "the run's CA certificate")
    cert = _certificate(cert_path, f"the {role} certificate")
    key_pem = _read(key_path, f"the {role} private key")
    try:
        key = serialization.load_pem_private_key(key_pem, password=None)
    except (ValueError, TypeError):
        raise BusSecurityError(f"{key_path}: not an unencrypted PEM private key") from None
    name = certificate_common_name(cert_path)
    if name != role:
        raise BusSecurityError(f"{cert_path}: its common name is {name!r}, not {role!r}")
    try:
        cert.verify_directly_issued_by(ca)
    except (ValueError, TypeError, InvalidSignature):
        raise BusSecurityError(f"{cert_path}: not signed by {ca_path} (certificates of another run?)") from None
    spki = serialization.PublicFormat.SubjectPublicKeyInfo
    if (key.public_key().public_bytes(serialization.Encoding.DER, spki)
            != cert.public_key().public_bytes(serialization.Encoding.DER, spki)):
        raise BusSecurityError(f"{key_path}: not the private key of {cert_path}")
    exposure = key_exposure(key_path.stat(), os.getuid())
    if exposure:
        log.warning("%s is readable by %s (chmod 600 it)", key_path, exposure)
    return ca_path, cert_path, key_path


def key_exposure(st: os.stat_result, uid: int) -> str:
    """Who else a private key's mode lets read it, "" for nobody worth a warning: every user
    (any "other" bit), or its group where the key is this user's own file (chmod can fix it).
    A group-readable file of another owner is a platform's provision, not a slip: Kubernetes
    mounts a Secret as root's files, and with the pod's fsGroup, 0440 (deploy/k8s) is the mode
    that lets a non-root pod user, and only it, read the key."""
    if st.st_mode & 0o007:
        return "every user of this machine"
    if st.st_mode & 0o070 and st.st_uid == uid:
        return "its group"
    return ""


def usrpwd_login(path: str) -> tuple[str, str]:
    """The ``user:password`` on the one line of a client's usrpwd file."""
    lines = [line.strip() for line in _read(Path(path), "the user:password file").decode(
        "utf-8", "replace").splitlines() if line.strip()]
    if len(lines) != 1 or ":" not in lines[0] or lines[0].startswith(":") or lines[0].endswith(":"):
        raise BusSecurityError(f"{path}: expected one line user:password (the router's file lists many)")
    user, password = lines[0].split(":", 1)
    return user, password


def zenoh_config(bus: BusConfig, access_control: dict | None = None) -> zenoh.Config:
    """The session's Zenoh config; ``access_control`` (a router's ACL, deploy/security.py)."""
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
    if bus.tls_dir:
        ca, cert, key = tls_files(bus.tls_dir, bus.tls_role)
        # The same certificate for both sides of every link: a router also connects to routers.
        tls = {"root_ca_certificate": str(ca), "enable_mtls": True,
               "listen_certificate": str(cert), "listen_private_key": str(key),
               "connect_certificate": str(cert), "connect_private_key": str(key)}
        config.insert_json5("transport/link/tls", json.dumps(tls))
    if bus.usrpwd_file:
        if bus.mode == "router":
            _read(Path(bus.usrpwd_file), "the router's user:password file")
            config.insert_json5("transport/auth/usrpwd/dictionary_file", json.dumps(bus.usrpwd_file))
        else:
            user, password = usrpwd_login(bus.usrpwd_file)
            config.insert_json5("transport/auth/usrpwd", json.dumps({"user": user, "password": password}))
    if access_control is not None:
        config.insert_json5("access_control", json.dumps(access_control))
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
    """A subscriber draining into a bounded handler; keep a reference or it is undeclared.

    ``recover=True`` makes it a Zenoh advanced subscriber: it detects, per publisher, the
    samples it missed (sequence numbers carried by :class:`Publisher`'s advanced publisher and
    its heartbeat), fetches them from that publisher's history (late joiners and publishers
    that come back get the history too), and counts what the history no longer holds in
    :meth:`misses`. Recovered samples arrive late, so out of order.
    """

    def __init__(self, session: zenoh.Session, key: str, capacity: int, ring: bool,
                 recover: bool = False):
        handler = zenoh.handlers.RingChannel(capacity) if ring else zenoh.handlers.FifoChannel(capacity)
        self.key = key
        self._extras: list = []
        self._lock = threading.Lock()
        self._missed: collections.Counter = collections.Counter()  # publisher key -> samples
        self._source_keys: dict[str, str] = {}  # "<zid>/<eid>" of a publisher -> its key
        if not recover:
            self._subscriber = session.declare_subscriber(key, handler)
            return
        if ring:
            raise ValueError("recover=True needs a FIFO: a ring drops what recovery fetched")
        self._subscriber = zenoh_ext.declare_advanced_subscriber(
            session, key, handler,
            history=zenoh_ext.HistoryConfig(detect_late_publishers=True),
            recovery=zenoh_ext.RecoveryConfig(periodic_queries=None, heartbeat=True),
            subscriber_detection=True)
        # Both callbacks run in Zenoh's threads: they only touch two small dicts under a lock.
        self._extras.append(self._subscriber.detect_publishers(self._on_publisher, history=True))
        self._extras.append(self._subscriber.sample_miss_listener(self._on_miss))

    def _on_publisher(self, sample) -> None:
        # An advanced publisher's token: <publisher key>/@adv/pub/<zid>/<eid>/...
        token = str(sample.key_expr)
        if "/@adv/pub/" not in token:
            return
        publisher_key, rest = token.split("/@adv/pub/", 1)
        parts = rest.split("/")
        if len(parts) >= 2:
            with self._lock:
                self._source_keys[_source_name(parts[0], parts[1])] = publisher_key

    def _on_miss(self, miss) -> None:
        source = miss.source
        name = _source_name(str(source.zid), str(source.eid))
        with self._lock:
            key = self._source_keys.get(name, f"unknown-publisher/{name}")
            self._missed[key] += int(miss.nb)
        log.warning("%d samples from %s are lost beyond recovery (no longer in its history)",
                    miss.nb, key)

    def misses(self) -> dict[str, int]:
        """Samples known to be missed beyond recovery, per publisher key (recover=True only)."""
        with self._lock:
            return dict(self._missed)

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
        for entity in (*self._extras, self._subscriber):
            try:
                entity.undeclare()
            except Exception:  # already gone with a closing session
                pass
        self._extras.clear()


def _source_name(zid: str, eid: str) -> str:
    return f"{zid.lower()}/{eid}"


class DroppingSubscription:
    """A subscriber that can never block its senders: samples go into a bounded queue from a
    callback that drops (and counts, per kind of key) whatever does not fit, and ignores keys
    for which ``skip(key)`` is true (those have their own subscription).

    For traffic where losing samples is acceptable but silence is not (stats, unknown keys): a
    FIFO handler would block Zenoh's delivery when full, and with it every put of this process
    that the subscription matches, including its own.
    """

    def __init__(self, session: zenoh.Session, key: str, capacity: int,
                 skip: Callable[[str], bool] = lambda key: False):
        self.capacity = capacity
        self.dropped: collections.Counter = collections.Counter()  # kind_of(key) -> samples
        self._queue: collections.deque = collections.deque()
        self._skip = skip

        def on_sample(sample) -> None:  # Zenoh's thread: cheap, never waits
            key = str(sample.key_expr)
            if self._skip(key):
                return
            if len(self._queue) >= self.capacity:
                self.dropped[kind_of(key)] += 1
                return
            self._queue.append(_sample_to_received(sample))

        self._subscriber = session.declare_subscriber(key, on_sample)

    def drain(self, limit: int = 1 << 30) -> Iterator[Received]:
        for _ in range(limit):
            try:
                yield self._queue.popleft()
            except IndexError:
                return

    def close(self) -> None:
        try:
            self._subscriber.undeclare()
        except Exception:  # already gone with a closing session
            pass


def history_samples(config: BusConfig, sample_bytes: int) -> int:
    """How many samples a reliable publisher keeps for receivers that come back: ``recovery_s``
    at the bounded rate ``history_rate_hz``, within ``history_mib`` for samples of this size."""
    by_time = math.ceil(config.recovery_s * config.history_rate_hz)
    by_memory = (config.history_mib << 20) // max(sample_bytes, 1)
    return max(1, min(by_time, by_memory))


class Publisher:
    """A publisher; a reliable one (BLOCK) given a ``history`` config keeps
    :func:`history_samples` samples for late or returning receivers: a Zenoh advanced publisher
    with a cache, sequence numbers, a heartbeat announcing the last one, and a liveliness token
    so that subscribers detect it and fetch its history. It is declared at the first put, whose
    size sizes the cache (the payloads of one key are of one size: chunks, weights of one model).
    """

    def __init__(self, session: zenoh.Session, key: str, reliable: bool,
                 history: BusConfig | None = None):
        self.key = key
        self.history = 0  # samples kept, once declared
        self._session = session
        self._history_config = history if reliable else None
        self._congestion = zenoh.CongestionControl.BLOCK if reliable else zenoh.CongestionControl.DROP
        self._publisher = None
        if self._history_config is None:
            self._publisher = session.declare_publisher(
                key, congestion_control=self._congestion, reliability=zenoh.Reliability.RELIABLE)

    def _declare_advanced(self, sample_bytes: int):
        self.history = history_samples(self._history_config, sample_bytes)
        log.debug("%s keeps %d samples of history", self.key, self.history)
        return zenoh_ext.declare_advanced_publisher(
            self._session, self.key, congestion_control=self._congestion,
            reliability=zenoh.Reliability.RELIABLE,
            # Replies to recovery queries must not be dropped either (the default is DROP,
            # which lost part of a large recovery burst in our trials).
            cache=zenoh_ext.CacheConfig(self.history, replies_config=zenoh_ext.RepliesConfig(
                congestion_control=zenoh.CongestionControl.BLOCK)),
            # A heartbeat (only when something new was sent) lets a receiver notice that it
            # missed the last samples even when no later sample comes to reveal the gap.
            sample_miss_detection=zenoh_ext.MissDetectionConfig(
                heartbeat=None, sporadic_heartbeat=HEARTBEAT_S),
            publisher_detection=True)

    def put(self, payload: bytes) -> bytes:
        """Publish ``payload``; returns the time-stamp attachment it went out with."""
        if self._publisher is None:
            self._publisher = self._declare_advanced(len(payload))
        stamp = _stamp()
        self._publisher.put(payload, attachment=stamp)
        return stamp

    def close(self) -> None:
        if self._publisher is not None:
            self._publisher.undeclare()


class Bus:
    """One Zenoh session for one process, scoped to one run's key prefix."""

    def __init__(self, config: BusConfig, run: str, access_control: dict | None = None):
        self.config = config
        self.run = run
        self.topics = Topics(run)
        zconfig = zenoh_config(config, access_control)
        try:
            self.session = zenoh.open(zconfig)
        except zenoh.ZError as exc:
            reason = re.sub(r"\s+at \S+\.rs:\d+\.?", "", str(exc)).strip()  # Zenoh's source locations
            if "listen" in reason.lower():
                raise BusOpenError(f"cannot listen on {', '.join(config.listen)}: {reason}") from None
            hint = (" (is the router up, and does it accept this process's certificate or password?)"
                    if config.tls_dir or config.usrpwd_file else " (is the router up?)")
            raise BusOpenError(f"cannot join {', '.join(config.connect) or 'the bus'}: {reason}{hint}") from None
        self._keep: list = []

    def publisher(self, key: str, *, reliable: bool = True) -> Publisher:
        """Reliable (BLOCK) publishers keep :func:`history_samples` samples; DROP ones none."""
        return Publisher(self.session, key, reliable, self.config)

    def subscribe(self, key: str, *, capacity: int = 1024, ring: bool = False,
                  recover: bool = False) -> Subscription:
        return Subscription(self.session, key, capacity, ring, recover)

    def subscribe_dropping(self, key: str, *, capacity: int,
                           skip: Callable[[str], bool] = lambda key: False) -> DroppingSubscription:
        return DroppingSubscription(self.session, key, capacity, skip)

    def serve(self, key: str, reply: Callable[[], bytes | None]) -> None:
        """Answer queries on ``key`` with ``reply()``'s bytes (nothing when it returns None)."""

        def on_query(query):
            payload = reply()
            if payload is not None:
                query.reply(key, payload, attachment=_stamp())

        self._keep.append(self.session.declare_queryable(key, on_query))

    def serve_many(self, key: str, replies: Callable[[str], Iterable[tuple[bytes, bytes]]]) -> None:
        """Answer queries on ``key`` with every (payload, 8-byte stamp) ``replies(parameters)``
        gives; the stamp is the original put's, so a re-fetched sample keeps its publish time."""

        def on_query(query):
            for payload, stamp in replies(str(query.parameters)):
                query.reply(key, payload, attachment=stamp)

        self._keep.append(self.session.declare_queryable(key, on_query))

    def query(self, key: str, timeout_s: float = 2.0, *, every_reply: bool = False) -> list[Received]:
        """Replies to a query on ``key`` (a selector: ``key?a=1;b=2``). Zenoh consolidates replies
        on one key to the latest by default; ``every_reply`` keeps them all (serve_many)."""
        out = []
        consolidation = zenoh.ConsolidationMode.NONE if every_reply else None
        for reply in self.session.get(key, timeout=timeout_s, consolidation=consolidation):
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
