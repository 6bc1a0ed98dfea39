"""Imitation learning as a learner method (paper, section 3.1 and appendix).

The shell (``learner/shell.py``) runs it; what :class:`ImitationMethod` does there::

    load the dataset (MCAP from `zforce collect`), hold out test episodes, fix normalisation
    model weights v0 served on weights/model/latest; wait for the recorder and an evaluation actor
    for iteration in budget (one per step):
        a batch of whole episodes -> consecutive chunks, forward state carried (learner/elbo.py)
        every publish_every iterations: v += 1, publish weights (evaluation actors play them)
        every test_every iterations: negative ELBO per step on the held-out episodes
        stats every stats_interval_s: losses, KL weight, iteration, version
    then count the evaluation episodes of the final weights (episodes/**, checked: kind, sender,
    attachment) and say learner/done = true in the stats; the launcher stops the run

``learner.method`` picks the model: ``latent`` (the z-forcing model), ``recurrent-policy``,
``recurrent-decoder`` (the paper's baselines, same sizes and data).

A checkpoint (every test_every iterations and at the end) holds the model, the Adam state, the
iteration, the version and the state of both random streams (numpy's for the batches, the torch
generator for z and the test pass), so ``--resume`` continues the run where its checkpoint left
it: the same batches and samples an uninterrupted run would have drawn from there. Its first
weights go out as a version above every one published before (``published-model.json``).
"""

from __future__ import annotations

import collections
import hashlib
import json
import logging
import time
from pathlib import Path

import numpy as np
import torch

from zforce.common.bus import Bus, Received
from zforce.common.config import RunConfig, to_dict
from zforce.common.envs import env_spec
from zforce.common.imitation import Dataset, DatasetError, NormalisedModel, load_dataset_paths
from zforce.common.model import ModelConfig
from zforce.common.process import StopFlag
from zforce.common.protocol import ProtocolError, Weights
from zforce.common.weights import (CheckpointError, load_checkpoint, load_optimizer, optimizer_tensors,
                                   save_checkpoint, to_message)
from zforce.common.config import ElboConfig
from zforce.learner.elbo import objective, train_on_sequences
from zforce.learner.evaluation import open_loop_errors
from zforce.common.protocol import check_episode
from zforce.learner.shell import Method

log = logging.getLogger(__name__)


@torch.no_grad()
def test_metrics(model: NormalisedModel, dataset: Dataset | None, config: ElboConfig, iteration: int,
                 generator: torch.Generator, batch: int = 64) -> dict[str, float]:
    """Per-step test losses on held-out episodes (one posterior sample, full KL weight)."""
    if dataset is None:
        return {}
    model.eval()
    totals: dict[str, float] = {}
    count = 0
    device = model.obs_mean.device
    for start in range(0, len(dataset.episodes), batch):
        obs, actions, mask = (t.to(device) for t in Dataset.pad(dataset.episodes[start: start + batch]))
        state = None
        for s in range(0, actions.shape[1], config.chunk_length):
            e = min(s + config.chunk_length, actions.shape[1])
            out = model(obs[:, s: e + 1], actions[:, s:e], state=state, generator=generator, mask=mask[:, s:e])
            _, _, metrics = objective(out, config, 10**9, mask[:, s:e])
            weight = float(mask[:, s:e].sum())
            for key in ("loss/neg_elbo_per_step", "loss/obs_nll", "loss/act_nll", "loss/kl", "loss/aux_nll"):
                totals[key] = totals.get(key, 0.0) + metrics[key] * weight
            count += weight
            state = out.state
    model.train()
    return {key.replace("loss/", "test/"): value / max(count, 1) for key, value in totals.items()}


def split_digest(train: Dataset, test: Dataset | None) -> str:
    """Names which episodes went to training and which to test, in order (their actions)."""
    digest = hashlib.sha256()
    for part in (train, test):
        for episode in part.episodes if part is not None else []:
            digest.update(episode.actions.tobytes())
        digest.update(b"/")
    return digest.hexdigest()


def training_state(iteration: int, model: NormalisedModel, optimizer: torch.optim.Optimizer,
                   rng: np.random.Generator, generator: torch.Generator, metadata: dict) -> tuple[dict, dict]:
    """The tensors and JSON of a checkpoint ``restore_training`` continues from."""
    tensors, groups = optimizer_tensors(optimizer)
    return ({"model": model.state_dict(), "optimizer": tensors, "rng": {"torch": generator.get_state()}},
            {**metadata, "model_config": model.model_config, "iteration": iteration,
             "optimizer_groups": groups, "numpy_rng": rng.bit_generator.state})


def save_training(directory: Path, version: int, iteration: int, model: NormalisedModel,
                  optimizer: torch.optim.Optimizer, rng: np.random.Generator, generator: torch.Generator,
                  metadata: dict, keep: int = 3) -> Path:
    """A checkpoint ``resume_training`` continues from; ``metadata`` adds to its JSON."""
    states, meta = training_state(iteration, model, optimizer, rng, generator, metadata)
    return save_checkpoint(directory, "model", version, states, meta, keep=keep)


def resume_training(directory: Path, model: NormalisedModel, optimizer: torch.optim.Optimizer,
                    rng: np.random.Generator, generator: torch.Generator, split: str) -> dict:
    """Load the latest checkpoint in ``directory`` into the model, optimizer and both random
    streams; return its metadata (``iteration``, ``version``, ...). Exits with the reason when
    there is none, or when it is for another model (method, sizes) or another dataset split."""
    if not directory.is_dir():
        raise SystemExit(f"--resume: no checkpoint in {directory} (the folder does not exist)")
    try:
        meta, states = load_checkpoint(directory, "model")
    except (CheckpointError, FileNotFoundError) as exc:
        raise SystemExit(f"--resume: {exc}") from None
    restore_training(meta, states, model, optimizer, rng, generator, split)
    return meta


def restore_training(meta: dict, states: dict, model: NormalisedModel, optimizer: torch.optim.Optimizer,
                     rng: np.random.Generator, generator: torch.Generator, split: str) -> None:
    """Load a loaded checkpoint into the model, optimizer and both random streams; exits with
    the reason when it is for another model (method, sizes) or another dataset split."""
    name = Path(meta["file"]).with_suffix(".json").name
    saved = meta.get("model_config", {}).get("model", {})
    try:  # fields added since the checkpoint was written take their defaults (model.reward_head)
        saved = json.loads(json.dumps(ModelConfig(**saved).to_dict()))
    except (TypeError, ValueError):
        pass  # not a model config of this version: the comparison below names what differs
    wanted = json.loads(json.dumps(model.model_config["model"]))  # as JSON holds it
    if saved != wanted:
        differ = sorted(k for k in set(saved) | set(wanted) if saved.get(k) != wanted.get(k))
        was = ", ".join(f"{k}={saved.get(k)!r}" for k in differ)
        now = ", ".join(f"{k}={wanted.get(k)!r}" for k in differ)
        raise SystemExit(f"--resume: {name} holds a model with {was}, but this run's config makes one with {now} "
                         f"(learner.method and the [model] sizes must be as before)")
    if "optimizer_groups" not in meta or "numpy_rng" not in meta:
        raise SystemExit(f"--resume: {name} holds no optimizer or random state (written before resume was supported)")
    if meta.get("split") != split:
        raise SystemExit(f"--resume: {name} was trained on another train/test split of the dataset "
                         f"(imitate.dataset, imitate.max_episodes, imitate.test_fraction and seed must be as before)")
    model.load_state_dict(states["model"])
    load_optimizer(optimizer, states.get("optimizer", {}), meta["optimizer_groups"])
    rng.bit_generator.state = meta["numpy_rng"]
    generator.set_state(states["rng"]["torch"])


class ImitationMethod(Method):
    """Train a model of the expert's episodes; one weight stream, ``model``."""

    KINDS = ("latent", "recurrent-policy", "recurrent-decoder")
    streams = ("model",)
    checkpoint_name = "model"
    inputs = ("episodes",)

    def __init__(self, config: RunConfig, run_dir: Path):
        torch.manual_seed(config.seed)
        self.config = config
        cfg = config.imitate
        try:
            dataset = Dataset.from_log(load_dataset_paths(cfg.dataset), cfg.max_episodes)
        except DatasetError as exc:
            raise SystemExit(f"imitate.dataset: {exc}") from None
        if dataset.env_id != config.env.id:
            raise SystemExit(f"imitate.dataset holds {dataset.env_id} episodes, but env.id is {config.env.id}")
        self.train, self.test = dataset.split(cfg.test_fraction, config.seed)
        self.device = torch.device(config.learner.device)
        try:
            obs_fields = dataset.model_obs()
        except DatasetError as exc:
            raise SystemExit(f"imitate.dataset: {exc}") from None

        # The evaluation actors must see what the model was trained on.
        def described(obs: str, size) -> str:
            return f"{size}x{size} frames" if obs == "pixels" else "state vectors or grids"

        have = described(obs_fields["obs"], obs_fields.get("image_size"))
        if have != described(config.env.obs, config.env.image_size):
            raise SystemExit(f"imitate.dataset holds {have}, but the run's env.obs / env.image_size give "
                             f"{described(config.env.obs, config.env.image_size)}")
        spec = env_spec(config.env)
        if dataset.discrete != spec.discrete:
            raise SystemExit(f"imitate.dataset holds {'discrete' if dataset.discrete else 'continuous'} actions, "
                             f"but {spec.env_id} has {'Discrete' if spec.discrete else 'Box'} actions")
        model_config = ModelConfig.from_sizes(config.model, **obs_fields, act_dim=spec.act_dim, act_n=spec.act_n,
                                              kind=config.learner.method)
        try:
            self.model = NormalisedModel(model_config).to(self.device)
        except ValueError as exc:  # e.g. conv layers that do not fit the frame
            raise SystemExit(f"imitate: {exc}") from None
        self.model.set_statistics(self.train.statistics())
        self.optimizer = torch.optim.Adam(self.model.parameters(), lr=config.elbo.lr, fused=True)
        self.rng = np.random.default_rng(config.seed)
        self.generator = torch.Generator(device=self.device).manual_seed(config.seed)
        self.split = split_digest(self.train, self.test)
        self.version, self.iteration = 0, 0
        self.resumed_from: int | None = None
        self.metrics: dict = {}
        self.rejected: collections.Counter[str] = collections.Counter()
        self.evaluated = 0            # evaluation episodes of the final weights that came back
        self._bus: Bus | None = None
        self._checkpoint_due = False
        self._predicted = False       # open-loop prediction errors measured (once, at the end)
        self._deadline: float | None = None  # for the final evaluation, from the end of training
        self._next_check = 0.0
        self._done = False
        log.info("imitation learner: %s on %d train / %d test episodes (%d steps) of %s",
                 config.learner.method, len(self.train.episodes), len(self.test.episodes) if self.test else 0,
                 self.train.steps, dataset.env_id)

    @property
    def trained(self) -> bool:
        return self.iteration >= self.config.imitate.iterations

    @property
    def done(self) -> bool:
        return self._done

    def versions(self) -> dict[str, int]:
        return {"model": self.version}

    def weights(self, stream: str = "model") -> Weights:
        # "final": the evaluation actors play these weights without pacing, for the final test return.
        return to_message("model", self.version, self.model, {**self.model.model_config, "iteration": self.iteration,
                                                              "final": self.trained})

    def restore(self, meta: dict | None, states: dict | None, first_versions: dict[str, int]) -> None:
        # The killed learner may have published versions after its checkpoint: go past them all.
        self.version = first_versions["model"]
        if meta is None:
            log.info("resumed with no checkpoint: training starts again, publishing as version %d", self.version)
            return
        restore_training(meta, states, self.model, self.optimizer, self.rng, self.generator, self.split)
        for group in self.optimizer.param_groups:  # the run config's learning rate, not the checkpoint's
            group["lr"] = self.config.elbo.lr
        self.iteration, self.resumed_from = meta["iteration"], meta["version"]
        self.metrics = meta.get("metrics", {})
        log.info("resumed from checkpoint version %d at iteration %d; publishing as version %d",
                 self.resumed_from, self.iteration, self.version)

    def start(self, bus: Bus, stop: StopFlag) -> None:
        """Wait (at most imitate.wait_for_eval_s) for the recorder and an evaluation actor, so
        that the whole curve is recorded."""
        self._bus = bus
        wait_until = time.monotonic() + self.config.imitate.wait_for_eval_s
        while not stop and time.monotonic() < wait_until and not (
                bus.alive(bus.topics.alive("recorder"), 0.2) and bus.alive(bus.topics.alive("actor"), 0.2)):
            time.sleep(0.2)

    def offer_episode(self, received: Received) -> None:
        try:
            summary = check_episode(received.payload, received.key, received.attachment_error)
        except ProtocolError as exc:
            self.rejected[exc.reason] += 1
            if self.rejected[exc.reason] == 1:
                log.warning("rejected episode summary: %s", exc)
            return
        self.evaluated += summary.policy_version >= self.version and self.trained

    def step(self, idle_s: float = 0.0) -> dict | None:
        cfg = self.config.imitate
        if not self.trained:
            obs, actions, mask = (t.to(self.device) for t in self.train.batch(cfg.batch_size, self.rng))
            before = self.iteration
            self.iteration, history = train_on_sequences(self.model, self.optimizer, obs, actions, self.config.elbo,
                                                         self.iteration, mask, self.generator)
            self.metrics.update({k: float(np.mean([h[k] for h in history])) for k in history[0]})
            if self.iteration // cfg.publish_every != before // cfg.publish_every or self.trained:
                self.version += 1
            if self.iteration // cfg.test_every != before // cfg.test_every or self.trained:
                self.metrics.update(test_metrics(self.model, self.test, self.config.elbo, self.iteration,
                                                 self.generator))
                self._checkpoint_due = True
            return self.metrics
        if not self._predicted:
            self._predict()
            self._checkpoint_due = True
            log.info("imitation learner done: %d iterations, version %d; waiting for its evaluation",
                     self.iteration, self.version)
            self._deadline = time.monotonic() + cfg.eval_timeout_s
            return self.metrics
        # Keep serving the final weights until imitate.final_episodes evaluation episodes of them
        # came back (or the timeout, or no evaluation actor is left), then say "done".
        if self._done or time.monotonic() < self._next_check:
            return None
        self._next_check = time.monotonic() + 0.2
        finished = (self.evaluated >= cfg.final_episodes or time.monotonic() > self._deadline
                    or (self._bus is not None and not self._bus.alive(self._bus.topics.alive("actor"), 0.2)))
        if finished:
            if self.evaluated < cfg.final_episodes:
                log.warning("%d of imitate.final_episodes = %d evaluation episodes of the final weights came back",
                            self.evaluated, cfg.final_episodes)
            self._done = True
        return None

    def _predict(self) -> None:
        self._predicted = True
        if self.test is not None and self.config.learner.method != "recurrent-policy":
            errors = open_loop_errors(self.model, self.test, self.config.imitate.prediction_prefix, [1, 10, 50, 100])
            self.metrics.update({f"test/pred_mse_h{k}": v for k, v in errors.items() if v is not None})
            log.info("open-loop prediction error on the test episodes: %s", errors)

    def checkpoint_due(self) -> bool:
        due, self._checkpoint_due = self._checkpoint_due, False
        return due

    def state(self) -> tuple[dict, dict]:
        return training_state(self.iteration, self.model, self.optimizer, self.rng, self.generator,
                              {"run_config": to_dict(self.config), "split": self.split, "metrics": self.metrics})

    def stats(self) -> dict:
        cfg = self.config.imitate
        return {"learner/method": self.config.learner.method, "learner/iteration": self.iteration,
                "learner/updates": self.iteration, "learner/budget": f"{cfg.iterations:,} iterations",
                "learner/rejected": sum(self.rejected.values()),
                **{f"rejected/{k}": v for k, v in self.rejected.items()},
                "dataset/episodes": len(self.train.episodes), "dataset/steps": self.train.steps, **self.metrics}

    def finish(self, drain) -> None:
        if not self._predicted:  # stopped before the end of its budget
            self._predict()


def run_imitation_learner(config: RunConfig, run_dir: Path, learner_id: str = "0", resume: bool = False) -> int:
    """The imitation learner role (kept for callers of the old entry point): the shell runs it."""
    from zforce.learner.shell import run

    return run(config, run_dir, learner_id=learner_id, resume=resume)
