"""The actor role: N environments, one behaviour, chunks and episodes out, weights in.

Loop::

    build the behaviour (actors/behaviours/: it fetches the learner's latest weights if it needs any)
    every step: offer each weights message to the behaviour (checked before adoption,
    actors/adoption.py; a rejection is counted as rejected/<reason>), one batched behaviour
    call for all envs, step them, append to each env's chunk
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

import numpy as np
import torch

from zforce.actors.adoption import WeightsRejected
from zforce.actors.behaviours import make_behaviour
from zforce.common.bus import Bus, Received
from zforce.common.config import RunConfig
from zforce.common.envs import EnvPool, env_spec
from zforce.common.process import StopFlag
from zforce.common.history import ChunkHistory
from zforce.common.protocol import EpisodeSummary, ProtocolError, Stats, TrajectoryChunk, Weights, check_stats, decode, encode, is_count

log = logging.getLogger(__name__)


class ChunkBuilder:
    """Steps of one environment since its last published chunk."""

    def __init__(self, first_obs: np.ndarray, sim_state):
        self.episode = 0
        self.t0 = 0
        self.episode_return = 0.0
        self.episode_length = 0
        self.last_version = 0   # the version of the episode's last action (its chunk may be out already)
        self.start(first_obs, sim_state)

    def start(self, obs: np.ndarray, sim_state) -> None:
        self.obs = [obs.copy()]
        self.actions, self.rewards, self.logp, self.qpos, self.qvel = [], [], [], [], []
        self.versions: list[int] = []   # the weights' version of each step's action
        self.append_sim_state(sim_state)

    def append_sim_state(self, sim_state) -> None:
        """The MuJoCo (qpos, qvel) of the observation just appended, if the pool records it."""
        if sim_state is not None:
            self.qpos.append(sim_state[0])
            self.qvel.append(sim_state[1])

    def __len__(self) -> int:
        return len(self.rewards)


def weights_message(received: Received) -> Weights:
    """The weights in a received sample; ProtocolError (or WeightsRejected for a bad time-stamp
    attachment) with the reason to count otherwise."""
    if received.attachment_error:
        raise WeightsRejected(received.attachment_error, f"on {received.key}")
    message = decode(received.payload)
    if not isinstance(message, Weights):
        raise ProtocolError("wrong_kind", f"expected weights on {received.key}")
    return message


ASK_LATEST_EVERY_S = 2.0  # while waiting for new weights, how often to ask the latest queryable too


def fetch_weights(bus: Bus, timeout_s: float, name: str = "policy") -> Weights:
    """Ask the learner's queryable for the newest weights, retrying until ``timeout_s``."""
    deadline = time.monotonic() + timeout_s
    key = bus.topics.latest(name)
    while time.monotonic() < deadline:
        for reply in bus.query(key, timeout_s=1.0):
            try:
                return weights_message(reply)
            except (ProtocolError, WeightsRejected) as exc:
                log.warning("bad weights reply: %s", exc)
        time.sleep(0.2)
    raise SystemExit(f"no weights on {key} after {timeout_s:.0f} s: is the learner running "
                     f"and reachable (bus.connect)?")


class Actor:
    def __init__(self, config: RunConfig, name: str, seed: int, bus: Bus):
        self.config = config
        self.name = name
        self.bus = bus
        self.spec = env_spec(config.env)
        try:
            self.behaviour = make_behaviour(config, self.spec, seed,
                                            lambda stream: fetch_weights(bus, config.actor.weights_timeout_s, stream))
        except WeightsRejected as exc:
            raise SystemExit(f"the learner's first weights were refused ({exc}): is it another run's "
                             f"learner, or a learner of another version?") from None
        self.pool = EnvPool(config.env, seed, record_state=config.actor.record_state or self.behaviour.record_state,
                            reset_options=self.behaviour.env_options)
        self.behaviour.attach(self.pool, bus)
        stream = self.behaviour.weights_stream
        # A small ring: the newest few messages, each checked in turn (a forged or broken one
        # cannot hide the learner's next real one for long).
        self.weights_sub = None if stream is None else bus.subscribe(bus.topics.weights(stream), capacity=4, ring=True)
        self.traj_pub = bus.publisher(bus.topics.traj(name))
        # Its recent chunks by seq, for a recorder that knows which ones it lacks (common/history.py).
        self.history = ChunkHistory(config.bus.recovery_s, config.bus.history_mib << 20)
        bus.serve_many(bus.topics.history(name), self.history.replies)
        self.episode_pub = bus.publisher(bus.topics.episodes(name))
        self.stats_pub = bus.publisher(bus.topics.stats("actor", name), reliable=False)
        self.builders = [ChunkBuilder(self.pool.obs[i], self._sim_state(self.pool.sim_states, i))
                         for i in range(self.pool.num_envs)]
        self.seq = 0
        self.env_steps = 0
        self.episodes = 0
        self.returns = collections.deque(maxlen=100)
        self.adoption_latency_ms = collections.deque(maxlen=100)
        self.weight_updates = 0
        self.steps_this_version = 0
        self.rejected: collections.Counter[str] = collections.Counter()  # weights refused, by reason

    @staticmethod
    def _sim_state(sim_states, index: int):
        return None if sim_states is None else sim_states[index]

    # --------------------------------------------------------------------------- weights
    def poll_weights(self) -> None:
        if self.weights_sub is None:
            return
        if self.behaviour.poll():  # weights held until now (e.g. until every episode started)
            self.weight_updates += 1
            self.steps_this_version = 0
        for received in self.weights_sub.drain():
            self.offer_weights(received)
        # The learner's reset options (a curriculum's level) apply from each env's next episode.
        self.pool.reset_options = self.behaviour.env_options

    def offer_weights(self, received) -> None:
        """Check one weights sample and offer it to the behaviour; a refusal is counted."""
        try:
            message = weights_message(received)
            adopted = self.behaviour.offer_weights(message)
        except (ProtocolError, WeightsRejected) as exc:
            self.rejected[exc.reason] += 1
            log.warning("refused weights on %s: %s", received.key, exc)
            return
        if adopted:
            self.weight_updates += 1
            self.steps_this_version = 0
            self.adoption_latency_ms.append((time.time_ns() - message.time_ns) / 1e6)

    # --------------------------------------------------------------------------- chunks
    def publish_chunk(self, index: int, terminated: bool, truncated: bool) -> None:
        b = self.builders[index]
        steps = len(b)
        term = np.zeros(steps, bool)
        trunc = np.zeros(steps, bool)
        term[-1], trunc[-1] = terminated, truncated
        has_sim_state = len(b.qpos) == steps + 1
        chunk = TrajectoryChunk(
            actor=self.name, seq=self.seq, env_index=index, episode=b.episode, t0=b.t0,
            policy_version=min(b.versions), behaviour=self.behaviour.name, env_id=self.spec.env_id,
            obs=np.stack(b.obs), actions=np.stack(b.actions),  # float32 states or uint8 frames
            rewards=np.asarray(b.rewards, np.float32), terminated=term, truncated=trunc,
            logp=np.asarray(b.logp, np.float32) if b.logp else None,
            qpos=np.stack(b.qpos) if has_sim_state else None, qvel=np.stack(b.qvel) if has_sim_state else None,
        )
        payload = encode(chunk)
        self.history.add(self.seq, payload, self.traj_pub.put(payload))
        self.seq += 1

    def step(self) -> None:
        for index, qpos, qvel in self.behaviour.restores():
            self.restore(index, qpos, qvel)
        if not self.behaviour.ready():
            self.poll_weights()
            time.sleep(0.005)
            return
        self.poll_weights()
        obs = self.pool.obs if self.behaviour.acts_on == "obs" else self.pool.state_obs
        actions, logp = self.behaviour.act(obs)
        versions = self.behaviour.env_versions(self.pool.num_envs)   # the version that chose each action
        next_obs, rewards, terminated, truncated, final_obs = self.pool.step(actions)
        self.behaviour.observe(next_obs, terminated | truncated, rewards)
        for i, b in enumerate(self.builders):
            b.actions.append(actions[i])
            b.rewards.append(float(rewards[i]))
            if logp is not None:
                b.logp.append(float(logp[i]))
            b.versions.append(int(versions[i]))
            b.last_version = int(versions[i])
            b.obs.append(final_obs[i].copy())
            b.episode_return += float(rewards[i])
            b.episode_length += 1
            b.append_sim_state(self._sim_state(self.pool.final_sim_states, i))
            done = bool(terminated[i] or truncated[i])
            if done or len(b) >= self.config.actor.chunk_length:
                self.publish_chunk(i, bool(terminated[i]), bool(truncated[i]) and not terminated[i])
                if done:
                    self.finish_episode(i)
                    b.episode += 1
                    b.t0 = 0
                else:
                    b.t0 += len(b)
                b.start(next_obs[i], self._sim_state(self.pool.sim_states, i))
        self.env_steps += self.pool.num_envs
        self.steps_this_version += self.pool.num_envs

    def restore(self, index: int, qpos: np.ndarray, qvel: np.ndarray) -> None:
        """Start env ``index`` over from a MuJoCo state (exploration from a state an MPC actor
        visited): the steps since the last chunk go out as a chunk cut ``truncated`` (an episode
        that did not end by itself, as at a time limit), its episode is summarised, and a new
        episode begins at the restored state, t0 = 0. A state the env refuses is counted."""
        try:
            self.pool.restore(index, qpos, qvel)
        except ValueError as exc:
            self.rejected["starts_bad_state"] += 1
            log.warning("env %d: could not restore a start state: %s", index, exc)
            return
        b = self.builders[index]
        if len(b):
            self.publish_chunk(index, False, True)
        # An episode under way ends here, also one whose last chunk just went out at
        # actor.chunk_length (that chunk is not marked truncated: it was cut, and the learners
        # bootstrap it as they do a truncated one). An episode that just ended was summarised,
        # and the new one starts here instead.
        if b.episode_length:
            self.finish_episode(index)
            b.episode += 1
        b.t0 = 0
        b.start(self.pool.obs[index], self._sim_state(self.pool.sim_states, index))

    def finish_episode(self, index: int) -> None:
        b = self.builders[index]
        summary = EpisodeSummary(actor=self.name, env_index=index, episode=b.episode,
                                 episode_return=b.episode_return, length=b.episode_length,
                                 behaviour=self.behaviour.name, policy_version=b.last_version,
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
                b.start(self.pool.obs[i], self._sim_state(self.pool.sim_states, i))

    def wait_for_weights(self, stop: StopFlag) -> None:
        """On-policy pacing: cut the open chunks, then wait for a newer policy version."""
        self.cut_chunks()
        version, deadline = self.behaviour.version, time.monotonic() + self.config.actor.max_wait_s
        # Held (not yet loaded) weights end the wait too: the behaviour loads them at the next
        # episode start, which only comes by playing on.
        asked = time.monotonic()
        while (not stop and self.behaviour.version == version and time.monotonic() < deadline
               and not self.behaviour.holds_weights):
            self.poll_weights()
            if time.monotonic() - asked >= ASK_LATEST_EVERY_S:
                # A broadcast can pass by before this actor subscribed (it fetched the weights
                # just before the learner's next version went out), so ask for the newest too.
                for received in self.bus.query(self.bus.topics.latest(self.behaviour.weights_stream), timeout_s=1.0):
                    self.offer_weights(received)
                asked = time.monotonic()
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
            **{f"rejected/{reason}": count for reason, count in self.rejected.items()},
            **self.behaviour.metrics(),
        }
        self.stats_pub.put(encode(Stats(role="actor", id=self.name, metrics=metrics)))


def wait_until_recorded(bus: Bus, name: str, chunks: int, timeout_s: float) -> bool:
    """Stay on the bus, serving this actor's history, until a recorder of the run reports
    ``recorder/chunks/<name>`` >= ``chunks`` (at most ``timeout_s``; not at all when no recorder
    is alive). A recorder restarted just before the end fetches what it missed from that
    history, which would leave with the actor. True when the recorder confirmed.

    Each stats message is checked as the launcher checks stats (``check_stats``: attachment,
    key, decode, kind, the role and id of its key: the subscription is stats/recorder/**); a bad
    one, or one whose count is not a count as the launcher reads it (``is_count``), confirms
    nothing and is counted in the warning logged at the end."""
    if chunks == 0 or timeout_s <= 0 or not bus.alive(bus.topics.alive("recorder"), timeout_s=0.5):
        return chunks == 0
    subscription = bus.subscribe_dropping(bus.topics.stats("recorder"), capacity=64)
    key = f"recorder/chunks/{name}"
    deadline = time.monotonic() + timeout_s
    rejected: collections.Counter[str] = collections.Counter()
    try:
        while time.monotonic() < deadline:
            for received in subscription.drain():
                try:
                    message = check_stats(received.payload, received.key, received.attachment_error)
                except ProtocolError as exc:
                    rejected[exc.reason] += 1
                    continue
                count = message.metrics.get(key)
                if count is not None and not is_count(count):
                    rejected["bad_value"] += 1
                elif count is not None and count >= chunks:
                    return True
            time.sleep(0.02)
    finally:
        subscription.close()
        if rejected:
            log.warning("actor %s: refused %d recorder stats messages at stop (%s)", name, sum(rejected.values()),
                        ", ".join(f"{reason} {n}" for reason, n in sorted(rejected.items())))
    log.warning("actor %s: no recorder confirmed all %d chunks within %.0f s (actor.flush_timeout_s); "
                "the recorder counts what it lacks", name, chunks, timeout_s)
    return False


def check_certificate_name(config: RunConfig, name: str) -> None:
    """An ``actor-<X>`` certificate may publish only under actor name X (the router's ACL): with
    another name every chunk would be dropped at the router, so refuse to start instead."""
    role = config.bus.tls_role
    if config.bus.tls_dir and role.startswith("actor-") and role != f"actor-{name}":
        raise SystemExit(f"actor {name}: the certificate {role} may publish only as actor {role[len('actor-'):]} "
                         f"(the router's access control); use --name {role[len('actor-'):]}, or the shared "
                         f"actor certificate")


def run_actor(config: RunConfig, name: str, seed: int) -> int:
    check_certificate_name(config, name)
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
                    and actor.behaviour.paced):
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
        wait_until_recorded(bus, name, actor.seq, config.actor.flush_timeout_s)
        log.info("actor %s stopped: %d env steps, %d chunks", name, actor.env_steps, actor.seq)
        actor.pool.close()
    finally:
        bus.close()
    return 0
