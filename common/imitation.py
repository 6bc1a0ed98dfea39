"""Imitation learning pieces shared by the learner (training) and actors (evaluation).

- :class:`Dataset`: expert episodes read back from an MCAP log (``zforce collect``), chunks
  re-joined by ``(actor, env_index, episode)`` in ``t0`` order; only finished episodes are kept.
- :class:`NormalisedModel`: a sequence model of ``common/model.py`` behind a fixed observation
  and action normalisation (the dataset's mean and std, stored as buffers so they travel with
  the weights), with the batched interface the evaluation actors and the planner run, in real
  units: ``start(obs)`` -> recurrent, ``act(recurrent)`` -> (action, z),
  ``observe(recurrent, obs, z)`` -> recurrent, ``imagine(recurrent, z | generator)`` -> Imagined.
"""

from __future__ import annotations

import dataclasses
import logging
from pathlib import Path

import numpy as np
import torch
from torch import nn

from zforce.common.model import Imagined, ModelConfig, ModelOutput, build_model
from zforce.common.protocol import ProtocolError, TrajectoryChunk, decode
from zforce.common.recording import read_log
from zforce.common.topics import ANY_RUN

log = logging.getLogger(__name__)


class DatasetError(ValueError):
    pass


@dataclasses.dataclass
class Episode:
    obs: np.ndarray       # (T+1, obs_dim) float32, (T+1, S, S, 3) uint8 frames or float32 grids
    actions: np.ndarray   # (T, act_dim) float32, or (T,) int64 indices of Discrete actions
    rewards: np.ndarray   # (T,)

    @property
    def episode_return(self) -> float:
        return float(self.rewards.sum())


def _actions(actions: np.ndarray) -> np.ndarray:
    """Discrete actions as int64 indices, Box actions as float32."""
    return actions.astype(np.int64 if actions.dtype.kind == "i" else np.float32)


class Dataset:
    """Finished expert episodes of one environment, from MCAP files."""

    def __init__(self, episodes: list[Episode], env_id: str):
        if not episodes:
            raise DatasetError("the dataset holds no finished episode")
        self.episodes = episodes
        self.env_id = env_id

    @classmethod
    def from_log(cls, paths, max_episodes: int = 0) -> "Dataset":
        streams: dict[tuple, list[TrajectoryChunk]] = {}
        env_ids = set()
        rejected = 0
        reader = read_log(paths, topics=[ANY_RUN.traj()])
        for message in reader:
            try:
                chunk = decode(message.payload)
            except ProtocolError:
                rejected += 1
                continue
            if isinstance(chunk, TrajectoryChunk):
                env_ids.add(chunk.env_id)
                streams.setdefault((chunk.actor, chunk.env_index, chunk.episode), []).append(chunk)
        if len(env_ids) > 1:
            raise DatasetError(f"the dataset mixes environments: {sorted(env_ids)}")
        shapes = {(c.obs.shape[1:], c.obs.dtype.name) for chunks in streams.values() for c in chunks}
        if len(shapes) > 1:
            raise DatasetError(f"the dataset mixes observation shapes: {sorted(map(str, shapes))}")
        kinds = {c.actions.dtype.kind == "i" for chunks in streams.values() for c in chunks}
        if len(kinds) > 1:
            raise DatasetError("the dataset mixes discrete (integer) and continuous actions")
        episodes, cut = [], 0
        for key in sorted(streams):
            chunks = sorted(streams[key], key=lambda c: c.t0)
            contiguous = chunks[0].t0 == 0 and all(b.t0 == a.t0 + a.steps for a, b in zip(chunks, chunks[1:]))
            finished = chunks[-1].terminated[-1] or chunks[-1].truncated[-1]
            if not (contiguous and finished):
                cut += 1
                continue
            obs = np.concatenate([chunks[0].obs[:1]] + [c.obs[1:] for c in chunks])
            episodes.append(Episode(
                obs=obs if obs.dtype == np.uint8 else obs.astype(np.float32),
                actions=_actions(np.concatenate([c.actions for c in chunks])),
                rewards=np.concatenate([c.rewards for c in chunks]).astype(np.float32)))
        if max_episodes:
            episodes = episodes[:max_episodes]
        log.info("dataset: %d finished episodes (%d cut or incomplete skipped, %d undecodable)%s",
                 len(episodes), cut, rejected, "; the log was cut short" if reader.truncated else "")
        if not env_ids:
            raise DatasetError(f"no trajectory chunks in {paths}")
        return cls(episodes, env_ids.pop())

    def split(self, test_fraction: float, seed: int) -> tuple["Dataset", "Dataset"]:
        order = np.random.default_rng(seed).permutation(len(self.episodes))
        n_test = max(1, int(round(len(order) * test_fraction))) if len(order) > 1 else 0
        test = [self.episodes[i] for i in order[:n_test]]
        train = [self.episodes[i] for i in order[n_test:]]
        return Dataset(train, self.env_id), (Dataset(test, self.env_id) if test else None)

    @property
    def pixels(self) -> bool:
        return self.episodes[0].obs.dtype == np.uint8

    @property
    def discrete(self) -> bool:
        return self.episodes[0].actions.dtype == np.int64

    def model_obs(self) -> dict:
        """The ModelConfig fields that describe these observations: uint8 (S, S, 3) frames, float
        (S, S, 3) grids (symbolic views), or state vectors."""
        shape = self.episodes[0].obs.shape[1:]
        square = len(shape) == 3 and shape[0] == shape[1] and shape[2] == 3
        if self.pixels:
            if not square:
                raise DatasetError(f"frames of shape {shape}: expected (size, size, 3)")
            return {"obs": "pixels", "image_size": shape[0], "obs_dim": 3 * shape[0] ** 2}
        if square:
            return {"obs": "grid", "image_size": shape[0], "obs_dim": 3 * shape[0] ** 2}
        if len(shape) != 1:
            raise DatasetError(f"state observations of shape {shape}: expected a vector or an (S, S, 3) grid")
        return {"obs": "state", "obs_dim": shape[0]}

    def statistics(self) -> dict[str, np.ndarray]:
        """Per-dimension mean and std of state observations and of Box actions; per channel for
        grids (a cell that never changes in the data must not blow up at test time); frames map
        [0, 255] to [-0.5, 0.5]; Discrete actions are not normalised (one-hot)."""
        if self.pixels:
            obs_stats = {"obs_mean": np.array([127.5], np.float32), "obs_std": np.array([255.0], np.float32)}
        elif self.model_obs()["obs"] == "grid":
            cells = np.concatenate([e.obs for e in self.episodes]).reshape(-1, 3)
            obs_stats = {"obs_mean": cells.mean(0), "obs_std": cells.std(0) + 1e-3}
        else:
            obs = np.concatenate([e.obs for e in self.episodes])
            obs_stats = {"obs_mean": obs.mean(0), "obs_std": obs.std(0) + 1e-3}
        if self.discrete:
            return obs_stats
        actions = np.concatenate([e.actions for e in self.episodes])
        return {**obs_stats, "act_mean": actions.mean(0), "act_std": actions.std(0) + 1e-3}

    def batch(self, size: int, rng: np.random.Generator, length: int | None = None):
        """``size`` episodes (all of one length: MuJoCo episodes are fixed-length; shorter
        ones are padded and masked). Returns obs (B, T+1, .), actions (B, T, .), mask (B, T)."""
        chosen = [self.episodes[i] for i in rng.integers(0, len(self.episodes), size)]
        return self.pad(chosen, length)

    @staticmethod
    def pad(episodes: list[Episode], length: int | None = None):
        """Stack episodes in order, padded (repeating the last observation) and masked to
        ``length`` steps (default: the longest)."""
        steps = length or max(e.actions.shape[0] for e in episodes)
        size = len(episodes)
        obs = np.zeros((size, steps + 1, *episodes[0].obs.shape[1:]), episodes[0].obs.dtype)
        actions = np.zeros((size, steps, *episodes[0].actions.shape[1:]), episodes[0].actions.dtype)
        mask = np.zeros((size, steps), np.float32)
        for i, episode in enumerate(episodes):
            n = min(steps, episode.actions.shape[0])
            obs[i, : n + 1] = episode.obs[: n + 1]
            obs[i, n + 1:] = episode.obs[n]  # padding repeats the last observation
            actions[i, :n] = episode.actions[:n]
            mask[i, :n] = 1.0
        return torch.from_numpy(obs), torch.from_numpy(actions), torch.from_numpy(mask)

    @property
    def steps(self) -> int:
        return sum(e.actions.shape[0] for e in self.episodes)


class NormalisedModel(nn.Module):
    """A sequence model of ``common/model.py`` on normalised observations and actions: the
    training set's mean and std are buffers, so they travel with the weights. Every method
    takes and returns real units; ``model`` is the inner model (normalised units)."""

    def __init__(self, config: ModelConfig):
        super().__init__()
        # "imitation": the weights' model kind on the wire and in checkpoints.
        self.model_config = {"kind": "imitation", "model": config.to_dict()}
        self.model = build_model(config)
        # Frames are normalised by one scalar (Dataset.statistics), states per dimension, grids
        # per channel; Box actions per dimension, Discrete ones not at all (one-hot).
        shapes = {"obs": {"pixels": (1,), "grid": (3,)}.get(config.obs, config.obs_shape)}
        if not config.act_n:
            shapes["act"] = (config.act_dim,)
        for name, shape in shapes.items():
            self.register_buffer(f"{name}_mean", torch.zeros(shape))
            self.register_buffer(f"{name}_std", torch.ones(shape))

    @classmethod
    def from_config(cls, config: dict) -> "NormalisedModel":
        if config.get("kind") != "imitation":
            raise ValueError(f"weights are for model kind {config.get('kind')!r}, not imitation")
        return cls(ModelConfig(**config["model"]))

    @property
    def config(self) -> ModelConfig:
        return self.model.config

    def set_statistics(self, stats: dict[str, np.ndarray]) -> None:
        for name, value in stats.items():
            getattr(self, name).copy_(torch.as_tensor(value))

    def backward_parameters(self):
        inner = getattr(self.model, "backward_parameters", None)
        return inner() if inner else []

    def normalise_obs(self, obs: torch.Tensor) -> torch.Tensor:
        return (obs - self.obs_mean) / self.obs_std

    def normalise_actions(self, actions: torch.Tensor) -> torch.Tensor:
        """Real actions -> the inner model's: standardised Box actions, one-hot Discrete ones."""
        if self.config.act_n:
            return torch.nn.functional.one_hot(actions.long(), self.config.act_n).float()
        return (actions - self.act_mean) / self.act_std

    def real_actions(self, actions: torch.Tensor) -> torch.Tensor:
        """The inner model's actions -> real ones: Box ones de-standardised, one-hot ones as indices."""
        if self.config.act_n:
            return actions.argmax(-1)
        return actions * self.act_std + self.act_mean

    def forward(self, obs, actions, state=None, generator=None, rewards=None, mask=None) -> ModelOutput:
        """The inner model's forward on normalised observations and actions; ``rewards`` (B, T)
        pass through un-normalised: the reward head learns and predicts the task's real units.
        ``mask`` (B, T): the real steps of padded rows (LatentModel.forward)."""
        return self.model(self.normalise_obs(obs), self.normalise_actions(actions), state=state, generator=generator,
                          rewards=rewards, mask=mask)

    @torch.no_grad()
    def start(self, obs: torch.Tensor):
        """The recurrent state (h, c) after the first observation of an episode."""
        return self.model.start(self.normalise_obs(obs))

    @torch.no_grad()
    def act(self, recurrent, generator=None, sample: bool = False):
        """The policy's action in real units: the decoder's mode, or with ``sample`` a draw."""
        action, z = self.model.act(recurrent, generator=generator, sample=sample)
        return self.real_actions(action), z

    @torch.no_grad()
    def observe(self, recurrent, obs: torch.Tensor, z):
        return self.model.observe(recurrent, self.normalise_obs(obs), z)

    @torch.no_grad()
    def imagine(self, recurrent, z=None, action: torch.Tensor | None = None, generator=None,
                last_obs: torch.Tensor | None = None, action_noise: torch.Tensor | None = None) -> Imagined:
        """The inner model's one-step ``imagine`` (common/model.py) in real units: ``action``,
        ``last_obs`` (o_{t-1}, which a model with ``obs_residual`` needs) and the returned action
        and observation are real units (frames: [0, 255] floats); the reward head's ``reward``
        is in real units already and passes through as it is. ``action_noise``: standard normals,
        unit-free (the inner model's draw of the action, then de-standardised)."""
        step = self.model.imagine(recurrent, z=z, action=None if action is None else self.normalise_actions(action),
                                  generator=generator,
                                  last_obs=None if last_obs is None else self.normalise_obs(last_obs),
                                  action_noise=action_noise)
        return dataclasses.replace(step, action=self.real_actions(step.action),
                                   obs=step.obs * self.obs_std + self.obs_mean)


def load_dataset_paths(spec: str) -> list[Path]:
    """A dataset argument: one .mcap file, a folder of them, or several joined by commas."""
    paths = [Path(p) for p in spec.split(",") if p]
    missing = [str(p) for p in paths if not p.exists()]
    if missing or not paths:
        raise DatasetError(f"dataset {spec!r}: {', '.join(missing) or 'no path'} does not exist")
    return paths

