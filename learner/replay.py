"""The mbrl learner's replay buffer: trajectory chunks joined into runs, sampled as windows.

Chunks are joined per ``(actor, env_index, episode)`` in ``t0`` order into *runs*: stretches
of consecutive steps (chunk ``b`` continues chunk ``a`` when ``b.t0 == a.t0 + a.steps``). A
chunk that continues no run (a gap: a chunk lost or not arrived yet) starts a run of its own;
one arriving late joins the run it fits the front or back of (the two are not merged).

The buffer holds at most ``capacity_steps`` env steps: the chunks added first leave first (a
run loses its chunk at that end; a chunk taken from inside a run splits it).

:meth:`ReplayBuffer.sample` returns ``batch`` windows of ``seq_len`` steps: a share
``fresh_fraction`` touch at least one chunk not yet trained on (while there are any), the rest
cover the buffer's env steps uniformly (a run drawn with weight max(1, steps / seq_len), then a
start uniform over its start positions), so short exploration runs are replayed per step as
often as long MPC ones. A run shorter than ``seq_len`` gives one window, padded (the last
observation repeated, zero actions and rewards) and masked; the model reads the mask, so the
padding reaches no real step (common/model.py: ``backward_states``). Every chunk a window
touches counts as trained on from then on.
"""

from __future__ import annotations

import collections
import dataclasses

import numpy as np
import torch

from zforce.common.protocol import TrajectoryChunk


@dataclasses.dataclass
class Window:
    """A batch of windows; ``fresh`` marks the ones drawn to touch an untrained chunk."""

    obs: torch.Tensor       # (B, L+1, *obs_shape) float32
    actions: torch.Tensor   # (B, L, act_dim) float32
    rewards: torch.Tensor   # (B, L) float32
    mask: torch.Tensor      # (B, L) float32, 1 for real steps
    fresh: np.ndarray       # (B,) bool


class _Entry:
    """One chunk in the buffer and whether a batch has drawn on it yet."""

    __slots__ = ("chunk", "trained", "run")

    def __init__(self, chunk: TrajectoryChunk, trained: bool):
        self.chunk = chunk
        self.trained = trained
        self.run: _Run | None = None


class _Run:
    """Consecutive chunks of one episode; their arrays joined on demand (cached)."""

    def __init__(self, entries: list[_Entry]):
        self.entries = entries
        for entry in entries:
            entry.run = self
        self._joined = None

    @property
    def t0(self) -> int:
        return self.entries[0].chunk.t0

    @property
    def end(self) -> int:
        return self.entries[-1].chunk.t0 + self.entries[-1].chunk.steps

    @property
    def steps(self) -> int:
        return self.end - self.t0

    def changed(self) -> None:
        self._joined = None

    def joined(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(obs (N+1, ...), actions (N, ...), rewards (N,)) of the whole run."""
        if self._joined is None:
            chunks = [e.chunk for e in self.entries]
            self._joined = (np.concatenate([chunks[0].obs[:1]] + [c.obs[1:] for c in chunks]),
                            np.concatenate([c.actions for c in chunks]),
                            np.concatenate([c.rewards for c in chunks]))
        return self._joined

    def entries_between(self, start: int, stop: int) -> list[_Entry]:
        """The chunks holding steps [start, stop) of the run (offsets from its first step)."""
        out = []
        for entry in self.entries:
            a = entry.chunk.t0 - self.t0
            if a < stop and a + entry.chunk.steps > start:
                out.append(entry)
        return out


class ReplayBuffer:
    """Bounded by env steps; see the module docstring."""

    def __init__(self, capacity_steps: int):
        self.capacity_steps = capacity_steps
        self._order: collections.deque[_Entry] = collections.deque()  # oldest first
        self._runs: dict[tuple, list[_Run]] = {}
        self.steps = 0
        self.evicted_chunks = 0

    # ------------------------------------------------------------------ adding, evicting
    def __len__(self) -> int:
        return len(self._order)

    @property
    def chunks(self) -> list[TrajectoryChunk]:
        """Every chunk held, oldest first."""
        return [entry.chunk for entry in self._order]

    @property
    def fresh_steps(self) -> int:
        return sum(e.chunk.steps for e in self._order if not e.trained)

    def runs(self) -> list[list[TrajectoryChunk]]:
        """Every run as its chunks in t0 order (for tests and inspection)."""
        return [[e.chunk for e in run.entries] for runs in self._runs.values() for run in runs]

    def add(self, chunk: TrajectoryChunk, trained: bool = False) -> None:
        """Add one chunk (``trained``: count it as trained on already, e.g. rebuilt from a log
        for a checkpoint that had trained on it), then evict the oldest beyond the bound."""
        entry = _Entry(chunk, trained)
        runs = self._runs.setdefault((chunk.actor, chunk.env_index, chunk.episode), [])
        for run in runs:
            if run.end == chunk.t0:
                run.entries.append(entry)
                break
            if run.t0 == chunk.t0 + chunk.steps:
                run.entries.insert(0, entry)
                break
        else:
            run = _Run([])
            runs.append(run)
            run.entries.append(entry)
        entry.run = run
        run.changed()
        self._order.append(entry)
        self.steps += chunk.steps
        while self.steps > self.capacity_steps and len(self._order) > 1:
            self._evict(self._order.popleft())

    def _evict(self, entry: _Entry) -> None:
        run = entry.run
        key = (entry.chunk.actor, entry.chunk.env_index, entry.chunk.episode)
        runs = self._runs[key]
        index = run.entries.index(entry)
        runs.remove(run)
        # What is left of the run: the chunks before and after the evicted one, each a run.
        for part in (run.entries[:index], run.entries[index + 1:]):
            if part:
                runs.append(_Run(part))
        if not runs:
            del self._runs[key]
        self.steps -= entry.chunk.steps
        self.evicted_chunks += 1

    # ------------------------------------------------------------------ sampling
    def sample(self, batch: int, seq_len: int, rng: np.random.Generator, fresh_fraction: float = 0.0,
               weighting: str = "steps") -> Window:
        """``batch`` windows of ``seq_len`` steps (see the module docstring); the buffer must
        not be empty. ``weighting``: what the replayed windows are uniform over, "steps" or
        "windows" (``mbrl.replay_weighting``)."""
        if not self._order:
            raise ValueError("sample from an empty replay buffer")
        runs = [run for group in self._runs.values() for run in group]
        untrained = [e for e in self._order if not e.trained]
        n_fresh = min(batch, int(round(batch * fresh_fraction))) if untrained else 0
        picks: list[tuple[_Run, int]] = []
        for _ in range(n_fresh):
            entry = untrained[rng.integers(len(untrained))]
            picks.append((entry.run, self._start_touching(entry, seq_len, rng)))
        # Uniform over env steps: a window covers min(steps, L) of its run's steps, so a run
        # weighs max(1, steps / L) and each of its steps is drawn as often as any other run's.
        # (Uniform over windows, before 2026-12-23, weighed a run by its start positions, and
        # drew a step of a 19-step exploration run about L times less often than an MPC step.)
        if weighting == "steps":
            weights = np.array([max(1.0, run.steps / seq_len) for run in runs], np.float64)
        elif weighting == "windows":
            weights = np.array([max(1, run.steps - seq_len + 1) for run in runs], np.float64)
        else:
            raise ValueError(f"weighting {weighting!r}: expected 'steps' or 'windows'")
        for index in rng.choice(len(runs), size=batch - n_fresh, p=weights / weights.sum()):
            run = runs[index]
            picks.append((run, int(rng.integers(max(1, run.steps - seq_len + 1)))))
        window = self._gather(picks, seq_len)
        window.fresh[:n_fresh] = True
        return window

    @staticmethod
    def _start_touching(entry: _Entry, seq_len: int, rng: np.random.Generator) -> int:
        """A window start in ``entry``'s run such that the window holds a step of ``entry``."""
        run = entry.run
        first = entry.chunk.t0 - run.t0
        last_start = max(0, run.steps - seq_len)
        low = min(max(0, first - seq_len + 1), last_start)
        high = min(first + entry.chunk.steps - 1, last_start)
        return int(rng.integers(low, high + 1))

    def _gather(self, picks: list[tuple[_Run, int]], seq_len: int) -> Window:
        obs0 = picks[0][0].entries[0].chunk
        size = len(picks)
        obs = np.zeros((size, seq_len + 1, *obs0.obs.shape[1:]), np.float32)
        actions = np.zeros((size, seq_len, *obs0.actions.shape[1:]), np.float32)
        rewards = np.zeros((size, seq_len), np.float32)
        mask = np.zeros((size, seq_len), np.float32)
        for i, (run, start) in enumerate(picks):
            run_obs, run_actions, run_rewards = run.joined()
            n = min(seq_len, run.steps - start)
            obs[i, : n + 1] = run_obs[start: start + n + 1]
            obs[i, n + 1:] = run_obs[start + n]  # padding repeats the last observation
            actions[i, :n] = run_actions[start: start + n]
            rewards[i, :n] = run_rewards[start: start + n]
            mask[i, :n] = 1.0
            for entry in run.entries_between(start, start + n):
                entry.trained = True
        return Window(torch.from_numpy(obs), torch.from_numpy(actions), torch.from_numpy(rewards),
                      torch.from_numpy(mask), np.zeros(size, bool))
