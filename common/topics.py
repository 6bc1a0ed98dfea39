"""Every key expression of a run, in one place.

``zforce/<run>/<segment>/...``; the segment names the message kind (table in
``docs/architecture.md``). ``Topics("*")`` gives patterns that match any run (log filters).

    topics = Topics("r1")
    topics.traj("a0.1")        # zforce/r1/traj/a0.1
    topics.traj()              # zforce/r1/traj/**     (every actor)
    topics.weights("policy")   # zforce/r1/weights/policy
    topics.latest("policy")    # zforce/r1/weights/policy/latest (queryable)
    topics.stats("learner")    # zforce/r1/stats/learner/**
    topics.history("a0.1")     # zforce/r1/history/traj/a0.1 (queryable: chunks by seq)
    kind_of("zforce/r1/stats/actor/a0.1")  # "stats"
"""

from __future__ import annotations

import dataclasses

ROOT = "zforce"
ALL = "**"

# First segment after the run -> message kind (the ``kind`` field of its payloads).
KIND_BY_SEGMENT = {"traj": "traj", "episodes": "episode", "weights": "weights", "stats": "stats",
                   "alive": "alive", "starts": "starts"}


@dataclasses.dataclass(frozen=True)
class Topics:
    run: str

    def key(self, *parts: str) -> str:
        return "/".join((ROOT, self.run, *parts))

    def all(self) -> str:
        return self.key(ALL)

    def traj(self, actor: str = ALL) -> str:
        return self.key("traj", actor)

    def episodes(self, actor: str = ALL) -> str:
        return self.key("episodes", actor)

    def weights(self, name: str = ALL) -> str:
        return self.key("weights", name)

    def latest(self, name: str) -> str:
        return self.key("weights", name, "latest")

    def starts(self) -> str:
        """Start states for exploration actors (learner -> actors; protocol.Starts)."""
        return self.key("starts")

    def history(self, actor: str = ALL) -> str:
        """Queryable: an actor's recent chunks by seq (common/history.py)."""
        return self.key("history", "traj", actor)

    def stats(self, role: str = ALL, id: str | None = None) -> str:
        return self.key("stats", role) if role == ALL else self.key("stats", role, id or ALL)

    def alive(self, role: str = ALL, id: str | None = None) -> str:
        return self.key("alive", role) if role == ALL else self.key("alive", role, id or ALL)


ANY_RUN = Topics("*")


def kind_of(key: str) -> str:
    """``zforce/<run>/traj/a0.1`` -> ``traj``: the segment after the run names the kind."""
    parts = key.split("/")
    return KIND_BY_SEGMENT.get(parts[2], "unknown") if len(parts) > 2 and parts[0] == ROOT else "unknown"


def split(key: str) -> tuple[str, str, list[str]] | None:
    """``zforce/r1/traj/a0.1`` -> ("r1", "traj", ["a0.1"]); None for a key outside the scheme."""
    parts = key.split("/")
    if len(parts) < 3 or parts[0] != ROOT:
        return None
    return parts[1], parts[2], parts[3:]
