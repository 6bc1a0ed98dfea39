"""Per-environment model versions and recurrent state, for behaviours that run a sequence model
(the imitation policy).

An actor's N environments each have their own recurrent state (h, c), a row of one (N, H)
batch, and each plays its episode to the end with the model version it started the episode
under, so that every episode is one version's and its return is that version's. New weights
are loaded at once as the newest version; an env takes the newest at its next episode start.
Episodes of different lengths (BabyAI's last from a few steps to 1,800) therefore never wait
for each other: while some envs finish an episode under version v, the others already play
v + 1. A version no env plays any more, and that is not the newest, is dropped, so at most
N + 1 models are held.

Acting and observing run one batched call per version in play (usually one, two around an
update); the rows of the (N, H) state are the same whichever version owns them, because
weights of another model config are refused before they are loaded (actors/adoption.py).
"""

from __future__ import annotations

import numpy as np
import torch


class EpisodeVersions:
    """N envs' recurrent states, each row owned by the model version its episode started under.

    ``model`` objects have ``start(obs) -> (h, c)``, ``act((h, c), generator, sample) ->
    (action, z)`` and ``observe((h, c), obs, z) -> (h, c)`` (common/imitation.NormalisedModel)."""

    def __init__(self, model, version: int):
        self.models = {version: model}      # version -> model, the ones in play and the newest
        self.newest = version
        self.owner: np.ndarray | None = None     # (N,) the version each env plays; None before the first act
        self.pending: np.ndarray | None = None   # (N,) bool: env is at an episode start (state not yet built)
        self.recurrent: tuple[torch.Tensor, torch.Tensor] | None = None
        self.z: torch.Tensor | None = None       # the latents of the last act, per row

    @property
    def model(self):
        return self.models[self.newest]

    def add(self, version: int, model) -> None:
        """Make ``model`` the newest version: envs start their next episodes with it."""
        self.models[version] = model
        self.newest = version
        self._prune()

    def _prune(self) -> None:
        playing = set() if self.owner is None else set(self.owner.tolist())
        for version in [v for v in self.models if v != self.newest and v not in playing]:
            del self.models[version]

    def versions(self, n: int) -> np.ndarray:
        """(n,) the version that chose each env's last action (the newest before any act)."""
        return np.full(n, self.newest, np.int64) if self.owner is None else self.owner.copy()

    def _groups(self):
        for version in np.unique(self.owner):
            rows = np.flatnonzero(self.owner == version)
            yield self.models[int(version)], rows

    def act(self, obs: torch.Tensor, generator=None, sample: bool = False) -> torch.Tensor:
        """Actions for the N envs' observations ``obs`` (N, ...); envs at an episode start first
        take the newest version and start their state from ``obs``."""
        n = obs.shape[0]
        if self.owner is None:
            self.owner, self.pending = np.full(n, self.newest, np.int64), np.ones(n, bool)
        if self.pending.any():
            rows = np.flatnonzero(self.pending)
            self.owner[rows] = self.newest
            index = torch.as_tensor(rows, device=obs.device)
            h0, c0 = self.model.start(obs[index])
            if self.recurrent is None:
                self.recurrent = (h0.new_zeros((n, *h0.shape[1:])), c0.new_zeros((n, *c0.shape[1:])))
            h, c = self.recurrent[0].clone(), self.recurrent[1].clone()
            h[index], c[index] = h0, c0
            self.recurrent = (h, c)
            self.pending[:] = False
            self._prune()
        actions, latents = [], []
        for model, rows in self._groups():
            index = torch.as_tensor(rows, device=obs.device)
            action, z = model.act((self.recurrent[0][index], self.recurrent[1][index]), generator=generator,
                                  sample=sample)
            actions.append((index, action))
            latents.append((index, z))
        self.z = None if latents[0][1] is None else _scatter(latents, n)   # the baselines have no latent
        return _scatter(actions, n)

    def observe(self, next_obs: torch.Tensor, done: np.ndarray) -> None:
        """After the env step: each row's h_t from the real o_t under its own version; rows
        where ``done`` wait for their new episode's first act."""
        n = next_obs.shape[0]
        hs, cs = [], []
        for model, rows in self._groups():
            index = torch.as_tensor(rows, device=next_obs.device)
            z = None if self.z is None else self.z[index]
            h, c = model.observe((self.recurrent[0][index], self.recurrent[1][index]), next_obs[index], z)
            hs.append((index, h))
            cs.append((index, c))
        self.recurrent = (_scatter(hs, n), _scatter(cs, n))
        self.pending = np.asarray(done, bool).copy()


def _scatter(parts: list[tuple[torch.Tensor, torch.Tensor]], n: int) -> torch.Tensor:
    """Rows (index, values) of several groups into one (n, ...) tensor."""
    if len(parts) == 1 and parts[0][0].numel() == n:
        return parts[0][1]
    first = parts[0][1]
    out = first.new_empty((n, *first.shape[1:]))
    for index, values in parts:
        out[index] = values
    return out
