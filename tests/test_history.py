"""An actor's chunk history by seq (common/history.py): bounds, ranges, malformed queries."""

from __future__ import annotations

import time

from zforce.common.history import MAX_RANGE, ChunkHistory, parse_range, ranges


def test_replies_hold_the_asked_seqs_with_their_original_stamps():
    history = ChunkHistory(max_age_s=60, max_bytes=1 << 20)
    for seq in range(10):
        history.add(seq, f"chunk{seq}".encode(), seq.to_bytes(8, "little"))
    got = list(history.replies("from=3;to=5"))
    assert got == [(b"chunk3", (3).to_bytes(8, "little")), (b"chunk4", (4).to_bytes(8, "little")),
                   (b"chunk5", (5).to_bytes(8, "little"))]
    assert [p for p, _ in history.replies("from=8&to=20")] == [b"chunk8", b"chunk9"]


def test_history_is_bounded_by_bytes_and_by_age():
    history = ChunkHistory(max_age_s=60, max_bytes=100)
    for seq in range(10):
        history.add(seq, b"x" * 30, b"\0" * 8)
    assert len(history) == 3  # 3 x 30 bytes fit in 100
    assert [p for p, _ in history.replies("from=0;to=9")] == [b"x" * 30] * 3
    aged = ChunkHistory(max_age_s=0.05, max_bytes=1 << 20)
    aged.add(0, b"old", b"\0" * 8)
    time.sleep(0.1)
    aged.add(1, b"new", b"\0" * 8)
    assert [p for p, _ in aged.replies("from=0;to=1")] == [b"new"]


def test_malformed_or_unbounded_queries_get_nothing():
    history = ChunkHistory(max_age_s=60, max_bytes=1 << 20)
    history.add(0, b"c", b"\0" * 8)
    for parameters in ("", "from=0", "to=3", "from=a;to=3", "from=3;to=1", "from=-1;to=2",
                       f"from=0;to={MAX_RANGE}", "from=0;to=99999999999999999999"):
        assert list(history.replies(parameters)) == [], parameters
    assert parse_range(f"from=0;to={MAX_RANGE - 1}") == (0, MAX_RANGE - 1)


def test_ranges_join_runs_and_split_long_ones():
    assert ranges([5, 1, 2, 3, 9, 10]) == [(1, 3), (5, 5), (9, 10)]
    assert ranges(list(range(10)), limit=4) == [(0, 3), (4, 7), (8, 9)]
    assert ranges([]) == []
