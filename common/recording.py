"""The run log: every bus sample, bytes as received, in MCAP files; and reading them back.

Layout (DESIGN.md, "Recording and replay"): one channel per key expression (topic = the key),
message encoding ``msgpack``, one JSON Schema per kind, ``log_time`` = receive time,
``publish_time`` = the sender's timestamp, chunked and zstd-compressed, the resolved run config
as metadata ``zforce.config``. Files rotate by size: ``<dir>/<stem>-000.mcap``, ``-001``, ...

Crash safety: the MCAP writer keeps the open chunk in memory, so :class:`RunLog` closes it on a
timer (``flush_interval_s``) and the recorder also calls :meth:`RunLog.flush` when idle. A file
cut by ``kill -9`` is then readable up to its last complete chunk, which :func:`read_log` does
with the streaming reader (the seeking reader needs the footer) and stops cleanly at the cut.
"""

from __future__ import annotations

import collections
import dataclasses
import datetime
import json
import logging
import re
import time
import tomllib
from functools import lru_cache
from pathlib import Path
from typing import Iterator

from mcap.exceptions import EndOfFile
from mcap.reader import SeekingReader
from mcap.records import Channel, Chunk, Message, Metadata
from mcap.stream_reader import StreamReader, breakup_chunk
from mcap.well_known import MessageEncoding, SchemaEncoding
from mcap.writer import CompressionType, Writer

from zforce.common import protocol
from zforce.common.topics import kind_of

log = logging.getLogger(__name__)

CONFIG_METADATA = "zforce.config"
def key_matches(pattern: str, key: str) -> bool:
    """Zenoh key-expression matching: ``*`` is exactly one segment, ``**`` zero or more."""
    return _match(tuple(pattern.split("/")), tuple(key.split("/")))


@lru_cache(maxsize=4096)
def _match(pat: tuple, key: tuple) -> bool:
    if not pat:
        return not key
    head, rest = pat[0], pat[1:]
    if head == "**":
        return any(_match(rest, key[i:]) for i in range(len(key) + 1))
    if not key:
        return False
    return (head == "*" or head == key[0]) and _match(rest, key[1:])


# ----------------------------------------------------------------------------------- schemas
# JSON Schemas describing the msgpack maps of protocol.py, so a log documents itself. JSON has
# no bytes type: msgpack ``bin`` fields are described, not typed. tests/test_recording.py checks
# that every dataclass field appears here, so the two cannot drift apart silently.
_DRAFT = "https://json-schema.org/draft/2020-12/schema"
_BYTES = {"description": "msgpack bin", "contentMediaType": "application/octet-stream"}
_ARRAY = {"type": "object", "required": ["dtype", "shape", "data"], "additionalProperties": False,
          "properties": {"dtype": {"enum": sorted(protocol.DTYPES)},
                         "shape": {"type": "array", "items": {"type": "integer", "minimum": 0},
                                   "maxItems": protocol.MAX_DIMS},
                         "data": dict(_BYTES, description="little-endian, C order")}}
_STR = {"type": "string", "maxLength": protocol.MAX_STR}
_UINT = {"type": "integer", "minimum": 0}


def _kind_schema(kind: str, fields: dict, optional: tuple = ()) -> dict:
    properties = {"v": {"const": protocol.VERSION}, "kind": {"const": kind}, **fields}
    return {"$schema": _DRAFT, "title": f"zforce.{kind}", "type": "object",
            "properties": properties, "required": [n for n in properties if n not in optional]}


SCHEMAS: dict[str, dict] = {
    "traj": _kind_schema("traj", {
        "actor": _STR, "seq": _UINT, "env_index": _UINT, "episode": _UINT, "t0": _UINT,
        "policy_version": _UINT, "behaviour": _STR, "env_id": _STR,
        **{name: _ARRAY for name in ("obs", "actions", "rewards", "terminated", "truncated",
                                     "logp", "qpos", "qvel")},
        "time_ns": _UINT}, optional=("logp", "qpos", "qvel")),
    "episode": _kind_schema("episode", {
        "actor": _STR, "env_index": _UINT, "episode": _UINT, "episode_return": {"type": "number"},
        "length": _UINT, "behaviour": _STR, "policy_version": _UINT, "env_id": _STR,
        "time_ns": _UINT}),
    "weights": _kind_schema("weights", {
        "name": _STR, "version": _UINT, "sha256": _STR, "data": dict(_BYTES, description="safetensors"),
        "config": {"type": "object"}, "time_ns": _UINT}),
    "stats": _kind_schema("stats", {
        "role": _STR, "id": _STR, "time_ns": _UINT,
        "metrics": {"type": "object", "maxProperties": protocol.MAX_STATS_ENTRIES,
                    "additionalProperties": {"type": ["number", "string", "boolean", "null"]}}}),
    "starts": _kind_schema("starts", {
        "id": _UINT, "env_id": _STR, "model_version": _UINT, "qpos": _ARRAY, "qvel": _ARRAY,
        "sources": {"type": "array", "items": {"type": "array", "minItems": 3, "maxItems": 3}},
        "time_ns": _UINT}),
    "alive": {"$schema": _DRAFT, "title": "zforce.alive", "type": "object",
              "required": ["key", "event"],
              "properties": {"key": {"type": "string"}, "event": {"enum": ["put", "delete"]}}},
    "unknown": {"$schema": _DRAFT, "title": "zforce.unknown",
                "description": "a key outside the known kinds: any msgpack value"},
}


# ----------------------------------------------------------------------------------- writing
def _finish_open_chunk(writer: Writer) -> None:
    """Close the open chunk and push it to the OS, so a kill -9 cannot lose it.

    mcap 1.6.0's public ``Writer.flush()`` does exactly this (finalize chunk + its message
    indexes, write, ``stream.flush()``) and writes nothing when the chunk is empty; no private
    method is needed. It does not fsync: data survives a process crash, not a power loss.
    """
    writer.flush()


class RunLog:
    """Writes every sample to MCAP, rotating files by size; see the module docstring.

    A new RunLog in a directory that already holds ``<stem>-NNN.mcap`` files (a restarted
    recorder) continues the numbering instead of overwriting what is there.
    """

    def __init__(self, directory: str | Path, *, stem: str = "log", config: dict | None = None,
                 chunk_size: int = 256 * 1024, flush_interval_s: float = 1.0,
                 max_file_bytes: int = 1 << 30):
        self.directory = Path(directory)
        self.directory.mkdir(parents=True, exist_ok=True)
        self.stem = stem
        self.config = config
        self.chunk_size = chunk_size
        self.flush_interval_s = flush_interval_s
        self.max_file_bytes = max_file_bytes
        self.paths: list[Path] = []
        self.messages_written = 0
        self.bytes_written = 0
        self._closed = False
        self._file = None
        self._writer: Writer | None = None
        self._channels: dict[str, int] = {}
        self._schemas: dict[str, int] = {}
        self._sequence: collections.Counter = collections.Counter()
        self._last_flush = time.monotonic()
        existing = [_file_index(p) for p in self.directory.glob(f"{stem}-*.mcap")]
        self._next_index = max([i for i in existing if i is not None], default=-1) + 1
        self._open()  # the first file exists (with the config) even before any message

    def _open(self) -> None:
        path = self.directory / f"{self.stem}-{self._next_index:03d}.mcap"
        self._next_index += 1
        self._file = open(path, "wb")
        self._writer = Writer(self._file, chunk_size=self.chunk_size,
                              compression=CompressionType.ZSTD)
        self._writer.start(profile="", library="zforce")
        if self.config is not None:
            self._writer.add_metadata(CONFIG_METADATA,
                                      {"json": json.dumps(self.config, sort_keys=True, default=str)})
        self._file.flush()
        self._channels.clear()
        self._schemas.clear()
        self.paths.append(path)
        log.info("recording to %s", path)

    def _close_file(self) -> None:
        if self._writer is not None:
            writer, file, self._writer, self._file = self._writer, self._file, None, None
            try:
                writer.finish()
            finally:  # a full disk fails finish(): still let go of the file, then raise
                try:
                    file.close()
                except OSError:
                    if not file.closed:
                        raise

    def _channel(self, key: str) -> int:
        channel = self._channels.get(key)
        if channel is None:
            kind = kind_of(key)
            schema = self._schemas.get(kind)
            if schema is None:
                schema = self._writer.register_schema(
                    f"zforce.{kind}", SchemaEncoding.JSONSchema,
                    json.dumps(SCHEMAS[kind], sort_keys=True).encode())
                self._schemas[kind] = schema
            channel = self._writer.register_channel(key, MessageEncoding.MessagePack, schema,
                                                    {"kind": kind})
            self._channels[key] = channel
        return channel

    def write(self, key: str, payload: bytes, *, log_time_ns: int, publish_time_ns: int) -> None:
        if self._closed:
            raise RuntimeError("RunLog.write after close()")
        if self._writer is None:
            self._open()
        self._sequence[key] += 1
        self._writer.add_message(self._channel(key), log_time=log_time_ns, data=bytes(payload),
                                 publish_time=publish_time_ns,
                                 sequence=self._sequence[key] & 0xFFFFFFFF)
        self.messages_written += 1
        self.bytes_written += len(payload)
        if time.monotonic() - self._last_flush >= self.flush_interval_s:
            self.flush()
        if self._file.tell() >= self.max_file_bytes:
            # Open the next file lazily, so that closing right after a rotation leaves no
            # empty file behind.
            self._close_file()

    def flush(self) -> None:
        """Make everything written so far survive a crash of this process."""
        self._last_flush = time.monotonic()
        if self._writer is not None:
            _finish_open_chunk(self._writer)

    def close(self) -> None:
        """Write the summary and footer; safe to call more than once."""
        if not self._closed:
            self._closed = True
            self._close_file()

    def __enter__(self) -> RunLog:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


# ----------------------------------------------------------------------------------- reading
@dataclasses.dataclass
class LogMessage:
    key: str
    payload: bytes
    log_time_ns: int
    publish_time_ns: int


def _file_index(path: Path) -> int | None:
    match = re.search(r"-(\d+)\.mcap$", path.name)
    return int(match.group(1)) if match else None


def _sort_key(path: Path) -> tuple:
    index = _file_index(path)
    return (re.sub(r"-\d+\.mcap$", "", path.name), -1 if index is None else index, path.name)


def _resolve_paths(paths) -> list[Path]:
    """A file, a directory of *.mcap, or a list of either; rotated files in numeric order."""
    items = [paths] if isinstance(paths, (str, Path)) else list(paths)
    out: list[Path] = []
    for item in map(Path, items):
        if item.is_dir():
            files = list(item.glob("*.mcap"))
            # -1000 must come after -999, which plain name order gets wrong
            files.sort(key=_sort_key)
            out += files
        else:
            out.append(item)
    return out


def _parse_config(metadata: dict) -> dict | None:
    if "json" in metadata:
        return json.loads(metadata["json"])
    if "toml" in metadata:
        return tomllib.loads(metadata["toml"])
    return None


class LogReader:
    """Iterates over the messages of one or more run-log files, in file order.

    Every pass recomputes ``truncated`` (some file lacks its footer or is cut/corrupt) and
    ``errors`` (one line per damaged file); iteration never raises for a damaged file, it stops
    reading that file at the damage and goes on with the next. ``config`` is the first
    ``zforce.config`` metadata found; reading it before iterating scans the files' heads only.
    Time range: ``start_ns <= log_time < end_ns``. A closed file (footer and statistics intact)
    whose messages all lie outside the range is skipped unopened: its summary says so, and a
    file holds its own channel records. So a read from a recent time costs the files since then,
    not the whole log (files rotate at ``recorder.max_file_mib``); an open or cut file is read.
    """

    def __init__(self, paths, *, topics: list[str] | None = None, start_ns: int | None = None,
                 end_ns: int | None = None):
        self.paths = _resolve_paths(paths)
        self.topics = list(topics) if topics is not None else None
        self.start_ns, self.end_ns = start_ns, end_ns
        self.truncated = False
        self.errors: list[str] = []
        self._config: dict | None = None
        self._config_scanned = False

    @property
    def config(self) -> dict | None:
        if self._config is None and not self._config_scanned:
            self._config_scanned = True
            for path in self.paths:
                for record in self._records(path, heads_only=True):
                    if isinstance(record, Metadata) and record.name == CONFIG_METADATA:
                        self._config = _parse_config(record.metadata)
                        return self._config
        return self._config

    def _records(self, path: Path, *, heads_only: bool = False, report: bool = False):
        """Top-level records of one file (chunks not opened); stops at the first damage."""
        size = -1
        try:
            size = path.stat().st_size
            with open(path, "rb") as stream:
                # No record can be longer than the file: a corrupt length fails fast.
                reader = StreamReader(stream, emit_chunks=True, validate_crcs=True,
                                      record_size_limit=size)
                # The stream reader only ends after the footer and the closing magic; a cut
                # anywhere before raises (EndOfFile, struct.error, a CRC error, ...).
                for record in reader.records:
                    if heads_only and isinstance(record, Chunk):
                        return
                    yield record
        except Exception as exc:  # mcap raises many types for cut or corrupt bytes
            if report:
                reason = ("empty file" if size == 0 else "ends before its footer (cut)"
                          if isinstance(exc, EndOfFile) else f"{type(exc).__name__}: {exc}")
                self._damaged(path, reason)

    def _damaged(self, path: Path, reason: str) -> None:
        self.truncated = True
        self.errors.append(f"{path}: {reason}")
        log.warning("run log %s is cut or damaged (%s); read up to the damage", path, reason)

    def _wanted(self, topic: str, cache: dict) -> bool:
        if self.topics is None:
            return True
        if topic not in cache:
            cache[topic] = any(key_matches(p, topic) for p in self.topics)
        return cache[topic]

    def __iter__(self) -> Iterator[LogMessage]:
        self.truncated = False
        self.errors = []
        wanted: dict[str, bool] = {}
        for path in self.paths:
            if not self._outside_range(path):
                yield from self._file_messages(path, wanted)

    def _outside_range(self, path: Path) -> bool:
        """Whether a closed file's statistics put every message outside the time range."""
        if self.start_ns is None and self.end_ns is None:
            return False
        try:
            with open(path, "rb") as stream:
                summary = SeekingReader(stream, validate_crcs=True).get_summary()
        except Exception:  # no footer yet (the file being written), cut or corrupt: read it
            return False
        stats = summary.statistics if summary is not None else None
        if stats is None or stats.message_count == 0:
            return False
        return ((self.start_ns is not None and stats.message_end_time < self.start_ns)
                or (self.end_ns is not None and stats.message_start_time >= self.end_ns))

    def _file_messages(self, path: Path, wanted: dict) -> Iterator[LogMessage]:
        start = self.start_ns if self.start_ns is not None else -1
        end = self.end_ns if self.end_ns is not None else 1 << 64
        channels: dict[int, str] = {}
        for record in self._records(path, report=True):
            if isinstance(record, Metadata):
                if record.name == CONFIG_METADATA and self._config is None:
                    self._config = _parse_config(record.metadata)
                continue
            # A chunk outside the time range cannot be skipped unopened: the channel records
            # that later chunks' messages refer to may live in it.
            try:
                inner = breakup_chunk(record, validate_crc=True) if isinstance(record, Chunk) else [record]
            except Exception as exc:
                return self._damaged(path, f"bad chunk: {type(exc).__name__}: {exc}")
            for item in inner:
                if isinstance(item, Channel):
                    channels[item.id] = item.topic
                elif isinstance(item, Message):
                    topic = channels.get(item.channel_id)
                    if topic is None:
                        return self._damaged(path, f"message on unknown channel {item.channel_id}")
                    if start <= item.log_time < end and self._wanted(topic, wanted):
                        yield LogMessage(topic, item.data, item.log_time, item.publish_time)


def read_log(paths, *, topics: list[str] | None = None, start_ns: int | None = None,
             end_ns: int | None = None) -> LogReader:
    return LogReader(paths, topics=topics, start_ns=start_ns, end_ns=end_ns)


# ----------------------------------------------------------------------------------- inspect
def _traj_fields(payload: bytes) -> tuple[str, int, int] | None:
    """(actor, seq, steps) of a traj payload, or None (:func:`protocol.peek`: inspect must
    describe what was recorded, even payloads the learner would reject for other reasons)."""
    header = protocol.peek(payload)
    if header is None or header.kind != "traj" or None in (header.actor, header.seq, header.steps):
        return None
    return header.actor, header.seq, header.steps


MAX_MISSING_LISTED = 1_000_000


def _missing(actor: str, seqs, last: int) -> list[int]:
    """Every seq in 0..last not seen, built from the gaps so that a corrupt, huge seq cannot
    make inspect allocate without bound (the list stops at ``MAX_MISSING_LISTED``)."""
    missing: list[int] = []
    previous = -1
    for seq in sorted(seqs):
        missing.extend(range(previous + 1, min(seq, previous + 1 + MAX_MISSING_LISTED - len(missing))))
        previous = seq
        if len(missing) >= MAX_MISSING_LISTED:
            log.warning("actor %s: more than %d missing seqs (last_seq %d); list cut",
                        actor, MAX_MISSING_LISTED, last)
            break
    return missing


def summarize(paths) -> dict:
    """The ``zforce inspect --json`` contract.

    Per actor: ``chunks`` counts distinct seqs, ``steps`` sums their env steps (a duplicate
    counts once), ``missing_seq`` is every seq in ``0..last_seq`` never seen, ``duplicate_seq``
    every seq seen more than once.
    """
    reader = read_log(paths)
    channels: collections.Counter = collections.Counter()
    kinds: collections.Counter = collections.Counter()
    seen: dict[str, dict[int, int]] = collections.defaultdict(dict)  # actor -> seq -> steps
    dups: dict[str, set] = collections.defaultdict(set)
    start_ns = end_ns = None
    undecodable = messages = 0
    for msg in reader:
        messages += 1
        channels[msg.key] += 1
        kind = kind_of(msg.key)
        kinds[kind] += 1
        start_ns = msg.log_time_ns if start_ns is None else min(start_ns, msg.log_time_ns)
        end_ns = msg.log_time_ns if end_ns is None else max(end_ns, msg.log_time_ns)
        if kind == "traj":
            fields = _traj_fields(msg.payload)
            if fields is None:
                undecodable += 1
                continue
            actor, seq, steps = fields
            if seq in seen[actor]:
                dups[actor].add(seq)
            else:
                seen[actor][seq] = steps
    actors = {}
    for actor in sorted(seen):
        seqs = seen[actor]
        last = max(seqs)
        actors[actor] = {"chunks": len(seqs), "first_seq": min(seqs), "last_seq": last,
                         "missing_seq": _missing(actor, seqs, last),
                         "duplicate_seq": sorted(dups[actor]), "steps": sum(seqs.values())}
    return {
        "files": [str(p) for p in reader.paths],
        "channels": dict(sorted(channels.items())),
        "kinds": dict(sorted(kinds.items())),
        "messages": messages,
        "start_ns": start_ns,
        "end_ns": end_ns,
        "duration_s": (end_ns - start_ns) / 1e9 if start_ns is not None else 0.0,
        "actors": actors,
        "undecodable": undecodable,
        "truncated": reader.truncated,
        "config": reader.config,
    }


def _ranges(values: list[int], limit: int = 12) -> str:
    """[1, 2, 3, 7] -> '1-3, 7' (at most ``limit`` ranges, then a count)."""
    spans: list[list[int]] = []
    for v in values:
        if spans and v == spans[-1][1] + 1:
            spans[-1][1] = v
        else:
            spans.append([v, v])
    text = [f"{a}" if a == b else f"{a}-{b}" for a, b in spans[:limit]]
    if len(spans) > limit:
        text.append(f"... ({len(spans) - limit} more ranges)")
    return ", ".join(text) or "-"


def format_summary(summary: dict) -> str:
    """A human-readable table for ``zforce inspect``."""
    lines = [f"files: {len(summary['files'])}"] + [f"  {f}" for f in summary["files"]]
    if summary["start_ns"] is not None:
        start = datetime.datetime.fromtimestamp(summary["start_ns"] / 1e9, datetime.timezone.utc)
        lines.append(f"time: {start.isoformat(timespec='milliseconds')} + {summary['duration_s']:.3f} s "
                     f"(log_time {summary['start_ns']} .. {summary['end_ns']} ns)")
    lines.append(f"messages: {summary['messages']}  "
                 + "  ".join(f"{k}={n}" for k, n in summary["kinds"].items()))
    lines.append(f"truncated: {'YES (a file lacks its footer or is cut)' if summary['truncated'] else 'no'}")
    if summary["undecodable"]:
        lines.append(f"undecodable traj payloads: {summary['undecodable']}")
    if summary["channels"]:
        width = max(len(k) for k in summary["channels"])
        lines += ["", f"{'channel':<{width}}  {'count':>8}"]
        lines += [f"{k:<{width}}  {n:>8}" for k, n in summary["channels"].items()]
    if summary["actors"]:
        width = max(5, *(len(a) for a in summary["actors"]))
        lines += ["", f"{'actor':<{width}}  {'chunks':>7}  {'seq':>13}  {'steps':>9}  missing / duplicate"]
        for actor, a in summary["actors"].items():
            seq = f"{a['first_seq']}-{a['last_seq']}"
            lines.append(f"{actor:<{width}}  {a['chunks']:>7}  {seq:>13}  "
                         f"{a['steps']:>9}  {_ranges(a['missing_seq'])} / {_ranges(a['duplicate_seq'])}")
    return "\n".join(lines)
