"""The learner role: intake -> PPO updates -> versioned weights -> checkpoints.

Loop::

    publish weights v (and serve them on weights/policy/latest)
    while running:
        drain traj/** into the intake (validate, ledger, bounded queue)
        drop chunks more than max_policy_lag updates old
        if a batch is ready: PPO update, v += 1, publish weights, maybe checkpoint
        publish stats every stats_interval_s

On SIGINT/SIGTERM it drains what is still arriving, writes a final checkpoint and its ledger
(``learner-ledger.json``: every (actor, seq) it saw and what became of it), and exits 0.
"""

from __future__ import annotations

import json
import logging
import time
from pathlib import Path

import numpy as np
import torch

from zforce.common.bus import Bus
from zforce.common.config import RunConfig, to_dict
from zforce.common.envs import env_spec
from zforce.common.policy import GaussianPolicy
from zforce.common.process import StopFlag, drain_until_quiet
from zforce.common.protocol import Stats, encode, peek
from zforce.common.recording import read_log
from zforce.common.topics import Topics
from zforce.common.weights import (CheckpointError, load_checkpoint, load_optimizer, note_published, optimizer_tensors,
                            save_checkpoint, to_message, version_after)
from zforce.learner import ppo
from zforce.learner.intake import Intake, VersionMap

log = logging.getLogger(__name__)


class Learner:
    def __init__(self, config: RunConfig, run_dir: Path, resume: bool = False):
        self.config = config
        self.run_dir = Path(run_dir)
        self.checkpoint_dir = self.run_dir / "checkpoints"
        self.device = torch.device(config.learner.device)
        torch.manual_seed(config.seed)
        self.generator = torch.Generator().manual_seed(config.seed)
        self.spec = env_spec(config.env)
        obs_dim, act_dim = self.spec.obs_shape[0], self.spec.act_shape[0]
        self.policy = GaussianPolicy(obs_dim, act_dim, config.ppo.hidden, config.ppo.init_log_std,
                                     config.ppo.obs_clip).to(self.device)
        # Fused Adam: about 4x faster per step than the default for networks this small.
        self.optimizer = torch.optim.Adam(self.policy.parameters(), lr=config.ppo.lr, eps=1e-5, fused=True)
        self.scaler = ppo.RewardScaler(config.ppo.gamma, config.ppo.reward_clip) if config.ppo.norm_reward else None
        capacity = max(config.ppo.batch_steps * (config.learner.max_policy_lag + 2),
                       config.learner.queue_chunks * config.actor.chunk_length // 4)
        self.intake = Intake(self.spec, config.learner.max_policy_lag, capacity_steps=capacity)
        self.version = 0
        self.updates = 0
        self.resumed_from: int | None = None
        if resume:
            self._resume()
        self.total_updates = max(1, config.learner.env_steps // config.ppo.batch_steps)

    # -------------------------------------------------------------------------- checkpoints
    def _resume(self) -> None:
        try:
            meta, states = load_checkpoint(self.checkpoint_dir, "policy")
        except (CheckpointError, FileNotFoundError) as exc:
            raise SystemExit(f"--resume: {exc}") from None
        self.policy.load_state_dict(states["policy"])
        load_optimizer(self.optimizer, states.get("optimizer", {}), meta["optimizer_groups"])
        if self.scaler is not None and meta.get("reward_scaler"):
            self.scaler.load(meta["reward_scaler"])
        self.updates = meta["updates"]
        self.intake.received_steps = meta.get("received_steps", 0)
        self.resumed_from = meta["version"]
        # Versions never repeat: the killed learner may have published versions after its
        # checkpoint (from updates lost with it), so the checkpoint's weights go out as the
        # version after the highest ever published.
        self.version = version_after(self.checkpoint_dir, "policy", meta["version"])
        self.intake.versions = VersionMap(meta.get("version_segments"))
        self.intake.versions.resume(meta["version"], self.version)
        log.info("resumed from checkpoint version %d (%d updates); publishing as version %d",
                 self.resumed_from, self.updates, self.version)
        self.recover_from_log(meta.get("last_seq", {}))

    def recover_from_log(self, last_seq: dict[str, int]) -> int:
        """Re-read from the run's MCAP log every chunk the checkpoint had not consumed.

        The recorder's log is the durable copy of the trajectories: what reached the learner
        after its last checkpoint, and what was published while it was down, is there. Each
        re-read chunk goes through the same intake (validation, staleness, ledger) as live data.
        """
        files = sorted(self.run_dir.glob("log-*.mcap"))
        if not files:
            return 0
        recovered = 0
        reader = read_log(files, topics=[Topics(self.config.name).traj()])
        for message in reader:
            header = peek(message.payload)
            if header is None or header.actor is None or header.seq is None:
                continue  # the live intake counted this payload when it first came
            if header.seq <= last_seq.get(header.actor, -1):
                continue
            if self.intake.offer(message.payload, self.version) is not None:
                recovered += 1
        self.intake.counts["recovered_from_log"] = recovered
        log.info("re-read %d chunks from %d log file(s)%s", recovered, len(files),
                 " (a file was cut short)" if reader.truncated else "")
        return recovered

    def checkpoint(self) -> Path:
        tensors, groups = optimizer_tensors(self.optimizer)
        meta = {
            "updates": self.updates, "received_steps": self.intake.received_steps,
            "model_config": self.policy.model_config, "run_config": to_dict(self.config),
            "optimizer_groups": groups, "last_seq": self.intake.resolved_through(),
            "reward_scaler": self.scaler.state() if self.scaler else None,
            "version_segments": self.intake.versions.segments,
        }
        path = save_checkpoint(self.checkpoint_dir, "policy", self.version,
                               {"policy": self.policy.state_dict(), "optimizer": tensors}, meta,
                               keep=self.config.learner.keep_checkpoints)
        log.info("checkpoint %s", path.name)
        return path

    # -------------------------------------------------------------------------- training
    def weights_payload(self) -> bytes:
        """The current weights as a message; their version is written down first (before the
        caller serves or publishes them), so that a resumed learner can skip past it."""
        note_published(self.checkpoint_dir, "policy", self.version)
        return encode(to_message("policy", self.version, self.policy, self.policy.model_config))

    def train_step(self, idle_s: float = 0.0) -> dict[str, float] | None:
        """One PPO update if enough fresh data is queued (or some is, and nothing arrived for
        ``learner.idle_update_s``); returns its metrics."""
        self.intake.drop_stale(self.version)
        ready = self.intake.ready_steps()
        if ready == 0 or (ready < self.config.ppo.batch_steps and idle_s < self.config.learner.idle_update_s):
            return None
        chunks = self.intake.take(self.config.ppo.batch_steps)
        cfg = self.config.ppo
        if cfg.norm_obs:
            self.policy.update_obs_stats(torch.from_numpy(np.concatenate([c.obs for c in chunks])))
        if cfg.anneal_lr:
            frac = max(0.0, 1.0 - self.updates / self.total_updates)
            for group in self.optimizer.param_groups:
                group["lr"] = cfg.lr * max(frac, 0.05)
        start = time.perf_counter()
        batch = ppo.build_batch(chunks, self.policy, self.scaler, cfg, self.device)
        metrics = ppo.update(self.policy, self.optimizer, batch, cfg, self.generator)
        self.intake.consumed(chunks)
        lags = [self.intake.behind(self.version, c.policy_version) for c in chunks]
        self.updates += 1
        self.version += 1
        metrics.update({"time/update_s": time.perf_counter() - start,
                        "lag/mean": sum(lags) / len(lags), "lag/max": max(lags),
                        "learner/lr": self.optimizer.param_groups[0]["lr"]})
        return metrics


def run_learner(config: RunConfig, run_dir: Path, learner_id: str = "0", resume: bool = False) -> int:
    torch.set_num_threads(config.learner.torch_threads)
    learner = Learner(config, run_dir, resume=resume)
    bus = Bus(config.bus, config.name)
    stop = StopFlag()
    latest = {"payload": learner.weights_payload()}
    weights_pub = bus.publisher(bus.topics.weights("policy"))
    bus.serve(bus.topics.latest("policy"), lambda: latest["payload"])
    stats_pub = bus.publisher(bus.topics.stats("learner", learner_id), reliable=False)
    subscription = bus.subscribe(bus.topics.traj(), capacity=config.learner.queue_chunks)
    bus.token(bus.topics.alive("learner", learner_id))
    weights_pub.put(latest["payload"])
    log.info("learner up: version %d, env %s, obs %s, act %s", learner.version, config.env.id,
             learner.spec.obs_shape, learner.spec.act_shape)
    last_stats = 0.0
    metrics: dict = {}
    start = time.monotonic()

    def publish_stats(final: bool = False) -> None:
        counts = learner.intake.counts
        stats = {
            "learner/version": learner.version, "learner/updates": learner.updates,
            "learner/received_steps": learner.intake.received_steps,
            "learner/received_chunks": learner.intake.received_chunks,
            "learner/queued_steps": learner.intake.queued_steps,
            "learner/rejected": sum(learner.intake.rejected.values()),
            "learner/dropped": sum(v for k, v in counts.items() if k.startswith("dropped_") and not k.endswith("steps")),
            "learner/resumed_from": -1 if learner.resumed_from is None else learner.resumed_from,
            "learner/uptime_s": time.monotonic() - start,
            "learner/final": final,
            "learner/done": learner.intake.received_steps >= config.learner.env_steps,
            "learner/budget": f"{config.learner.env_steps:,} env steps received",
            **{f"rejected/{k}": v for k, v in learner.intake.rejected.items()},
            **{f"count/{k}": v for k, v in counts.items()},
            **metrics,
        }
        stats_pub.put(encode(Stats(role="learner", id=learner_id, metrics=stats)))

    def drain(limit: int = 4096) -> int:
        n = 0
        for received in subscription.drain(limit):
            learner.intake.offer(received.payload, learner.version)
            n += 1
        return n

    last_arrival = time.monotonic()
    try:
        while not stop:
            got = drain()
            if got:
                last_arrival = time.monotonic()
            result = learner.train_step(idle_s=time.monotonic() - last_arrival)
            if result is not None:
                metrics = result
                last_arrival = time.monotonic()
                latest["payload"] = learner.weights_payload()
                weights_pub.put(latest["payload"])
                if learner.updates % config.learner.checkpoint_every == 0:
                    learner.checkpoint()
            elif got == 0:
                time.sleep(0.002)
            if time.monotonic() - last_stats >= config.learner.stats_interval_s:
                publish_stats()
                last_stats = time.monotonic()
        drain_until_quiet(drain)  # what is still on its way: actors stop before the learner
        learner.intake.drop_stale(learner.version)
        learner.intake.close()
        learner.checkpoint()
        ledger = {"version": learner.version, "updates": learner.updates,
                  "resumed_from": learner.resumed_from,
                  "rejected": dict(learner.intake.rejected), "counts": dict(learner.intake.counts),
                  "actors": learner.intake.ledger.to_json()}
        name = "learner-ledger.json" if learner.resumed_from is None else f"learner-ledger-resumed-{learner.resumed_from}.json"
        (learner.run_dir / name).write_text(json.dumps(ledger))
        publish_stats(final=True)
        log.info("learner stopped at version %d after %d updates", learner.version, learner.updates)
    finally:
        bus.close()
    return 0
