"""The run log: round trip, filters, rotation, crash cuts, the flush timer, and inspect."""

from __future__ import annotations

import dataclasses
import json
import shutil
import time

import msgpack
import numpy as np
import pytest
from mcap.reader import make_reader

from zforce.common import protocol
from zforce.common.topics import kind_of
from zforce.common.recording import (SCHEMAS, LogReader, RunLog, format_summary, key_matches,
                              read_log, summarize)

RUN = "zforce/r1"
CONFIG = {"seed": 3, "env": {"id": "Hopper-v5"}, "learner": {"lr": 0.0003}}


def traj(actor: str, seq: int, steps: int = 4, *, obs_dim: int = 3) -> bytes:
    rng = np.random.default_rng(seq)
    return protocol.encode(protocol.TrajectoryChunk(
        actor=actor, seq=seq, env_index=0, episode=0, t0=seq * steps, policy_version=1,
        behaviour="random", env_id="Hopper-v5",
        obs=rng.standard_normal((steps + 1, obs_dim)).astype(np.float32),
        actions=rng.standard_normal((steps, 2)).astype(np.float32),
        rewards=rng.standard_normal(steps).astype(np.float32),
        terminated=np.zeros(steps, bool), truncated=np.zeros(steps, bool), time_ns=1 + seq))


def stats(i: int) -> bytes:
    return protocol.encode(protocol.Stats(role="learner", id="0", metrics={"loss": 1.0 / (i + 1)},
                                          time_ns=10 + i))


def episode(i: int) -> bytes:
    return protocol.encode(protocol.EpisodeSummary(
        actor="a0.1", env_index=0, episode=i, episode_return=1.5, length=10, behaviour="random",
        policy_version=1, env_id="Hopper-v5", time_ns=5 + i))


def sample_messages(n: int = 30) -> list[tuple[str, bytes, int, int]]:
    """(key, payload, log_time, publish_time) on several keys and kinds."""
    out = []
    for i in range(n):
        which = i % 4
        if which == 0:
            key, payload = f"{RUN}/traj/a0.1", traj("a0.1", i // 4)
        elif which == 1:
            key, payload = f"{RUN}/traj/a1.1", traj("a1.1", i // 4)
        elif which == 2:
            key, payload = f"{RUN}/stats/learner/0", stats(i)
        else:
            key, payload = f"{RUN}/episodes/a0.1", episode(i)
        out.append((key, payload, 1_000 + 10 * i, 500 + 10 * i))
    return out


def write_all(directory, messages, **kwargs) -> RunLog:
    runlog = RunLog(directory, config=CONFIG, **kwargs)
    for key, payload, t_log, t_pub in messages:
        runlog.write(key, payload, log_time_ns=t_log, publish_time_ns=t_pub)
    return runlog


def as_tuples(reader) -> list[tuple]:
    return [(m.key, m.payload, m.log_time_ns, m.publish_time_ns) for m in reader]


# ------------------------------------------------------------------------------- key helpers
def test_kind_of():
    assert kind_of("zforce/r/traj/a0.1") == "traj"
    assert kind_of("zforce/r/episodes/a0.1") == "episode"
    assert kind_of("zforce/r/weights/model") == "weights"
    assert kind_of("zforce/r/weights/model/latest") == "weights"
    assert kind_of("zforce/r/stats/learner/0") == "stats"
    assert kind_of("zforce/r/alive/actor/3") == "alive"
    assert kind_of("zforce/r/other/x") == "unknown"
    assert kind_of("zforce/r") == "unknown"
    assert kind_of("") == "unknown"


@pytest.mark.parametrize("pattern,key,expected", [
    ("zforce/r/traj/a0", "zforce/r/traj/a0", True),
    ("zforce/r/traj/a0", "zforce/r/traj/a1", False),
    ("zforce/r/traj/*", "zforce/r/traj/a0", True),
    ("zforce/r/traj/*", "zforce/r/traj", False),
    ("zforce/r/traj/*", "zforce/r/traj/a0/x", False),
    ("zforce/*/traj/*", "zforce/r/traj/a0", True),
    ("zforce/r/**", "zforce/r/traj/a0", True),
    ("zforce/r/**", "zforce/r", True),
    ("zforce/**/a0", "zforce/r/traj/a0", True),
    ("zforce/**/a0", "zforce/r/traj/a1", False),
    ("**", "anything/at/all", True),
    ("zforce/r/stats/**", "zforce/r/stats/learner/0", True),
    ("zforce/r/stats/**", "zforce/r/traj/a0", False),
    ("**/latest", "zforce/r/weights/model/latest", True),
    ("zforce/**/**/a0", "zforce/a0", True),
])
def test_key_matches(pattern, key, expected):
    assert key_matches(pattern, key) is expected


def test_schemas_cover_every_protocol_field():
    for kind, cls in protocol.KINDS.items():
        fields = {f.name for f in dataclasses.fields(cls)} | {"v", "kind"}
        assert set(SCHEMAS[kind]["properties"]) == fields, kind
        json.dumps(SCHEMAS[kind])
    assert set(SCHEMAS["alive"]["required"]) == {"key", "event"}
    assert "type" not in SCHEMAS["unknown"]


# ------------------------------------------------------------------------------- round trip
def test_round_trip(tmp_path):
    messages = sample_messages(40)
    runlog = write_all(tmp_path, messages)
    runlog.write(f"{RUN}/mystery/x", b"\x01\x02", log_time_ns=9_999, publish_time_ns=9_998)
    messages.append((f"{RUN}/mystery/x", b"\x01\x02", 9_999, 9_998))
    runlog.close()
    runlog.close()  # idempotent
    assert runlog.paths == [tmp_path / "log-000.mcap"]
    assert runlog.messages_written == len(messages)
    assert runlog.bytes_written == sum(len(m[1]) for m in messages)

    reader = read_log(tmp_path)
    assert as_tuples(reader) == messages
    assert reader.truncated is False and reader.errors == []
    assert reader.config == CONFIG
    assert read_log(runlog.paths[0]).config == CONFIG  # before any iteration

    # The seeking reader (clean file): channels per key, schema per kind, metadata.
    with open(runlog.paths[0], "rb") as f:
        mcap = make_reader(f)
        summary = mcap.get_summary()
        topics = {c.topic: c for c in summary.channels.values()}
        assert set(topics) == {m[0] for m in messages}
        for topic, channel in topics.items():
            assert channel.message_encoding == "msgpack"
            schema = summary.schemas[channel.schema_id]
            assert schema.encoding == "jsonschema"
            assert json.loads(schema.data) == SCHEMAS[kind_of(topic)]
        assert len(summary.schemas) == 4  # traj, stats, episode, unknown: one per kind
        assert summary.statistics.message_count == len(messages)
        assert all(c.compression == "zstd" for c in summary.chunk_indexes)
        meta = {m.name: m.metadata for m in mcap.iter_metadata()}
        assert json.loads(meta["zforce.config"]["json"]) == CONFIG
        seeking = [(c.topic, m.data, m.log_time, m.publish_time)
                   for _, c, m in mcap.iter_messages(log_time_order=False)]
    assert seeking == messages
    with pytest.raises(RuntimeError):
        runlog.write(f"{RUN}/traj/a0.1", b"", log_time_ns=1, publish_time_ns=1)


def test_payloads_decode_after_round_trip(tmp_path):
    write_all(tmp_path, sample_messages(8)).close()
    for msg in read_log(tmp_path):
        decoded = protocol.decode(msg.payload)
        assert decoded.kind == kind_of(msg.key)


def test_topic_and_time_filters(tmp_path):
    messages = sample_messages(40)
    write_all(tmp_path, messages, chunk_size=512).close()  # several chunks: chunk skipping runs
    got = as_tuples(read_log(tmp_path, topics=[f"{RUN}/traj/*"]))
    assert got == [m for m in messages if "/traj/" in m[0]]
    got = as_tuples(read_log(tmp_path, topics=["zforce/*/stats/**", f"{RUN}/episodes/a0.1"]))
    assert got == [m for m in messages if "/stats/" in m[0] or "/episodes/" in m[0]]
    assert as_tuples(read_log(tmp_path, topics=[])) == []
    got = as_tuples(read_log(tmp_path, start_ns=1_100, end_ns=1_250))
    assert got == [m for m in messages if 1_100 <= m[2] < 1_250] and got
    got = as_tuples(read_log(tmp_path, topics=["**/a1.1"], start_ns=1_200))
    assert got == [m for m in messages if m[0].endswith("a1.1") and m[2] >= 1_200] and got


def test_rotation(tmp_path):
    messages = sample_messages(60)
    runlog = write_all(tmp_path, messages, chunk_size=1024, max_file_bytes=4096)
    runlog.close()
    assert len(runlog.paths) >= 3
    assert [p.name for p in runlog.paths] == [f"log-{i:03d}.mcap" for i in range(len(runlog.paths))]
    assert sorted(tmp_path.glob("*.mcap")) == runlog.paths  # no empty trailing file
    reader = read_log(tmp_path)
    assert as_tuples(reader) == messages
    assert not reader.truncated
    assert as_tuples(read_log(list(reversed(runlog.paths)))) != messages  # lists keep their order
    for path in runlog.paths:  # every file is complete on its own, config included
        assert read_log(path).config == CONFIG
        assert not read_log(path).truncated


def test_a_time_range_skips_closed_files_outside_it_unopened(tmp_path, monkeypatch):
    """Rotated files: a read from a time opens only the closed files its range reaches (their
    statistics say where they end), and every file that is open or cut; the result is the same."""
    messages = sample_messages(60)
    runlog = write_all(tmp_path / "w", messages, chunk_size=1024, max_file_bytes=4096)
    runlog.close()
    paths = runlog.paths
    assert len(paths) >= 3
    start = messages[-5][2]  # in the last file
    open_copy = tmp_path / "w" / "log-999.mcap"  # a file being written (no footer), early times
    shutil.copy(paths[0], open_copy)
    with open(open_copy, "r+b") as f:
        f.truncate(open_copy.stat().st_size - 50)
    opened: list[str] = []
    read_file = LogReader._file_messages
    monkeypatch.setattr(LogReader, "_file_messages",
                        lambda self, path, wanted: (opened.append(path.name), read_file(self, path, wanted))[1])
    got = as_tuples(read_log([*paths, open_copy], start_ns=start))
    assert got == [m for m in messages if m[2] >= start]
    assert opened == [paths[-1].name, open_copy.name]  # the earlier closed files: not opened
    opened.clear()
    assert as_tuples(read_log(paths, end_ns=messages[3][2])) == messages[:3]
    assert opened == [paths[0].name]
    opened.clear()
    assert as_tuples(read_log(paths)) == messages and len(opened) == len(paths)  # no range: all


def test_restart_continues_numbering_and_sorts_numerically(tmp_path):
    first = write_all(tmp_path, sample_messages(4))
    first.close()
    second = write_all(tmp_path, sample_messages(4))
    second.close()
    assert second.paths == [tmp_path / "log-001.mcap"]
    # -1000 sorts after -999 (plain name order would not)
    (tmp_path / "log-001.mcap").rename(tmp_path / "log-1000.mcap")
    (tmp_path / "log-000.mcap").rename(tmp_path / "log-999.mcap")
    reader = read_log(tmp_path)
    assert [p.name for p in reader.paths] == ["log-999.mcap", "log-1000.mcap"]


def test_a_restarted_recorder_knows_the_chunks_already_recorded(tmp_path):
    """recorder.recorded_chunks: (actor, seq) of every file of the folder, a cut one up to the cut."""
    from zforce.deploy.recorder import recorded_chunks

    assert recorded_chunks(tmp_path / "nothing-yet") == set()
    write_all(tmp_path, sample_messages(8)).close()  # a0.1 and a1.1, seqs 0 and 1
    second = write_all(tmp_path, [(f"{RUN}/traj/a0.1", traj("a0.1", 2), 2_000, 2_000)])
    second.flush()  # left open, as by a kill -9: no footer
    (tmp_path / "log-002.mcap").write_bytes(b"")  # an empty file (killed at once)
    assert recorded_chunks(tmp_path) == {("a0.1", 0), ("a0.1", 1), ("a1.1", 0), ("a1.1", 1), ("a0.1", 2)}
    second.close()


def test_close_after_a_failed_write_lets_go_of_the_file(tmp_path, monkeypatch):
    """A full disk fails the footer: close() still closes the file, raises once, and what was
    flushed before reads back (marked truncated)."""
    messages = sample_messages(8)
    runlog = write_all(tmp_path, messages)
    runlog.flush()
    file = runlog._file

    def no_space():
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(runlog._writer, "finish", no_space)
    with pytest.raises(OSError):
        runlog.close()
    assert file.closed
    runlog.close()  # nothing left to do
    reader = read_log(tmp_path)
    assert as_tuples(reader) == messages and reader.truncated


# ------------------------------------------------------------------------------- crashes
def test_cut_at_every_offset(tmp_path):
    """A file cut anywhere reads as a byte-identical prefix, reports truncation, never raises."""
    messages = sample_messages(12)
    runlog = RunLog(tmp_path / "w", config=CONFIG)
    for key, payload, t_log, t_pub in messages:
        runlog.write(key, payload, log_time_ns=t_log, publish_time_ns=t_pub)
        runlog.flush()  # one chunk per message: many record boundaries to cut across
    runlog.close()
    data = runlog.paths[0].read_bytes()
    cut = tmp_path / "cut.mcap"
    previous = 0
    offsets = sorted(set(range(0, len(data), 13)) | {1, 8, 9, 17, len(data) - 1, len(data) - 8})
    for offset in offsets:
        cut.write_bytes(data[:offset])
        reader = read_log(cut)
        got = as_tuples(reader)
        assert got == messages[:len(got)], offset
        assert len(got) >= previous, offset  # more bytes never yield fewer messages
        previous = len(got)
        assert reader.truncated and reader.errors, offset
        assert summarize(cut)["truncated"] is True
    assert previous == len(messages)  # a cut inside the summary loses nothing
    cut.write_bytes(data)
    assert not read_log(cut).truncated


def test_crash_while_open(tmp_path):
    """kill -9 after flush(): a copy of the open file holds everything flushed."""
    messages = sample_messages(20)
    runlog = write_all(tmp_path / "w", messages[:15], flush_interval_s=3600)
    runlog.flush()
    for key, payload, t_log, t_pub in messages[15:]:  # in the open chunk: lost in the crash
        runlog.write(key, payload, log_time_ns=t_log, publish_time_ns=t_pub)
    copy = tmp_path / "crashed.mcap"
    shutil.copy(runlog.paths[0], copy)
    reader = read_log(copy)
    assert as_tuples(reader) == messages[:15]
    assert reader.truncated and reader.config == CONFIG
    summary = summarize(copy)
    assert summary["truncated"] and summary["messages"] == 15 and summary["config"] == CONFIG
    with pytest.raises(Exception):  # why read_log uses the stream reader
        with open(copy, "rb") as f:
            list(make_reader(f).iter_messages())
    runlog.close()


def test_flush_timer(tmp_path):
    messages = sample_messages(10)
    runlog = write_all(tmp_path / "w", messages[:5], flush_interval_s=0.05)
    time.sleep(0.06)
    for key, payload, t_log, t_pub in messages[5:]:
        runlog.write(key, payload, log_time_ns=t_log, publish_time_ns=t_pub)
    copy = tmp_path / "copy.mcap"
    shutil.copy(runlog.paths[0], copy)
    got = as_tuples(read_log(copy))
    assert len(got) >= 6 and got == messages[:len(got)]  # flushed on the first write past 50 ms
    runlog.close()


@pytest.mark.parametrize("content", [b"", b"garbage" * 100, b"\x89MCAP0\r\n" + b"\xff" * 64,
                                     b"\x89MCAP0\r\n"])
def test_garbage_files(tmp_path, content):
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(content)
    reader = read_log(bad)
    assert list(reader) == []
    assert reader.truncated and len(reader.errors) == 1
    assert reader.config is None
    summary = summarize(bad)
    assert summary["truncated"] and summary["messages"] == 0 and summary["start_ns"] is None
    format_summary(summary)


def test_damaged_file_among_good_ones(tmp_path):
    messages = sample_messages(8)
    write_all(tmp_path, messages).close()
    (tmp_path / "log-001.mcap").write_bytes(b"\x00" * 10)
    reader = read_log(tmp_path)
    assert as_tuples(reader) == messages
    assert reader.truncated and len(reader.errors) == 1 and "log-001" in reader.errors[0]


def test_missing_file_reported(tmp_path):
    reader = read_log(tmp_path / "nope.mcap")
    assert list(reader) == [] and reader.truncated and reader.errors


# ------------------------------------------------------------------------------- inspect
def test_summarize_gaps_duplicates_undecodable(tmp_path):
    runlog = RunLog(tmp_path, config=CONFIG)
    t = iter(range(1_000, 10**6, 1_000))
    for seq in (0, 1, 3, 3, 6):
        runlog.write(f"{RUN}/traj/a0.1", traj("a0.1", seq, steps=5), log_time_ns=next(t), publish_time_ns=1)
    for seq in (2, 0, 1):
        runlog.write(f"{RUN}/traj/a1.1", traj("a1.1", seq, steps=2), log_time_ns=next(t), publish_time_ns=1)
    bad = [b"\xc1not msgpack", msgpack.packb({"v": 1, "kind": "traj"}),
           msgpack.packb({"actor": "x", "seq": -1, "rewards": {"shape": [3]}}), msgpack.packb([1, 2])]
    for payload in bad:
        runlog.write(f"{RUN}/traj/evil", payload, log_time_ns=next(t), publish_time_ns=1)
    runlog.write(f"{RUN}/stats/learner/0", stats(0), log_time_ns=next(t), publish_time_ns=1)
    runlog.close()

    summary = summarize(tmp_path)
    assert set(summary) == {"files", "channels", "kinds", "messages", "start_ns", "end_ns",
                            "duration_s", "actors", "undecodable", "truncated", "config"}
    assert summary["files"] == [str(tmp_path / "log-000.mcap")]
    assert summary["channels"] == {f"{RUN}/stats/learner/0": 1, f"{RUN}/traj/a0.1": 5,
                                   f"{RUN}/traj/a1.1": 3, f"{RUN}/traj/evil": 4}
    assert summary["kinds"] == {"stats": 1, "traj": 12}
    assert summary["messages"] == 13
    assert summary["start_ns"] == 1_000 and summary["end_ns"] == 13_000
    assert summary["duration_s"] == pytest.approx(12e-6)
    assert summary["undecodable"] == 4
    assert summary["actors"]["a0.1"] == {"chunks": 4, "first_seq": 0, "last_seq": 6,
                                         "missing_seq": [2, 4, 5], "duplicate_seq": [3], "steps": 20}
    assert summary["actors"]["a1.1"] == {"chunks": 3, "first_seq": 0, "last_seq": 2,
                                         "missing_seq": [], "duplicate_seq": [], "steps": 6}
    assert summary["truncated"] is False and summary["config"] == CONFIG
    json.dumps(summary)  # the --json output

    text = format_summary(summary)
    for needle in ("a0.1", "2, 4-5", f"{RUN}/traj/evil", "truncated: no", "undecodable traj payloads: 4"):
        assert needle in text, needle


def test_summarize_empty_log(tmp_path):
    RunLog(tmp_path).close()
    summary = summarize(tmp_path)
    assert summary["messages"] == 0 and summary["actors"] == {} and summary["config"] is None
    assert summary["duration_s"] == 0.0 and not summary["truncated"]
    assert "messages: 0" in format_summary(summary)


def test_summarize_huge_seq_is_bounded(tmp_path, monkeypatch):
    import zforce.common.recording as recording
    monkeypatch.setattr(recording, "MAX_MISSING_LISTED", 1000)
    with RunLog(tmp_path) as runlog:
        for seq in (0, 2, 1 << 40):
            runlog.write(f"{RUN}/traj/a0.1", traj("a0.1", seq), log_time_ns=1 + seq % 7, publish_time_ns=1)
    actor = summarize(tmp_path)["actors"]["a0.1"]
    assert actor["last_seq"] == 1 << 40 and actor["missing_seq"][:3] == [1, 3, 4]
    assert len(actor["missing_seq"]) == 1000


def test_corrupt_chunk_reads_prefix(tmp_path):
    """A flipped byte inside a chunk (not a cut) stops that file at the chunk before it."""
    messages = sample_messages(6)
    runlog = RunLog(tmp_path / "w")
    for key, payload, t_log, t_pub in messages:
        runlog.write(key, payload, log_time_ns=t_log, publish_time_ns=t_pub)
        runlog.flush()
    runlog.close()
    data = bytearray(runlog.paths[0].read_bytes())
    with open(runlog.paths[0], "rb") as f:
        chunk = make_reader(f).get_summary().chunk_indexes[3]
    data[chunk.chunk_start_offset + chunk.chunk_length - 20] ^= 0xFF
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(data))
    reader = read_log(bad)
    assert as_tuples(reader) == messages[:3]
    assert reader.truncated and "chunk" in reader.errors[0]
