"""The model-based loop as a learner method (paper, Algorithm 2 and section 3.2, distributed).

The shell (``learner/shell.py``) runs it; what :class:`MBRLMethod` does there::

    every valid chunk (MPC actors: behaviour "mpc"; exploration actors: "explore") goes into
    the replay buffer (learner/replay.py), its actions clipped to the env's box as the env ran
    them (mbrl.model_actions = "executed": ``executed``), and is booked "consumed" in the ledger
    once mbrl.seed_steps have arrived: the model's normalisation is fixed from them (frozen)
    per arriving chunk, mbrl.model_updates_per_chunk model updates (fractions accumulate):
        a batch of mbrl.batch_size windows of mbrl.seq_len from the buffer, fresh_fraction of
        them touching chunks not trained on yet; the ELBO (learner/elbo.py), Adam, grad clip
        every mbrl.publish_every updates: weights/model version + 1
        after the first update, then every mbrl.starts_every: a Starts message (start states
        picked from the newest mbrl.starts_from_last MPC chunks) on <run>/starts
    while more than mbrl.max_updates_owed updates are owed (until half of that is left), the
    learner holds its exploration actors (``holds``: learner/hold/explore in its stats,
    actors/hold.py) and the next starts message waits; past mbrl.mpc_hold_factor times that
    its MPC actors too (learner/hold/mpc), until the same level. So the replay ratio
    holds where the learner is slower than its actors, and the planners keep their share of the
    data unless they alone outrun it (what is owed is in the stats, mbrl/updates_owed)
    at the budget's end, the updates still owed (up to mbrl.finish_updates_s), then the final
    weights as a version of their own and the final checkpoint
    explore chunks with log-probs queue for PPO (as recorded: the draws their log-probs are of);
    once the model has trained and ppo.batch_steps are queued, their reward is the negative
    regularised ELBO per step under the current model of the chunks as the model sees them
    (``exploration_rewards``) and PPO updates pi_omega: weights/policy version + 1

Before the model has trained, no PPO update runs (there is no ELBO reward yet): the explore
chunks of the seed phase wait in the PPO queue (bounded, oldest out; stale ones dropped as
PPOMethod's intake does), and the first update scores them under the trained model.

On ``--resume`` the checkpoint's model, policy, both optimisers, the frozen normalisation,
counters, versions and the reward scaler come back, and the replay buffer is rebuilt from the
run's MCAP log: every chunk there goes into the buffer; those the checkpoint had not booked
(``last_seq`` and ``booked_above``: a gap's chunks too) are new to the ledger and booked (and
queue for PPO), and those it had queued for PPO queue again.
"""

from __future__ import annotations

import collections
import dataclasses
import json
import logging
import time
from pathlib import Path
from typing import Callable

import numpy as np
import torch

from zforce.common.bus import Bus, Received
from zforce.common.config import ElboConfig, RunConfig, to_dict
from zforce.common.envs import env_spec
from zforce.common.imitation import NormalisedModel
from zforce.common.model import ModelConfig
from zforce.common.precision import resolve_precision
from zforce.common.policy import make_policy
from zforce.common.process import StopFlag, drain_until_quiet
from zforce.common.protocol import ProtocolError, Starts, TrajectoryChunk, Weights, encode, peek
from zforce.common.recording import read_log
from zforce.common.topics import Topics
from zforce.common.weights import load_optimizer, optimizer_tensors, to_message
from zforce.learner import ppo
from zforce.learner.elbo import backpropagate, kl_weight, objective, precision_context
from zforce.learner.intake import Booked, Intake, Ledger, VersionMap
from zforce.learner.replay import ReplayBuffer
from zforce.learner.shell import Method

log = logging.getLogger(__name__)


# ------------------------------------------------------------------------ exploration reward
@torch.no_grad()
def exploration_rewards(model: NormalisedModel, chunks: list[TrajectoryChunk], elbo_config: ElboConfig,
                        iteration: int, generator: torch.Generator | None = None,
                        scale: float = 1.0) -> list[np.ndarray]:
    """Per chunk, r_t = scale * (obs_nll_t + act_nll_t + w_kl * kl_t + beta * aux_nll_t): the
    negative regularised ELBO per step, -L_t (paper, section 3.2.2: pi_omega maximises E[-L],
    "collecting trajectories that are not likely under the model"), that is the per-step terms
    of the model's own loss (learner/elbo.py: ``objective`` at ``iteration``), each chunk run as
    a sequence from its o_0. A trajectory the model explains badly pays more.

    Chunks of one length run as one batch (unpadded), the lengths in order of first
    appearance, each batch drawing its noise from ``generator``; so for chunks of one length,
    the sum of the rewards over the batch size equals ``objective``'s ELBO + auxiliary loss for
    the same forward pass. Until 2026-12-23 the reward was the negative of that, +L: pi_omega
    was trained towards what the model already explained."""
    weight = kl_weight(elbo_config, iteration)
    device = model.obs_mean.device
    groups: dict[int, list[int]] = {}
    for i, chunk in enumerate(chunks):
        groups.setdefault(chunk.steps, []).append(i)
    out: list[np.ndarray | None] = [None] * len(chunks)
    was_training = model.training
    model.eval()
    try:
        for indices in groups.values():
            obs = torch.as_tensor(np.stack([chunks[i].obs for i in indices]), dtype=torch.float32, device=device)
            actions = torch.as_tensor(np.stack([chunks[i].actions for i in indices]), dtype=torch.float32,
                                      device=device)
            terms = model(obs, actions, generator=generator)
            per_step = terms.obs_nll + terms.act_nll + weight * terms.kl + elbo_config.aux_weight * terms.aux_nll
            rewards = (scale * per_step).float().cpu().numpy()
            for row, i in enumerate(indices):
                out[i] = rewards[row].astype(np.float32)
    finally:
        model.train(was_training)
    return out


def executed(chunk: TrajectoryChunk, low: np.ndarray, high: np.ndarray) -> TrajectoryChunk:
    """The chunk as the env ran it: its actions clipped to the box [low, high], as the env
    wrapper clips them before it steps (common/envs.py), so that the model learns p(a | h, z)
    and the effect of the actions applied, not of pi_omega's Gaussian draws beyond the box
    (mbrl.model_actions = "executed"). The same object where every action lies inside."""
    if ((chunk.actions >= low) & (chunk.actions <= high)).all():
        return chunk
    return dataclasses.replace(chunk, actions=np.clip(chunk.actions, low, high).astype(chunk.actions.dtype))


# ------------------------------------------------------------------------ the method
class MBRLMethod(Method):
    """Trains the latent model (``model`` stream) and the exploration policy pi_omega (``policy``)."""

    streams = ("model", "policy")
    checkpoint_name = "model"
    inputs = ("traj",)

    def __init__(self, config: RunConfig, run_dir: Path):
        self.config = config
        self.run_dir = Path(run_dir)
        self.device = torch.device(config.learner.device)
        # "auto": bf16 autocast where this device multiplies in bf16 natively (common/precision.py).
        self.precision = resolve_precision(config.mbrl.precision, self.device, "mbrl.precision")
        torch.manual_seed(config.seed)
        self.spec = env_spec(config.env)
        if len(self.spec.obs_shape) != 1:
            raise SystemExit("learner.method = mbrl: state observations only (env.obs = state)")
        if self.spec.discrete:
            raise SystemExit(f"learner.method = mbrl: continuous (Box) actions only; {self.spec.env_id} has "
                             f"Discrete({self.spec.act_n}) (the planners search over continuous latents and actions)")
        obs_dim, act_dim = self.spec.obs_shape[0], self.spec.act_shape[0]
        model_config = ModelConfig.from_sizes(config.model, obs_dim=obs_dim, act_dim=act_dim, kind="latent")
        self.model = NormalisedModel(model_config).to(self.device)
        self.model_optimizer = torch.optim.Adam(self.model.parameters(), lr=config.elbo.lr, fused=True)
        self.policy = make_policy(self.spec, config.ppo).to(self.device)
        self.policy_optimizer = torch.optim.Adam(self.policy.parameters(), lr=config.ppo.lr, eps=1e-5, fused=True)
        self.scaler = ppo.RewardScaler(config.ppo.gamma, config.ppo.reward_clip) if config.ppo.norm_reward else None
        self.rng = np.random.default_rng(config.seed)
        self.generator = torch.Generator(device=self.device).manual_seed(config.seed)
        # Validation, duplicate and impersonation checks and the ledger; the replay buffer is the queue.
        self.intake = Intake(self.spec, config.learner.max_policy_lag, capacity_steps=0, need_logp=False)
        self.replay = ReplayBuffer(config.mbrl.replay_steps)
        self.ppo_queue: collections.deque[TrajectoryChunk] = collections.deque()
        self.ppo_capacity = config.ppo.batch_steps * (config.learner.max_policy_lag + 2)
        self.mpc_recent: collections.deque[TrajectoryChunk] = collections.deque(maxlen=config.mbrl.starts_from_last)
        self.model_version = self.policy_version = 0
        self.model_updates = 0      # model updates (learner/updates), also the KL schedule's iteration
        self._updates_at_version = 0  # model_updates when model_version last moved
        self.ppo_updates = 0
        self.frozen = False         # normalisation fixed from the first seed_steps
        self.credit = 0.0           # model updates owed to arrived chunks
        self.behaviour_steps: collections.Counter[str] = collections.Counter()
        # Per behaviour, the arrived steps with an action outside the env's box (the env clipped it).
        self.outside_box_steps: collections.Counter[str] = collections.Counter()
        box = (np.asarray(self.spec.act_low, np.float32), np.asarray(self.spec.act_high, np.float32))
        self.box = box
        # What the model and the exploration reward see of a chunk (mbrl.model_actions); PPO
        # trains pi_omega on the chunk as recorded (its Gaussian draws and their log-probs).
        self.model_view: Callable[[TrajectoryChunk], TrajectoryChunk] = \
            (lambda chunk: executed(chunk, *box)) if config.mbrl.model_actions == "executed" else (lambda chunk: chunk)
        self.starts_published = 0
        self.starts_id = 0          # per incarnation, from 0 (protocol.Starts)
        self.last_starts: Starts | None = None
        self._starts_due = False
        self._starts_held = False   # the due message waits for the model (max_updates_owed)
        # The owed count past which each behaviour's actors wait for the model (``holds``):
        # exploration first, the planners past mbrl.mpc_hold_factor times that.
        self._hold_begins = {"explore": config.mbrl.max_updates_owed,
                             "mpc": config.mbrl.max_updates_owed * config.mbrl.mpc_hold_factor}
        self._holds = dict.fromkeys(self._hold_begins, False)
        # The most owed since this incarnation first owed no more than mbrl.max_updates_owed
        # (before: the seed phase's backlog being made); a restarted one's includes the outage's
        # chunks that Zenoh's recovery brings after its first steps.
        self.owed_max: int | None = None
        self._starts_pub = None
        self.resumed_from: int | None = None
        self.booked_before = Booked()  # what earlier incarnations booked (a restored checkpoint's)
        self.metrics: dict = {}
        self._checkpoint_due = False

    # -------------------------------------------------------------------------- intake
    @property
    def ledger(self) -> Ledger:
        return self.intake.ledger

    @property
    def done(self) -> bool:
        return self.intake.received_steps >= self.config.learner.env_steps

    @property
    def updates_per_chunk(self) -> float:
        """The replay ratio as run: model updates per chunk taken, over the whole run (both
        counts come back from the checkpoint on --resume)."""
        return self.model_updates / max(self.intake.received_chunks, 1)

    @property
    def holds(self) -> dict[str, bool]:
        """Which behaviours' actors the learner asks to wait (``learner/hold/<behaviour>`` in
        the stats, actors/hold.py), while the model trains (seeded, data in the buffer: it can
        make what it owes without new data):
        - ``explore`` from when more than mbrl.max_updates_owed model updates are owed; the
          next starts message waits with it;
        - ``mpc`` only past mbrl.mpc_hold_factor times that: the exploration actors, the bulk
          of the data, are held first, and the planners only where they alone outrun the learner;
        each until half of max_updates_owed, or less than one update, is left. The hysteresis
        lets the actors play on for a while instead of stopping at every update. A copy: the
        shell keeps what it last said to compare with."""
        return dict(self._holds)

    def _update_hold(self) -> None:
        cfg = self.config.mbrl
        can_train = self.frozen and len(self.replay) > 0
        for behaviour, begin in self._hold_begins.items():
            # Both end at one level: an MPC hold that ended above exploration's end would let the
            # planners fill the learner again before exploration is released (starved: its next
            # start states wait with it). credit >= 1: a hold never outlasts the last whole update
            # owed (0.8 owed at an end of 0.5 would hold the actors, whose next chunk is what the
            # next update needs).
            limit = cfg.max_updates_owed / 2 if self._holds[behaviour] else begin
            self._holds[behaviour] = can_train and self.credit >= 1 and self.credit > limit
        if self.owed_max is None and can_train and self.credit <= cfg.max_updates_owed:
            self.owed_max = int(self.credit)   # caught up: from here on, offer() keeps the most

    @property
    def trained(self) -> bool:
        """The model has had an update: the exploration reward exists."""
        return self.model_updates > 0

    def offer_traj(self, received: Received) -> None:
        self.offer(received.payload, key=received.key, attachment_error=received.attachment_error)

    def offer(self, payload: bytes, key: str | None = None, attachment_error: str = "") -> TrajectoryChunk | None:
        """Validate one payload; a valid chunk enters the buffer and the ledger (consumed)."""
        chunk = self.intake.validate(payload, key, attachment_error)
        if chunk is None:
            return None
        self._store(chunk, trained=False)
        self.intake.ledger.mark(chunk, "consumed")
        self.intake.counts["consumed_chunks"] += 1
        self.intake.counts["consumed_steps"] += chunk.steps
        self.behaviour_steps[chunk.behaviour] += chunk.steps
        self.outside_box_steps[chunk.behaviour] += int(
            ((chunk.actions < self.box[0]) | (chunk.actions > self.box[1])).any(axis=-1).sum())
        self.credit += self.config.mbrl.model_updates_per_chunk
        if self.owed_max is not None:
            self.owed_max = max(self.owed_max, int(self.credit))
        self._update_hold()   # a hold begins as the chunk that makes it arrives
        if chunk.behaviour == "explore":
            if chunk.logp is None:
                self.intake.counts["explore_without_logp"] += 1  # trains the model, not pi_omega
            else:
                self._queue_for_ppo(chunk)
        return chunk

    def _store(self, chunk: TrajectoryChunk, trained: bool) -> None:
        self.replay.add(self.model_view(chunk), trained=trained)
        if (chunk.behaviour == "mpc" and chunk.qpos is not None and chunk.qvel is not None
                and chunk.qpos.shape[0] == chunk.steps + 1 and chunk.qvel.shape[0] == chunk.steps + 1):
            self.mpc_recent.append(chunk)

    def _queue_for_ppo(self, chunk: TrajectoryChunk) -> bool:
        """Queue an explore chunk for PPO; False (counted) for one too stale to use."""
        if self.intake.behind(self.policy_version, chunk.policy_version) > self.config.learner.max_policy_lag:
            self.intake.counts["ppo_stale_chunks"] += 1
            return False
        self.ppo_queue.append(chunk)
        while sum(c.steps for c in self.ppo_queue) > self.ppo_capacity:
            self.ppo_queue.popleft()
            self.intake.counts["ppo_overflow_chunks"] += 1
        return True

    # -------------------------------------------------------------------------- training
    def versions(self) -> dict[str, int]:
        return {"model": self.model_version, "policy": self.policy_version}

    def weights(self, stream: str) -> Weights:
        if stream == "model":
            return to_message("model", self.model_version, self.model,
                              {**self.model.model_config, "iteration": self.model_updates})
        return to_message("policy", self.policy_version, self.policy, self.policy.model_config)

    def step(self, idle_s: float = 0.0) -> dict | None:
        if not self.frozen and self.intake.received_steps >= self.config.mbrl.seed_steps and len(self.replay):
            self._freeze_normalisation()
        did = self._owed_update()
        self._update_hold()
        if self._starts_due:
            if not self._holds["explore"]:
                self._publish_starts()
            elif not self._starts_held:
                # Exploration waits for the model: the replay ratio holds (mbrl.max_updates_owed).
                self._starts_held = True
                self.intake.counts["starts_held"] += 1
        ppo_metrics = self._ppo_update(idle_s)
        if ppo_metrics is not None:
            self.metrics.update(ppo_metrics)
            did = True
        return self.metrics if did else None

    def _owed_update(self) -> bool:
        """One model update if one is owed and the model trains (seeded, data in the buffer)."""
        if not (self.frozen and self.credit >= 1.0 and len(self.replay)):
            return False
        self.credit -= 1.0
        self.metrics.update(self._model_update())
        return True

    def _freeze_normalisation(self) -> None:
        """The model's normalisation from the data of the seed phase, fixed for the run (it
        travels in the weights' buffers)."""
        chunks, steps = [], 0
        for chunk in self.replay.chunks:  # oldest first: the first seed_steps that arrived
            if steps >= self.config.mbrl.seed_steps:
                break
            chunks.append(chunk)
            steps += chunk.steps
        obs = np.concatenate([c.obs for c in chunks]).astype(np.float64)
        actions = np.concatenate([c.actions for c in chunks]).astype(np.float64)
        self.model.set_statistics({"obs_mean": obs.mean(0), "obs_std": obs.std(0) + 1e-3,
                                   "act_mean": actions.mean(0), "act_std": actions.std(0) + 1e-3})
        self.frozen = True
        log.info("mbrl: normalisation fixed from the first %d env steps (%d chunks); the model trains",
                 sum(c.steps for c in chunks), len(chunks))

    def _model_update(self) -> dict:
        cfg = self.config.mbrl
        start = time.perf_counter()
        window = self.replay.sample(cfg.batch_size, cfg.seq_len, self.rng, cfg.fresh_fraction, cfg.replay_weighting)
        obs, actions, rewards, mask = (t.to(self.device) for t in
                                       (window.obs, window.actions, window.rewards, window.mask))
        extra = {"rewards": rewards} if self.config.model.reward_head else {}
        with precision_context(self.precision, self.device):
            out = self.model(obs, actions, generator=self.generator, mask=mask, **extra)
            elbo_loss, aux_loss, metrics = objective(out, self.config.elbo, self.model_updates, mask)
        self.model_optimizer.zero_grad(set_to_none=True)
        backpropagate(self.model, elbo_loss, aux_loss)
        metrics["grad/norm"] = float(torch.nn.utils.clip_grad_norm_(self.model.parameters(),
                                                                    self.config.elbo.grad_clip))
        self.model_optimizer.step()
        self.model_updates += 1
        if self.model_updates % cfg.publish_every == 0:
            self.model_version += 1
            self._updates_at_version = self.model_updates
        if self.model_updates == 1 or self.model_updates % cfg.starts_every == 0:
            self._starts_due = True
        if self.model_updates % self.config.learner.checkpoint_every == 0:
            self._checkpoint_due = True
        metrics.update({"time/model_update_s": time.perf_counter() - start,
                        "mbrl/fresh_windows": float(window.fresh.mean())})
        return metrics

    def _ppo_update(self, idle_s: float) -> dict | None:
        """One PPO update on the queued explore chunks, rewarded by the current model."""
        cfg = self.config.ppo
        lag = self.config.learner.max_policy_lag
        fresh = collections.deque(c for c in self.ppo_queue
                                  if self.intake.behind(self.policy_version, c.policy_version) <= lag)
        self.intake.counts["ppo_stale_chunks"] += len(self.ppo_queue) - len(fresh)
        self.ppo_queue = fresh
        queued = sum(c.steps for c in self.ppo_queue)
        if not self.trained or queued == 0 or (queued < cfg.batch_steps and idle_s < self.config.learner.idle_update_s):
            return None
        chunks, total = [], 0
        while self.ppo_queue and total < cfg.batch_steps:
            chunks.append(self.ppo_queue.popleft())
            total += chunks[-1].steps
        start = time.perf_counter()
        rewards = exploration_rewards(self.model, [self.model_view(c) for c in chunks], self.config.elbo, self.model_updates, self.generator,
                                      self.config.mbrl.reward_scale)
        rewarded = [dataclasses.replace(c, rewards=r) for c, r in zip(chunks, rewards)]
        if cfg.norm_obs:
            self.policy.update_obs_stats(torch.from_numpy(np.concatenate([c.obs for c in rewarded])))
        batch = ppo.build_batch(rewarded, self.policy, self.scaler, cfg, self.device)
        metrics = ppo.update(self.policy, self.policy_optimizer, batch, cfg, self.generator)
        lags = [self.intake.behind(self.policy_version, c.policy_version) for c in chunks]
        self.ppo_updates += 1
        self.policy_version += 1
        self.intake.counts["ppo_chunks"] += len(chunks)
        self.intake.counts["ppo_steps"] += total
        all_rewards = np.concatenate(rewards)
        metrics.update({"time/ppo_update_s": time.perf_counter() - start, "ppo/updates": self.ppo_updates,
                        "mbrl/explore_reward": float(all_rewards.mean()),
                        "lag/mean": sum(lags) / len(lags), "lag/max": max(lags)})
        return metrics

    # -------------------------------------------------------------------------- start states
    def start(self, bus: Bus, stop: StopFlag) -> None:
        self._starts_pub = bus.publisher(bus.topics.starts(), reliable=True)

    def pick_starts(self) -> Starts | None:
        """mbrl.starts_per_message random (chunk, t) of the newest MPC chunks, t a state before
        an action (never a chunk's final, possibly terminal, state); None with no MPC chunk yet."""
        if not self.mpc_recent:
            return None
        recent = list(self.mpc_recent)
        qpos, qvel, sources = [], [], []
        for _ in range(self.config.mbrl.starts_per_message):
            chunk = recent[self.rng.integers(len(recent))]
            t = int(self.rng.integers(chunk.steps))
            qpos.append(chunk.qpos[t])
            qvel.append(chunk.qvel[t])
            sources.append([chunk.actor, chunk.seq, t])
        starts = Starts(id=self.starts_id, env_id=self.spec.env_id, model_version=self.model_version,
                        qpos=np.stack(qpos).astype(np.float64), qvel=np.stack(qvel).astype(np.float64),
                        sources=sources)
        self.starts_id += 1
        return starts

    def _publish_starts(self) -> None:
        starts = self.pick_starts()
        if starts is None:
            return  # stays due: the first MPC chunk gives the next message its states
        self._starts_due = self._starts_held = False
        self.last_starts = starts
        if self._starts_pub is not None:
            self._starts_pub.put(encode(starts))
        self.starts_published += 1

    # -------------------------------------------------------------------------- checkpoints
    def checkpoint_due(self) -> bool:
        due, self._checkpoint_due = self._checkpoint_due, False
        return due

    @property
    def resolved_before(self) -> dict[str, int]:
        """Per actor, the seq through which earlier incarnations booked every chunk."""
        return self.booked_before.through()

    def booked(self) -> Booked:
        """Every chunk booked (each valid one is, on arrival), by this incarnation or the ones before it."""
        return self.booked_before.union(self.intake.ledger.booked())

    def last_seq(self) -> dict[str, int]:
        """Per actor, the seq through which every chunk is booked."""
        return self.booked().through()

    def state(self) -> tuple[dict, dict]:
        model_opt, model_groups = optimizer_tensors(self.model_optimizer)
        policy_opt, policy_groups = optimizer_tensors(self.policy_optimizer)
        meta = {
            "model_config": self.model.model_config, "policy_config": self.policy.model_config,
            "run_config": to_dict(self.config), "updates": self.model_updates, "ppo_updates": self.ppo_updates,
            "frozen": self.frozen, "credit": self.credit, "received_steps": self.intake.received_steps,
            "received_chunks": self.intake.received_chunks, "behaviour_steps": dict(self.behaviour_steps),
            "outside_box_steps": dict(self.outside_box_steps),
            "model_optimizer_groups": model_groups, "policy_optimizer_groups": policy_groups,
            **self.booked().checkpoint(), "reward_scaler": self.scaler.state() if self.scaler else None,
            # The explore chunks booked and still waiting for PPO: on --resume they queue again.
            "ppo_queue": [[c.actor, c.seq] for c in self.ppo_queue],
            "version_segments": self.intake.versions.segments, "starts_published": self.starts_published,
            "numpy_rng": self.rng.bit_generator.state,
        }
        states = {"model": self.model.state_dict(), "model_optimizer": model_opt,
                  "policy": self.policy.state_dict(), "policy_optimizer": policy_opt,
                  "rng": {"torch": self.generator.get_state()}}
        return states, meta

    def restore(self, meta: dict | None, states: dict | None, first_versions: dict[str, int]) -> None:
        # Versions never repeat (learner/shell.py): each stream goes on above every one published.
        self.model_version, self.policy_version = first_versions["model"], first_versions["policy"]
        if meta is None:
            if self.policy_version > 0:
                self.intake.versions.resume(0, self.policy_version)
            log.info("resumed with no checkpoint: initial weights as model v%d, policy v%d; "
                     "rebuilding the replay buffer from the whole log", self.model_version, self.policy_version)
            self.rebuild_from_log(Booked())
            return
        saved = json_model(meta.get("model_config"))
        if saved != json_model(self.model.model_config):
            raise SystemExit("--resume: the checkpoint holds a model of other sizes than this run's [model] "
                             f"({saved} vs {json_model(self.model.model_config)})")
        self.model.load_state_dict(states["model"])
        load_optimizer(self.model_optimizer, states.get("model_optimizer", {}), meta["model_optimizer_groups"])
        self.policy.load_state_dict(states["policy"])
        load_optimizer(self.policy_optimizer, states.get("policy_optimizer", {}), meta["policy_optimizer_groups"])
        if self.scaler is not None and meta.get("reward_scaler"):
            self.scaler.load(meta["reward_scaler"])
        if "rng" in states:
            self.generator.set_state(states["rng"]["torch"])
        if meta.get("numpy_rng"):
            self.rng.bit_generator.state = meta["numpy_rng"]
        self.model_updates, self.ppo_updates = meta["updates"], meta["ppo_updates"]
        self._updates_at_version = self.model_updates  # published from the restored weights on
        self.frozen, self.credit = meta["frozen"], meta.get("credit", 0.0)
        self.intake.received_steps = meta.get("received_steps", 0)
        self.intake.received_chunks = meta.get("received_chunks", 0)
        self.behaviour_steps = collections.Counter(meta.get("behaviour_steps", {}))
        self.outside_box_steps = collections.Counter(meta.get("outside_box_steps", {}))
        self.starts_published = meta.get("starts_published", 0)
        saved_versions = meta.get("versions", {})
        self.resumed_from = meta["version"]
        self.intake.versions = VersionMap(meta.get("version_segments"))
        self.intake.versions.resume(saved_versions.get("policy", 0), self.policy_version)
        self.booked_before = Booked.from_checkpoint(meta)
        log.info("resumed from checkpoint model v%d (%d model updates, %d PPO updates); publishing model v%d, "
                 "policy v%d", self.resumed_from, self.model_updates, self.ppo_updates, self.model_version,
                 self.policy_version)
        # The received counts are the checkpoint's: what the rebuild books below adds to them,
        # the chunks it had booked already only refill the buffer.
        self.rebuild_from_log(self.booked_before, frozenset(tuple(pair) for pair in meta.get("ppo_queue", [])))
        self.intake.resume_after(self.booked_before)  # after the rebuild, whose checks would refuse them

    def rebuild_from_log(self, booked: Booked, ppo_queued: frozenset[tuple[str, int]] = frozenset()) -> int:
        """Refill the replay buffer from the run's MCAP log (run_dir/log-*.mcap).

        Every chunk there that passes the actor checks goes into the buffer (oldest out past
        its bound); one in ``booked`` was booked by the learner before (counted trained, marked
        seen so that a live copy is a duplicate; queued for PPO again if ``ppo_queued`` has it,
        under the live rules: a stale one is counted instead), any other goes through the live
        intake: booked, and queued for PPO. A chunk of ``ppo_queued`` that the log lacks counts
        as ``ppo_unused_chunks``. Returns how many were rebuilt."""
        files = sorted(self.run_dir.glob("log-*.mcap"))
        rebuilt = recovered = found = requeued = 0
        if files:
            reader = read_log(files, topics=[Topics(self.config.name).traj()])
            for message in reader:
                header = peek(message.payload)
                if header is None or header.actor is None or header.seq is None:
                    continue  # the live intake counted this payload when it first came
                if (header.actor, header.seq) not in booked:
                    new = self.offer(message.payload, key=message.key) is not None
                    recovered += new
                    rebuilt += new
                    continue
                chunk = self._booked_before(message.payload, message.key)
                if chunk is not None:
                    self._store(chunk, trained=True)
                    rebuilt += 1
                    if (chunk.actor, chunk.seq) in ppo_queued:
                        found += 1
                        requeued += self._queue_for_ppo(chunk)
            log.info("replay buffer rebuilt from %d log file(s): %d chunks (%d new to the ledger, %d queued for "
                     "PPO again)%s", len(files), rebuilt, recovered, requeued,
                     " (a file was cut short)" if reader.truncated else "")
        self.intake.counts["replay_rebuilt_chunks"] = rebuilt
        self.intake.counts["recovered_from_log"] = recovered
        self.intake.counts["ppo_requeued_chunks"] = requeued
        if len(ppo_queued) > found:
            log.warning("%d explore chunks queued for PPO at the checkpoint are not in the log: unused",
                        len(ppo_queued) - found)
            self.intake.counts["ppo_unused_chunks"] += len(ppo_queued) - found
        return rebuilt

    def _booked_before(self, payload: bytes, key: str) -> TrajectoryChunk | None:
        """A chunk an earlier incarnation booked, checked as live data is (Intake.check) but
        not counted again; None for a payload that fails or a second copy."""
        try:
            chunk = self.intake.check(payload, key)
        except ProtocolError:
            return None  # refused and counted when it first came
        self.intake.ledger.seen.setdefault(chunk.actor, set()).add(chunk.seq)
        return chunk

    # -------------------------------------------------------------------------- reporting, stopping
    def stats(self) -> dict:
        return {
            "learner/updates": self.model_updates,
            "learner/ppo_updates": self.ppo_updates,
            **self.intake.metrics(self.config.learner.env_steps),
            **{f"mbrl/steps/{b}": n for b, n in self.behaviour_steps.items()},
            # steps whose recorded action the env clipped (mbrl.model_actions says what the model saw)
            **{f"mbrl/outside_box_steps/{b}": n for b, n in self.outside_box_steps.items()},
            "mbrl/replay_steps": self.replay.steps, "mbrl/replay_chunks": len(self.replay),
            "mbrl/replay_fresh_steps": self.replay.fresh_steps,
            "mbrl/ppo_queued_steps": sum(c.steps for c in self.ppo_queue),
            "mbrl/starts_published": self.starts_published, "mbrl/seeded": self.frozen,
            "mbrl/bf16": self.precision == "bfloat16",  # the model update's autocast (mbrl.precision)
            "mbrl/model_version": self.model_version, "mbrl/policy_version": self.policy_version,
            # The replay ratio as run: updates made per chunk taken, and those still owed.
            "mbrl/updates_owed": int(self.credit),
            "mbrl/updates_per_chunk": self.updates_per_chunk,
            # How far the hold kept it: the most owed since it first caught up (None: not yet).
            "mbrl/updates_owed_max": self.owed_max,
            **self.metrics,
        }

    def finish(self, drain: Callable[[], int]) -> None:
        drain_until_quiet(drain)  # what is still on its way: actors stop before the learner
        # Every chunk was booked on arrival; the explore chunks PPO did not get to are counted.
        self.intake.counts["ppo_unused_chunks"] += len(self.ppo_queue)
        if self.done:  # a stop before the budget does not wait: the credit is checkpointed
            self.pay_owed(self.config.mbrl.finish_updates_s)
        if self.model_updates != self._updates_at_version:
            # The final weights go out as a version of their own: the final checkpoint (named
            # by it) then holds what was published under that version.
            self.model_version += 1
            self._updates_at_version = self.model_updates
        if self.credit >= 1.0:
            log.warning("mbrl: the run ends owing %d model updates: %d made for %d chunks (%.2f a chunk; "
                        "mbrl.model_updates_per_chunk = %g)", int(self.credit), self.model_updates,
                        self.intake.received_chunks, self.updates_per_chunk, self.config.mbrl.model_updates_per_chunk)

    def pay_owed(self, seconds: float) -> int:
        """Make the model updates still owed, for up to ``seconds``; how many were made
        (``count/updates_at_finish``). The run's replay ratio then holds to its end."""
        deadline = time.monotonic() + seconds
        made = 0
        while time.monotonic() < deadline and self._owed_update():
            made += 1
        self.intake.counts["updates_at_finish"] += made
        if made:
            log.info("mbrl: %d model updates owed made before stopping (%.1f s at most)", made, seconds)
        return made

    def ledger_header(self) -> dict:
        return {"version": self.model_version, "versions": self.versions(), "updates": self.model_updates,
                "ppo_updates": self.ppo_updates, "resumed_from": self.resumed_from,
                "rejected": dict(self.intake.rejected), "counts": dict(self.intake.counts)}


def json_model(model_config: dict | None) -> dict:
    """A model config as a checkpoint's JSON holds it (tuples as lists)."""
    return json.loads(json.dumps((model_config or {}).get("model", {})))
