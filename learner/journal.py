"""The ledger's durable half: an append-only journal per learner incarnation, and their merge.

A learner books every (actor, seq) that reaches it under one outcome (``learner/intake.py``).
Kept only in memory, a killed learner's outcomes would vanish with it, so each incarnation
appends them, in batches, to its own file::

    <run>/journal/learner-<start time ns>-<instance>.jsonl
    {"journal": 1, "instance": "0", "pid": 123, "started_ns": ..., "resumed_from": 4}
    {"outcomes": {"a0.0": {"consumed": [0, 1], "stale": [2]}}}
    ...

Lines are flushed to the OS as they are written (a killed process loses nothing written), and
the file is fsynced before every checkpoint (a lost machine loses nothing a checkpoint records
as booked, ``last_seq`` and ``booked_above``: the rest is re-read from the MCAP log by the next
learner). A line cut short by a kill is skipped when read back.

:func:`merge_journals` joins every incarnation's journal, oldest first; where two booked the
same (actor, seq) the later one wins: a chunk re-read from the log after a kill is booked
again, and the killed learner's outcome for it was lost with its updates.
"""

from __future__ import annotations

import json
import logging
import os
import re
import time
from pathlib import Path

from zforce.learner.intake import Ledger

log = logging.getLogger(__name__)

FOLDER = "journal"


class WriteFailed(Exception):
    """A file the learner must write could not be (full disk, read-only folder): the learner
    stops with exit code 3 and this one line, naming the file and the error."""

    def __init__(self, path: Path | str, error: OSError):
        self.path = str(path)
        self.error = error
        super().__init__(f"cannot write {self.path}: {error.strerror or error}")


def journal_paths(run_dir: Path) -> list[Path]:
    """Every incarnation's journal in the run folder, oldest first (names sort by start time)."""
    return sorted((Path(run_dir) / FOLDER).glob("learner-*.jsonl"))


class Journal:
    """This incarnation's journal: ``write`` appends a ledger's new outcomes, ``sync`` makes them durable."""

    def __init__(self, run_dir: Path, instance: str, resumed_from: int | None):
        folder = Path(run_dir) / FOLDER
        started = time.time_ns()
        safe = re.sub(r"[^A-Za-z0-9._-]", "_", instance)[:64]  # an id, not a path
        self.path = folder / f"learner-{started:019d}-{safe}.jsonl"
        try:
            folder.mkdir(parents=True, exist_ok=True)
            self._file = open(self.path, "x", encoding="utf-8")
        except OSError as exc:
            raise WriteFailed(self.path, exc) from None
        self._append({"journal": 1, "instance": instance, "pid": os.getpid(), "started_ns": started,
                      "resumed_from": resumed_from})

    def _append(self, record: dict) -> None:
        try:
            self._file.write(json.dumps(record, separators=(",", ":")) + "\n")
            self._file.flush()
        except OSError as exc:
            raise WriteFailed(self.path, exc) from None

    def write(self, ledger: Ledger) -> int:
        """Append the outcomes ``ledger`` booked since the last call (one line); how many."""
        fresh = ledger.take_fresh()
        if not fresh:
            return 0
        outcomes: dict[str, dict[str, list[int]]] = {}
        for actor, seq, outcome in fresh:
            outcomes.setdefault(actor, {}).setdefault(outcome, []).append(seq)
        self._append({"outcomes": outcomes})
        return len(fresh)

    def sync(self) -> None:
        try:
            self._file.flush()
            os.fsync(self._file.fileno())
        except OSError as exc:
            raise WriteFailed(self.path, exc) from None

    def close(self) -> None:
        try:
            self.sync()
        finally:
            self._file.close()


def read_journal(path: Path) -> tuple[dict, dict[str, dict[int, str]]]:
    """A journal's header and its outcomes, per actor: seq -> outcome. Lines that do not parse
    (the last one, cut by a kill) are skipped and counted in the header as ``damaged_lines``."""
    header: dict = {}
    outcomes: dict[str, dict[int, str]] = {}
    damaged = 0
    with open(path, encoding="utf-8", errors="replace") as f:
        for line in f:
            try:
                record = json.loads(line)
            except ValueError:
                damaged += 1
                continue
            if not isinstance(record, dict):
                damaged += 1
            elif "journal" in record:
                header = record
            elif isinstance(record.get("outcomes"), dict):
                for actor, booked in record["outcomes"].items():
                    for outcome, seqs in booked.items():
                        for seq in seqs:
                            outcomes.setdefault(actor, {})[int(seq)] = outcome
    return {**header, "damaged_lines": damaged}, outcomes


def merge_journals(paths: list[Path]) -> tuple[dict, list[dict]]:
    """The union of the journals at ``paths`` (oldest first) in the ledger's format (per actor,
    per outcome, sorted seqs), and per journal where its entries went: ``booked`` (lines read),
    ``kept`` (in the union), ``superseded`` (booked again by a later incarnation)."""
    union: dict[str, dict[int, tuple[str, int]]] = {}
    sources = []
    for index, path in enumerate(paths):
        header, outcomes = read_journal(path)
        booked = 0
        for actor, seqs in outcomes.items():
            for seq, outcome in seqs.items():
                union.setdefault(actor, {})[seq] = (outcome, index)
                booked += 1
        sources.append({"journal": path.name, "instance": header.get("instance"),
                        "resumed_from": header.get("resumed_from"), "booked": booked,
                        "damaged_lines": header["damaged_lines"]})
    actors: dict[str, dict[str, list[int]]] = {}
    for source in sources:
        source["kept"] = 0
    for actor, seqs in union.items():
        entry = actors.setdefault(actor, {o: [] for o in Ledger.OUTCOMES})
        for seq, (outcome, index) in sorted(seqs.items()):
            entry.setdefault(outcome, []).append(seq)
            sources[index]["kept"] += 1
    for source in sources:
        source["superseded"] = source["booked"] - source["kept"]
    return actors, sources
