"""PPO as a learner method: intake -> PPO updates -> versioned policy weights.

The shell (``learner/shell.py``) runs it: it feeds ``traj/**`` into :meth:`PPOMethod.offer_traj`
(validation, identity, ledger, bounded queue), calls :meth:`PPOMethod.step`, which drops chunks
more than ``max_policy_lag`` updates old and, when a batch is ready, runs one PPO update and
raises the ``policy`` version; it publishes each new version, checkpoints every
``learner.checkpoint_every`` updates and at a clean stop, where it also writes the ledger
(``learner-ledger.json``: every (actor, seq) a learner of the run saw and what became of it).

On ``--resume`` the checkpoint's weights go out as a version above every one published, and
every chunk the checkpoint had not resolved is re-read from the run's MCAP log.
"""

from __future__ import annotations

import logging
import time
from pathlib import Path
from typing import Callable

import numpy as np
import torch

from zforce.common.bus import Received
from zforce.common.config import RunConfig, to_dict
from zforce.common.envs import env_spec
from zforce.common.policy import make_policy
from zforce.common.process import drain_until_quiet
from zforce.common.protocol import Weights, peek
from zforce.common.recording import read_log
from zforce.common.topics import Topics
from zforce.common.weights import load_optimizer, optimizer_tensors, to_message
from zforce.learner import ppo
from zforce.learner.curriculum import Curriculum
from zforce.learner.intake import Booked, Intake, Ledger, VersionMap
from zforce.learner.shell import Method

log = logging.getLogger(__name__)


class PPOMethod(Method):
    """PPO on the actors' trajectories; one weight stream, ``policy``."""

    streams = ("policy",)
    checkpoint_name = "policy"
    inputs = ("traj",)

    def __init__(self, config: RunConfig, run_dir: Path):
        self.config = config
        self.run_dir = Path(run_dir)
        self.checkpoint_dir = self.run_dir / "checkpoints"
        self.device = torch.device(config.learner.device)
        torch.manual_seed(config.seed)
        self.generator = torch.Generator().manual_seed(config.seed)
        self.spec = env_spec(config.env)
        self.policy = make_policy(self.spec, config.ppo).to(self.device)
        # Fused Adam: about 4x faster per step than the default for networks this small.
        self.optimizer = torch.optim.Adam(self.policy.parameters(), lr=config.ppo.lr, eps=1e-5, fused=True)
        self.scaler = ppo.RewardScaler(config.ppo.gamma, config.ppo.reward_clip) if config.ppo.norm_reward else None
        capacity = max(config.ppo.batch_steps * (config.learner.max_policy_lag + 2),
                       config.learner.queue_chunks * config.actor.chunk_length // 4)
        self.intake = Intake(self.spec, config.learner.max_policy_lag, capacity_steps=capacity)
        self.curriculum = Curriculum(config.curriculum)
        self.version = 0
        self.updates = 0
        self.metrics: dict = {}
        self.resumed_from: int | None = None
        # What earlier incarnations resolved (a restored checkpoint's): carried into this one's
        # checkpoints, with what it resolves itself.
        self.booked_before = Booked()
        self._checkpoint_due = False
        self.total_updates = max(1, config.learner.env_steps // config.ppo.batch_steps)

    # -------------------------------------------------------------------------- checkpoints
    def restore(self, meta: dict | None, states: dict | None, first_versions: dict[str, int]) -> None:
        # Versions never repeat: the killed learner may have published versions after its
        # checkpoint (from updates lost with it), so the checkpoint's weights go out as the
        # version after the highest ever published (first_versions).
        self.version = first_versions["policy"]
        if meta is None:  # the learner before died before its first checkpoint: start over
            if self.version > 0:  # versions 1.. it published stand for update 0, as version 0 does
                self.intake.versions.resume(0, self.version)
            log.info("resumed with no checkpoint: initial weights as version %d; re-reading the whole log",
                     self.version)
            self.recover_from_log(Booked())
            return
        self.policy.load_state_dict(states["policy"])
        load_optimizer(self.optimizer, states.get("optimizer", {}), meta["optimizer_groups"])
        if self.scaler is not None and meta.get("reward_scaler"):
            self.scaler.load(meta["reward_scaler"])
        self.updates = meta["updates"]
        self.intake.received_steps = meta.get("received_steps", 0)
        self.resumed_from = meta["version"]
        self.intake.versions = VersionMap(meta.get("version_segments"))
        self.intake.versions.resume(meta["version"], self.version)
        self.booked_before = Booked.from_checkpoint(meta)
        self.curriculum.load(meta.get("curriculum"), self.version)
        log.info("resumed from checkpoint version %d (%d updates); publishing as version %d",
                 self.resumed_from, self.updates, self.version)
        self.recover_from_log(self.booked_before)
        self.intake.resume_after(self.booked_before)

    @property
    def resolved_before(self) -> dict[str, int]:
        """Per actor, the seq through which earlier incarnations resolved every chunk."""
        return self.booked_before.through()

    def recover_from_log(self, booked: Booked) -> int:
        """Re-read from the run's MCAP log every chunk the checkpoint had not resolved (not in ``booked``).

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
            if (header.actor, header.seq) in booked:
                continue
            if self.intake.offer(message.payload, self.version, key=message.key) is not None:
                recovered += 1
        self.intake.counts["recovered_from_log"] = recovered
        log.info("re-read %d chunks from %d log file(s)%s", recovered, len(files),
                 " (a file was cut short)" if reader.truncated else "")
        return recovered

    def booked(self) -> Booked:
        """What a checkpoint records: every chunk resolved (consumed or dropped; a queued one is
        not), by this incarnation or the ones before it."""
        return self.booked_before.union(self.intake.ledger.booked())

    def last_seq(self) -> dict[str, int]:
        """Per actor, the seq through which every chunk is resolved."""
        return self.booked().through()

    def state(self) -> tuple[dict, dict]:
        tensors, groups = optimizer_tensors(self.optimizer)
        meta = {
            "updates": self.updates, "received_steps": self.intake.received_steps,
            "model_config": self.policy.model_config, "run_config": to_dict(self.config),
            "optimizer_groups": groups, **self.booked().checkpoint(),
            "reward_scaler": self.scaler.state() if self.scaler else None,
            "version_segments": self.intake.versions.segments,
            "curriculum": self.curriculum.state() if self.curriculum.active else None,
        }
        return {"policy": self.policy.state_dict(), "optimizer": tensors}, meta

    def checkpoint_due(self) -> bool:
        due, self._checkpoint_due = self._checkpoint_due, False
        return due

    # -------------------------------------------------------------------------- training
    def versions(self) -> dict[str, int]:
        return {"policy": self.version}

    def weights(self, stream: str = "policy") -> Weights:
        # env_options: the curriculum's level, which actors pass to their envs' next resets
        options = self.curriculum.env_options()
        return to_message("policy", self.version, self.policy,
                          {**self.policy.model_config, **({"env_options": options} if options else {})})

    @property
    def ledger(self) -> Ledger:
        return self.intake.ledger

    @property
    def done(self) -> bool:
        return self.intake.received_steps >= self.config.learner.env_steps

    def offer_traj(self, received: Received) -> None:
        self.intake.offer(received.payload, self.version, key=received.key,
                          attachment_error=received.attachment_error)

    def step(self, idle_s: float = 0.0) -> dict[str, float] | None:
        metrics = self.train_step(idle_s)
        if metrics is not None:
            self.metrics = metrics
            self._checkpoint_due = self.updates % self.config.learner.checkpoint_every == 0
        return metrics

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
        self.curriculum.observe(chunks, self.version + 1)
        lags = [self.intake.behind(self.version, c.policy_version) for c in chunks]
        self.updates += 1
        self.version += 1
        metrics.update({"time/update_s": time.perf_counter() - start,
                        "lag/mean": sum(lags) / len(lags), "lag/max": max(lags),
                        "learner/lr": self.optimizer.param_groups[0]["lr"]})
        return metrics

    # -------------------------------------------------------------------------- reporting, stopping
    def stats(self) -> dict:
        intake, counts = self.intake, self.intake.counts
        return {
            "learner/updates": self.updates,
            **intake.metrics(self.config.learner.env_steps),
            "learner/queued_steps": intake.queued_steps,
            "learner/dropped": sum(v for k, v in counts.items() if k.startswith("dropped_") and not k.endswith("steps")),
            **self.metrics,
            **self.curriculum.metrics(),
        }

    def finish(self, drain: Callable[[], int]) -> None:
        drain_until_quiet(drain)  # what is still on its way: actors stop before the learner
        self.intake.drop_stale(self.version)
        self.intake.close()

    def ledger_header(self) -> dict:
        return {"version": self.version, "updates": self.updates, "resumed_from": self.resumed_from,
                "rejected": dict(self.intake.rejected), "counts": dict(self.intake.counts)}


def run_learner(config: RunConfig, run_dir: Path, learner_id: str = "0", resume: bool = False) -> int:
    """The PPO learner role (kept for callers of the old entry point): the shell runs it."""
    from zforce.learner.shell import run

    return run(config, run_dir, learner_id=learner_id, resume=resume)

