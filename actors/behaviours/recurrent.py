"""Per-environment recurrent state for behaviours that run a sequence model (imitation, MPC).

An actor's N environments each have their own recurrent state (h, c), a row of one (N, H)
batch. Where an episode ends, that row restarts from the new episode's first observation.
New weights are held until every environment is at the start of an episode (MuJoCo episodes
have a fixed length, so an actor's envs stay in step), so that each episode is played by one
model version and its return is that version's; loading them drops every row, and the next
step starts all of them from their (first) observations with the new model.
"""

from __future__ import annotations

from typing import Any, Callable

import numpy as np
import torch

Recurrent = tuple[torch.Tensor, torch.Tensor]   # (h, c), each (N, H)
Start = Callable[[torch.Tensor], Recurrent]     # first observations (n, ...) -> their (h, c)


class EpisodeRecurrence:
    """The recurrent state of N envs, reset per episode, and weights held for episode starts."""

    def __init__(self):
        self.recurrent: Recurrent | None = None   # None: start every row at the next step
        self.at_start: np.ndarray | None = None   # (N,) bool: env i is at an episode's first step; None: all
        self._held: Any = None

    def current(self, start: Start, obs: torch.Tensor) -> Recurrent:
        """The state to act from: started from ``obs`` (N, ...) if there is none."""
        if self.recurrent is None:
            self.recurrent = start(obs)
        return self.recurrent

    def advance(self, advanced: Recurrent, next_obs: torch.Tensor, done: np.ndarray, start: Start) -> None:
        """Take the state after the step, ``advanced``; rows where ``done`` restart from the
        new episode's first observation in ``next_obs``."""
        if done.any():
            index = torch.as_tensor(np.flatnonzero(done), device=next_obs.device)
            h0, c0 = start(next_obs[index])
            h, c = advanced[0].clone(), advanced[1].clone()
            h[index], c[index] = h0, c0
            advanced = (h, c)
        self.recurrent = advanced
        self.at_start = done.copy()

    @property
    def all_at_start(self) -> bool:
        return self.at_start is None or bool(self.at_start.all())

    def hold(self, item: Any) -> None:
        """Keep ``item`` (checked weights) for :meth:`release`; a newer one replaces it."""
        self._held = item

    @property
    def holding(self) -> bool:
        return self._held is not None

    def release(self) -> Any:
        """The held item if every env is at an episode start (the rows are then dropped, to
        restart under the new weights), else None."""
        if self._held is None or not self.all_at_start:
            return None
        item, self._held, self.recurrent = self._held, None, None
        return item
