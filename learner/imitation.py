"""The learner role for imitation learning (paper, section 3.1 and appendix).

Loop::

    load the dataset (MCAP from `zforce collect`), hold out test episodes, fix normalisation
    publish model weights v0 (and serve them on weights/model/latest)
    for iteration in budget:
        a batch of whole episodes -> consecutive chunks, forward state carried (learner/elbo.py)
        every publish_every iterations: v += 1, publish weights (evaluation actors play them)
        every test_every iterations: negative ELBO per step on the held-out episodes
        stats every stats_interval_s: losses, KL weight, iteration, version
    then learner/done = true in the stats; the launcher stops the run

``learner.method`` picks the model: ``latent`` (the z-forcing model), ``recurrent-policy``,
``recurrent-decoder`` (the paper's baselines, same sizes and data).

A checkpoint (every test_every iterations and at the end) holds the model, the Adam state, the
iteration, the version and the state of both random streams (numpy's for the batches, the torch
generator for z and the test pass), so ``--resume`` continues the run where its checkpoint left
it: the same batches and samples an uninterrupted run would have drawn from there. Its first
weights go out as a version above every one published before (``published-model.json``).
"""

from __future__ import annotations

import hashlib
import json
import logging
import time
from pathlib import Path

import numpy as np
import torch

from zforce.common.bus import Bus
from zforce.common.config import RunConfig, to_dict
from zforce.common.imitation import Dataset, DatasetError, NormalisedModel, load_dataset_paths
from zforce.common.model import ModelConfig
from zforce.common.process import StopFlag
from zforce.common.protocol import ProtocolError, Stats, decode, encode
from zforce.common.weights import (CheckpointError, load_checkpoint, load_optimizer, note_published, optimizer_tensors,
                            save_checkpoint, to_message, version_after)
from zforce.common.config import ElboConfig
from zforce.learner.elbo import objective, train_on_sequences
from zforce.learner.evaluation import open_loop_errors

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
            out = model(obs[:, s: e + 1], actions[:, s:e], state=state, generator=generator)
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


def save_training(directory: Path, version: int, iteration: int, model: NormalisedModel,
                  optimizer: torch.optim.Optimizer, rng: np.random.Generator, generator: torch.Generator,
                  metadata: dict, keep: int = 3) -> Path:
    """A checkpoint ``resume_training`` continues from; ``metadata`` adds to its JSON."""
    tensors, groups = optimizer_tensors(optimizer)
    return save_checkpoint(directory, "model", version,
                           {"model": model.state_dict(), "optimizer": tensors, "rng": {"torch": generator.get_state()}},
                           {**metadata, "model_config": model.model_config, "iteration": iteration,
                            "optimizer_groups": groups, "numpy_rng": rng.bit_generator.state}, keep=keep)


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
    name = Path(meta["file"]).with_suffix(".json").name
    saved = meta.get("model_config", {}).get("model", {})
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
    return meta


def run_imitation_learner(config: RunConfig, run_dir: Path, learner_id: str = "0", resume: bool = False) -> int:
    torch.set_num_threads(config.learner.torch_threads)
    torch.manual_seed(config.seed)
    stop = StopFlag()
    cfg = config.imitate
    try:
        dataset = Dataset.from_log(load_dataset_paths(cfg.dataset), cfg.max_episodes)
    except DatasetError as exc:
        raise SystemExit(f"imitate.dataset: {exc}") from None
    if dataset.env_id != config.env.id:
        raise SystemExit(f"imitate.dataset holds {dataset.env_id} episodes, but env.id is {config.env.id}")
    train, test = dataset.split(cfg.test_fraction, config.seed)
    device = torch.device(config.learner.device)
    try:
        obs_fields = dataset.model_obs()
    except DatasetError as exc:
        raise SystemExit(f"imitate.dataset: {exc}") from None
    # The evaluation actors must see what the model was trained on.
    def described(obs: str, size) -> str:
        return f"{size}x{size} frames" if obs == "pixels" else "state vectors"

    have = described(obs_fields["obs"], obs_fields.get("image_size"))
    if have != described(config.env.obs, config.env.image_size):
        raise SystemExit(f"imitate.dataset holds {have}, but the run's env.obs / env.image_size give "
                         f"{described(config.env.obs, config.env.image_size)}")
    model_config = ModelConfig.from_sizes(config.model, **obs_fields, act_dim=train.episodes[0].actions.shape[1],
                                          kind=config.learner.method)
    try:
        model = NormalisedModel(model_config).to(device)
    except ValueError as exc:  # e.g. conv layers that do not fit the frame
        raise SystemExit(f"imitate: {exc}") from None
    model.set_statistics(train.statistics())
    optimizer = torch.optim.Adam(model.parameters(), lr=config.elbo.lr, fused=True)
    elbo = config.elbo
    rng = np.random.default_rng(config.seed)
    generator = torch.Generator(device=device).manual_seed(config.seed)
    log.info("imitation learner: %s on %d train / %d test episodes (%d steps) of %s",
             config.learner.method, len(train.episodes), len(test.episodes) if test else 0, train.steps,
             dataset.env_id)
    checkpoints = Path(run_dir) / "checkpoints"
    split = split_digest(train, test)
    version, iteration, resumed_from = 0, 0, -1
    metrics: dict = {}
    if resume:
        meta = resume_training(checkpoints, model, optimizer, rng, generator, split)
        for group in optimizer.param_groups:  # the run config's learning rate, not the checkpoint's
            group["lr"] = config.elbo.lr
        iteration, resumed_from, metrics = meta["iteration"], meta["version"], meta.get("metrics", {})
        # The killed learner may have published versions after its checkpoint: go past them all.
        version = version_after(checkpoints, "model", meta["version"])
        log.info("resumed from checkpoint version %d at iteration %d; publishing as version %d",
                 resumed_from, iteration, version)

    bus = Bus(config.bus, config.name)

    def weights_payload() -> bytes:
        # Written down before it is served or published, so that a resumed learner skips past it.
        note_published(checkpoints, "model", version)
        # "final": the evaluation actors play these weights without pacing, for the final test return.
        return encode(to_message("model", version, model, {**model.model_config, "iteration": iteration,
                                                            "final": iteration >= cfg.iterations}))

    latest = {"payload": weights_payload()}
    weights_pub = bus.publisher(bus.topics.weights("model"))
    bus.serve(bus.topics.latest("model"), lambda: latest["payload"])
    stats_pub = bus.publisher(bus.topics.stats("learner", learner_id), reliable=False)
    bus.token(bus.topics.alive("learner", learner_id))
    episodes_sub = bus.subscribe(bus.topics.episodes(), capacity=4096)
    wait_until = time.monotonic() + cfg.wait_for_eval_s
    while not stop and time.monotonic() < wait_until and not (
            bus.alive(bus.topics.alive("recorder"), 0.2) and bus.alive(bus.topics.alive("actor"), 0.2)):
        time.sleep(0.2)
    weights_pub.put(latest["payload"])  # the first version, now that the recorder can log it
    last_stats = 0.0
    started = time.monotonic()

    def publish_stats(done: bool = False) -> None:
        stats_pub.put(encode(Stats(role="learner", id=learner_id, metrics={
            "learner/method": config.learner.method, "learner/iteration": iteration, "learner/version": version,
            "learner/updates": iteration, "learner/done": done, "learner/budget": f"{cfg.iterations:,} iterations", "learner/uptime_s": time.monotonic() - started,
            "learner/resumed_from": resumed_from,
            "dataset/episodes": len(train.episodes), "dataset/steps": train.steps, **metrics})))

    def checkpoint() -> None:
        save_training(checkpoints, version, iteration, model, optimizer, rng, generator,
                      {"run_config": to_dict(config), "split": split, "metrics": metrics},
                      keep=config.learner.keep_checkpoints)

    try:
        while not stop and iteration < cfg.iterations:
            obs, actions, mask = (t.to(device) for t in train.batch(cfg.batch_size, rng))
            before = iteration
            iteration, history = train_on_sequences(model, optimizer, obs, actions, elbo, iteration, mask, generator)
            metrics.update({k: float(np.mean([h[k] for h in history])) for k in history[0]})
            if iteration // cfg.publish_every != before // cfg.publish_every or iteration >= cfg.iterations:
                version += 1
                latest["payload"] = weights_payload()
                weights_pub.put(latest["payload"])
            if iteration // cfg.test_every != before // cfg.test_every or iteration >= cfg.iterations:
                metrics.update(test_metrics(model, test, elbo, iteration, generator))
                checkpoint()
            if time.monotonic() - last_stats >= config.learner.stats_interval_s:
                publish_stats()
                last_stats = time.monotonic()
        if test is not None and config.learner.method != "recurrent-policy":
            errors = open_loop_errors(model, test, cfg.prediction_prefix, [1, 10, 50, 100])
            metrics.update({f"test/pred_mse_h{k}": v for k, v in errors.items() if v is not None})
            log.info("open-loop prediction error on the test episodes: %s", errors)
        checkpoint()
        log.info("imitation learner done: %d iterations, version %d; waiting for its evaluation", iteration, version)
        # Keep serving the final weights until imitate.final_episodes evaluation episodes of them
        # came back (or the timeout, or no evaluation actor is left), then say "done" until the
        # launcher stops us.
        deadline = time.monotonic() + cfg.eval_timeout_s
        evaluated = 0
        while not stop:
            for received in episodes_sub.drain():
                try:
                    summary = decode(received.payload)
                except ProtocolError:
                    continue
                evaluated += getattr(summary, "policy_version", -1) >= version
            finished = iteration >= cfg.iterations and (
                evaluated >= cfg.final_episodes or time.monotonic() > deadline
                or not bus.alive(bus.topics.alive("actor"), 0.2))
            if finished and evaluated < cfg.final_episodes:
                log.warning("%d of imitate.final_episodes = %d evaluation episodes of the final weights came back",
                            evaluated, cfg.final_episodes)
            publish_stats(done=finished)
            time.sleep(0.2)
    finally:
        bus.close()
    return 0
