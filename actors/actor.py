"""The actor role: N environments, one behaviour, chunks and episodes out, weights in.

Loop::

    fetch the latest weights (queryable), then adopt each new version as it arrives
    every step: one batched policy call for all envs, step them, append to each env's chunk
    a chunk is published when it reaches chunk_length steps or its episode ends
    stats every stats_interval_s

A chunk is stamped with the oldest policy version that chose any of its actions (weights are
adopted between steps, so a chunk can straddle an adoption); PPO's ratio uses the per-step
log-probabilities the chunk carries, so the mix is harmless. On SIGINT/SIGTERM the actor
publishes every unfinished chunk (cut, neither terminated nor truncated), a final stats message
with the number of chunks it published, and exits 0.
"""

from __future__ import annotations

import collections
import logging
import time
from pathlib import Path

import numpy as np
import torch

from zforce.common.bus import Bus
from zforce.common.config import RunConfig
from zforce.common.envs import EnvPool
from zforce.common.policy import GaussianPolicy
from zforce.common.process import StopFlag
from zforce.common.protocol import EpisodeSummary, ProtocolError, Stats, TrajectoryChunk, Weights, decode, encode
from zforce.common.weights import bytes_to_state

log = logging.getLogger(__name__)


class RandomBehaviour:
    name = "random"
    version = 0
    acts_on = "state"   # the pool's state vectors (also when chunks record pixels)

    def __init__(self, spec, seed: int):
        self.low, self.high = spec.act_low, spec.act_high
        self.rng = np.random.default_rng(seed)

    def act(self, obs: np.ndarray):
        actions = self.rng.uniform(self.low, self.high, size=(obs.shape[0], *self.low.shape)).astype(np.float32)
        return actions, None


class PPOBehaviour:
    """Gaussian MLP policy; its weights come from the learner."""

    name = "ppo"
    acts_on = "state"

    def __init__(self, weights: Weights, device: str, seed: int):
        self.device = torch.device(device)
        self.policy = GaussianPolicy.from_config(weights.config).to(self.device)
        self.generator = torch.Generator(device=self.device).manual_seed(seed)
        self.version = -1
        self.sha = ""
        self.adopt(weights)

    def adopt(self, weights: Weights) -> bool:
        """Load ``weights`` unless they are the ones held; any newer message from the learner
        wins, even with a lower version (a learner resumed from an older checkpoint)."""
        if weights.sha256 == self.sha and weights.version == self.version:
            return False
        self.policy.load_state_dict(bytes_to_state(weights.data))
        self.version, self.sha = weights.version, weights.sha256
        return True

    def act(self, obs: np.ndarray):
        actions, logp = self.policy.act(obs, self.generator)
        return actions.astype(np.float32), logp.astype(np.float32)


class ExpertBehaviour(PPOBehaviour):
    """A trained PPO policy loaded from a checkpoint, fixed for the actor's life (experts for
    imitation datasets). Stamps its chunks with the checkpoint's version."""

    name = "expert"

    def __init__(self, checkpoint: str, device: str, seed: int, deterministic: bool):
        from zforce.common.weights import load_checkpoint

        meta, states = load_checkpoint(Path(checkpoint), "policy")
        self.device = torch.device(device)
        self.policy = GaussianPolicy.from_config(meta["model_config"]).to(self.device)
        self.policy.load_state_dict(states["policy"])
        self.generator = torch.Generator(device=self.device).manual_seed(seed)
        self.version, self.sha = meta["version"], meta["sha256"]
        self.deterministic = deterministic

    def act(self, obs: np.ndarray):
        actions, logp = self.policy.act(obs, self.generator, deterministic=self.deterministic)
        return actions.astype(np.float32), logp.astype(np.float32)


class ChunkBuilder:
    """Steps of one environment since its last published chunk."""

    def __init__(self, first_obs: np.ndarray, state):
        self.episode = 0
        self.t0 = 0
        self.episode_return = 0.0
        self.episode_length = 0
        self.start(first_obs, state)

    def start(self, obs: np.ndarray, state) -> None:
        self.obs = [obs.copy()]
        self.actions, self.rewards, self.logp, self.qpos, self.qvel = [], [], [], [], []
        self.versions: list[int] = []
        self.append_state(state)

    def append_state(self, state) -> None:
        if state is not None:
            self.qpos.append(state[0])
            self.qvel.append(state[1])

    def __len__(self) -> int:
        return len(self.rewards)


def fetch_weights(bus: Bus, timeout_s: float, name: str = "policy") -> Weights:
    """Ask the learner's queryable for the newest weights, retrying until ``timeout_s``."""
    deadline = time.monotonic() + timeout_s
    key = bus.topics.latest(name)
    while time.monotonic() < deadline:
        for reply in bus.query(key, timeout_s=1.0):
            try:
                message = decode(reply.payload)
            except ProtocolError as exc:
                log.warning("bad weights reply: %s", exc)
                continue
            if isinstance(message, Weights):
                return message
        time.sleep(0.2)
    raise SystemExit(f"no weights on {key} after {timeout_s:.0f} s: is the learner running "
                     f"and reachable (bus.connect)?")


class Actor:
    def __init__(self, config: RunConfig, name: str, seed: int, bus: Bus):
        self.config = config
        self.name = name
        self.bus = bus
        self.pool = EnvPool(config.env, seed, record_state=config.actor.record_state)
        self.spec = self.pool.spec
        if config.actor.behaviour == "random":
            self.behaviour = RandomBehaviour(self.spec, seed)
            self.weights_sub = None
        elif config.actor.behaviour == "imitate":
            from zforce.actors.imitation import ImitationBehaviour

            self.behaviour = ImitationBehaviour(fetch_weights(bus, config.actor.weights_timeout_s, "model"),
                                                config.actor.device, seed)
            trained_on = tuple(self.behaviour.model.model.config.obs_shape)
            if trained_on != tuple(self.spec.obs_shape):
                raise SystemExit(f"the learner's model takes observations of shape {trained_on}, but this "
                                 f"actor's env gives {tuple(self.spec.obs_shape)} (env.obs / env.image_size)")
            self.weights_sub = bus.subscribe(bus.topics.weights("model"), capacity=1, ring=True)
        elif config.actor.behaviour == "expert":
            self.behaviour = ExpertBehaviour(config.actor.expert, config.actor.device, seed,
                                             config.actor.deterministic)
            self.weights_sub = None
        else:
            self.behaviour = PPOBehaviour(fetch_weights(bus, config.actor.weights_timeout_s),
                                          config.actor.device, seed)
            self.weights_sub = bus.subscribe(bus.topics.weights("policy"), capacity=1, ring=True)
        self.traj_pub = bus.publisher(bus.topics.traj(name))
        self.episode_pub = bus.publisher(bus.topics.episodes(name))
        self.stats_pub = bus.publisher(bus.topics.stats("actor", name), reliable=False)
        self.builders = [ChunkBuilder(self.pool.obs[i], self._state(self.pool.states, i))
                         for i in range(self.pool.num_envs)]
        self.seq = 0
        self.env_steps = 0
        self.episodes = 0
        self.returns = collections.deque(maxlen=100)
        self.adoption_latency_ms = collections.deque(maxlen=100)
        self.weight_updates = 0
        self.steps_this_version = 0

    @staticmethod
    def _state(states, index: int):
        return None if states is None else states[index]

    # --------------------------------------------------------------------------- weights
    def poll_weights(self) -> None:
        if self.weights_sub is None:
            return
        apply_pending = getattr(self.behaviour, "apply_pending", None)
        if apply_pending is not None and apply_pending():  # weights held until an episode start
            self.weight_updates += 1
            self.steps_this_version = 0
        received = self.weights_sub.try_recv()
        if received is None:
            return
        try:
            message = decode(received.payload)
            if not isinstance(message, Weights):
                raise ProtocolError("wrong_kind", "expected weights")
            if self.behaviour.adopt(message):
                self.weight_updates += 1
                self.steps_this_version = 0
                self.adoption_latency_ms.append((time.time_ns() - message.time_ns) / 1e6)
        except (ProtocolError, RuntimeError, KeyError, ValueError) as exc:
            log.warning("ignored weights message: %s", exc)

    # --------------------------------------------------------------------------- chunks
    def publish_chunk(self, index: int, terminated: bool, truncated: bool) -> None:
        b = self.builders[index]
        steps = len(b)
        term = np.zeros(steps, bool)
        trunc = np.zeros(steps, bool)
        term[-1], trunc[-1] = terminated, truncated
        has_state = len(b.qpos) == steps + 1
        chunk = TrajectoryChunk(
            actor=self.name, seq=self.seq, env_index=index, episode=b.episode, t0=b.t0,
            policy_version=min(b.versions), behaviour=self.behaviour.name, env_id=self.spec.env_id,
            obs=np.stack(b.obs), actions=np.stack(b.actions),  # float32 states or uint8 frames
            rewards=np.asarray(b.rewards, np.float32), terminated=term, truncated=trunc,
            logp=np.asarray(b.logp, np.float32) if b.logp else None,
            qpos=np.stack(b.qpos) if has_state else None, qvel=np.stack(b.qvel) if has_state else None,
        )
        self.traj_pub.put(encode(chunk))
        self.seq += 1

    def step(self) -> None:
        self.poll_weights()
        obs = self.pool.obs if self.behaviour.acts_on == "obs" else self.pool.state_obs
        actions, logp = self.behaviour.act(obs)
        next_obs, rewards, terminated, truncated, final_obs = self.pool.step(actions)
        if hasattr(self.behaviour, "observe"):  # recurrent behaviours update their state
            self.behaviour.observe(next_obs, terminated | truncated)
        version = self.behaviour.version
        for i, b in enumerate(self.builders):
            b.actions.append(actions[i])
            b.rewards.append(float(rewards[i]))
            if logp is not None:
                b.logp.append(float(logp[i]))
            b.versions.append(version)
            b.obs.append(final_obs[i].copy())
            b.episode_return += float(rewards[i])
            b.episode_length += 1
            b.append_state(self._state(self.pool.final_states, i))
            done = bool(terminated[i] or truncated[i])
            if done or len(b) >= self.config.actor.chunk_length:
                self.publish_chunk(i, bool(terminated[i]), bool(truncated[i]) and not terminated[i])
                if done:
                    self.finish_episode(i)
                    b.episode += 1
                    b.t0 = 0
                else:
                    b.t0 += len(b)
                b.start(next_obs[i], self._state(self.pool.states, i))
        self.env_steps += self.pool.num_envs
        self.steps_this_version += self.pool.num_envs

    def finish_episode(self, index: int) -> None:
        b = self.builders[index]
        summary = EpisodeSummary(actor=self.name, env_index=index, episode=b.episode,
                                 episode_return=b.episode_return, length=b.episode_length,
                                 behaviour=self.behaviour.name, policy_version=self.behaviour.version,
                                 env_id=self.spec.env_id)
        self.episode_pub.put(encode(summary))
        self.returns.append(b.episode_return)
        self.episodes += 1
        b.episode_return, b.episode_length = 0.0, 0

    def cut_chunks(self) -> None:
        """Publish every unfinished chunk (neither terminated nor truncated); the episodes go on
        in new chunks from the current observation."""
        for i, b in enumerate(self.builders):
            if len(b):
                self.publish_chunk(i, False, False)
                b.t0 += len(b)
                b.start(self.pool.obs[i], self._state(self.pool.states, i))

    def wait_for_weights(self, stop: StopFlag) -> None:
        """On-policy pacing: cut the open chunks, then wait for a newer policy version."""
        self.cut_chunks()
        version, deadline = self.behaviour.version, time.monotonic() + self.config.actor.max_wait_s
        # Held (not yet loaded) weights end the wait too: the behaviour loads them at the next
        # episode start, which only comes by playing on.
        while (not stop and self.behaviour.version == version and time.monotonic() < deadline
               and getattr(self.behaviour, "pending", None) is None):
            self.poll_weights()
            time.sleep(0.0005)
        self.steps_this_version = 0

    def stats(self, rate: float, final: bool = False) -> None:
        latency = sorted(self.adoption_latency_ms)
        metrics = {
            "actor/env_steps": self.env_steps, "actor/episodes": self.episodes,
            "actor/chunks_published": self.seq, "actor/policy_version": self.behaviour.version,
            "actor/weight_updates": self.weight_updates, "rate/env_steps_per_s": rate,
            "actor/final": final,
            "episode/return_mean100": float(np.mean(self.returns)) if self.returns else None,
            "weights/adoption_ms_p50": latency[len(latency) // 2] if latency else None,
        }
        self.stats_pub.put(encode(Stats(role="actor", id=self.name, metrics=metrics)))


def run_actor(config: RunConfig, name: str, seed: int) -> int:
    torch.set_num_threads(config.actor.torch_threads)
    stop = StopFlag()
    bus = Bus(config.bus, config.name)
    try:
        bus.token(bus.topics.alive("actor", name))
        actor = Actor(config, name, seed, bus)
        log.info("actor %s up: %d x %s, behaviour %s, policy version %d", name, actor.pool.num_envs,
                 config.env.id, actor.behaviour.name, actor.behaviour.version)
        last_stats, last_steps = time.monotonic(), 0
        while not stop:
            actor.step()
            if config.actor.max_env_steps and actor.env_steps >= config.actor.max_env_steps:
                break
            if config.actor.max_episodes and actor.episodes >= config.actor.max_episodes:
                break
            pace = config.actor.steps_per_version
            if (pace and actor.weights_sub is not None and actor.steps_this_version >= pace
                    and getattr(actor.behaviour, "paced", True)):
                actor.wait_for_weights(stop)
            now = time.monotonic()
            if now - last_stats >= config.actor.stats_interval_s:
                actor.stats((actor.env_steps - last_steps) / (now - last_stats))
                last_stats, last_steps = now, actor.env_steps
        actor.cut_chunks()
        actor.stats(0.0, final=True)
        # The final stats message tells how many chunks this incarnation published; stats go
        # out with DROP, so send it twice a moment apart.
        time.sleep(0.05)
        actor.stats(0.0, final=True)
        log.info("actor %s stopped: %d env steps, %d chunks", name, actor.env_steps, actor.seq)
        actor.pool.close()
    finally:
        bus.close()
    return 0
