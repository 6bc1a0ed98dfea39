"""Exploration from MPC states: the starts message, restoring a recorded state, the explore
behaviour's segments and its checks at the edge, the actor's chunks around a restore."""

from __future__ import annotations

import msgpack
import numpy as np
import pytest

from zforce.actors.behaviours.explore import ExploreBehaviour
from zforce.actors.behaviours.policy import PolicyBehaviour
from zforce.common.bus import Received
from zforce.common.config import EnvConfig
from zforce.common.envs import EnvPool
from zforce.common.policy import GaussianPolicy
from zforce.common.protocol import ProtocolError, Starts, Stats, decode, encode
from zforce.common.topics import Topics


def starts(count: int = 3, nq: int = 4, nv: int = 4, env_id: str = "Reacher-v5", id: int = 0) -> Starts:
    rng = np.random.default_rng(id)
    return Starts(id=id, env_id=env_id, model_version=1, qpos=rng.normal(size=(count, nq)),
                  qvel=rng.normal(size=(count, nv)), sources=[["a0.0", s, 2] for s in range(count)])


def test_starts_round_trip_and_every_malformed_one_is_refused():
    message = starts()
    back = decode(encode(message))
    assert isinstance(back, Starts) and back.sources == message.sources
    np.testing.assert_array_equal(back.qpos, message.qpos)
    body = msgpack.unpackb(encode(message))

    def refused(**change) -> str:
        bad = dict(body, **change)
        with pytest.raises(ProtocolError) as info:
            decode(msgpack.packb(bad, use_bin_type=True))
        return info.value.reason

    other = starts(count=2)
    assert refused(qpos=msgpack.unpackb(encode(other))["qpos"]) == "bad_shape"   # 2 qpos, 3 qvel
    assert refused(sources=[["a0.0", 1, 2]] * 2) == "bad_shape"
    assert refused(sources=[["a0.0", -1, 2]] * 3) == "bad_field"
    assert refused(sources=[["a0.0", 1]] * 3) == "bad_field"
    nan = message.qvel.copy()
    nan[0, 0] = np.nan
    with_nan = Starts(**{**message.__dict__, "qvel": nan})
    assert refused(qvel=msgpack.unpackb(encode(with_nan))["qvel"]) == "nonfinite_qvel"
    assert refused(model_version=-1) == "bad_field"
    del body["env_id"]
    with pytest.raises(ProtocolError):
        decode(msgpack.packb(body, use_bin_type=True))


@pytest.mark.parametrize("env_id", ["Reacher-v5", "HalfCheetah-v5", "zforce/WheeledGoals-v0"])
def test_restoring_a_recorded_state_reproduces_the_recorded_next_observations(env_id):
    pool = EnvPool(EnvConfig(id=env_id, num_envs=1), 0, record_state=True)
    rng = np.random.default_rng(0)
    recorded = []
    for _ in range(40):
        action = rng.uniform(-1, 1, (1, *pool.spec.act_shape)).astype(np.float32)
        qpos, qvel = pool.sim_states[0]
        pool.step(action)
        recorded.append((qpos.copy(), qvel.copy(), action, pool.obs[0].copy()))
    other = EnvPool(EnvConfig(id=env_id, num_envs=1), 123, record_state=True)
    qpos, qvel, _, _ = recorded[15]
    other.restore(0, qpos, qvel)
    np.testing.assert_array_equal(other.sim_states[0][0], qpos)
    for qpos, qvel, action, next_obs in recorded[15:]:
        other.step(action)
        np.testing.assert_allclose(other.obs[0], next_obs, atol=1e-9)
    with pytest.raises(ValueError, match="nq"):
        other.restore(0, qpos[:-1], qvel)


class FakeSubscription:
    def __init__(self):
        self.items = []

    def drain(self, limit=None):
        items, self.items = self.items, []
        return items


class FakeBus:
    topics = Topics("t")

    def __init__(self):
        self.subscription = FakeSubscription()

    def subscribe(self, key, capacity, ring=False, recover=False):
        assert key == self.topics.starts()
        return self.subscription


def received(payload: bytes, attachment_error: str = "") -> Received:
    return Received(Topics("t").starts(), payload, 1, 1, attachment_error)


def explore(pool: EnvPool, explore_len: int = 5) -> tuple[ExploreBehaviour, FakeBus]:
    policy = GaussianPolicy(pool.spec.state_shape[0], pool.spec.act_shape[0], [16])
    behaviour = ExploreBehaviour(PolicyBehaviour("ppo", policy, 0, False, "policy"), explore_len, seed=0)
    bus = FakeBus()
    behaviour.attach(pool, bus)
    return behaviour, bus


def test_explore_plays_its_own_episodes_until_starts_come_then_segments_of_explore_len():
    pool = EnvPool(EnvConfig(id="Reacher-v5", num_envs=2), 0, record_state=True)
    behaviour, bus = explore(pool, explore_len=5)
    done = np.zeros(2, bool)
    for _ in range(7):
        behaviour.observe(pool.obs, done, np.zeros(2))
        assert behaviour.restores() == []  # no starts message yet: plain episodes
    model = pool.envs[0].unwrapped.model
    message = starts(count=6, nq=model.nq, nv=model.nv)
    bus.subscription.items.append(received(encode(message)))
    first = behaviour.restores()  # both envs are past explore_len steps: both start over now
    assert [i for i, _, _ in first] == [0, 1] and behaviour.ready()
    used = [tuple(qpos) for _, qpos, _ in first]
    for step in range(1, 11):
        behaviour.observe(pool.obs, done, np.zeros(2))
        restored = behaviour.restores()
        assert (len(restored) == 2) == (step % 5 == 0), step  # exactly every explore_len steps
        used += [tuple(qpos) for _, qpos, _ in restored]
    assert sorted(used) == sorted(tuple(q) for q in message.qpos)  # each state once
    for _ in range(5):
        behaviour.observe(pool.obs, done, np.zeros(2))
    assert behaviour.restores() == [] and not behaviour.ready()   # none left: wait for the next
    bus.subscription.items.append(received(encode(starts(count=1, nq=model.nq, nv=model.nv, id=1))))
    assert len(behaviour.restores()) == 1 and not behaviour.ready()  # one state for two envs
    bus.subscription.items.append(received(encode(starts(count=3, nq=model.nq, nv=model.nv, id=2))))
    assert len(behaviour.restores()) == 1 and behaviour.ready()
    assert behaviour.metrics()["explore/restores"] == 8


def test_explore_refuses_bad_starts_and_keeps_the_good_one():
    pool = EnvPool(EnvConfig(id="Reacher-v5", num_envs=1), 0, record_state=True)
    behaviour, bus = explore(pool, explore_len=1)
    nq, nv = pool.envs[0].unwrapped.model.nq, pool.envs[0].unwrapped.model.nv
    good = starts(count=2, nq=nq, nv=nv, id=7)
    bus.subscription.items += [
        received(encode(good)),
        received(encode(starts(nq=nq, nv=nv, env_id="HalfCheetah-v5"))),   # another env's states
        received(encode(starts(nq=nq + 1, nv=nv))),                          # wrong sizes
        received(encode(Stats(role="learner", id="0", metrics={}))),         # wrong kind
        received(encode(Starts(**{**good.__dict__, "qvel": good.qvel * 1e30}))),  # no simulation visits it
        received(b"\x00garbage"),
        received(encode(good), attachment_error="bad_attachment"),
    ]
    behaviour.observe(pool.obs, np.zeros(1, bool), np.zeros(1))
    restored = behaviour.restores()
    assert len(restored) == 1 and tuple(restored[0][1]) in {tuple(q) for q in good.qpos}
    # a refused message never replaced the good one: its other state is still there to use
    behaviour.observe(pool.obs, np.zeros(1, bool), np.zeros(1))
    assert len(behaviour.restores()) == 1
    metrics = behaviour.metrics()
    assert metrics["explore/starts_id"] == 7 and metrics["explore/starts_messages"] == 1
    assert metrics["rejected/starts_wrong_env"] == 1 and metrics["rejected/starts_bad_shape"] == 1
    assert metrics["rejected/starts_wrong_kind"] == 1 and metrics["rejected/starts_malformed"] == 1
    assert metrics["rejected/starts_bad_attachment"] == 1 and metrics["rejected/starts_out_of_range"] == 1


def test_explore_waits_for_starts_once_it_played_its_seed_share():
    pool = EnvPool(EnvConfig(id="Reacher-v5", num_envs=2), 0, record_state=True)
    policy = GaussianPolicy(pool.spec.state_shape[0], pool.spec.act_shape[0], [16])
    behaviour = ExploreBehaviour(PolicyBehaviour("ppo", policy, 0, False, "policy"), 5, seed=0, seed_steps=6)
    bus = FakeBus()
    behaviour.attach(pool, bus)
    for _ in range(3):
        assert behaviour.ready()
        behaviour.observe(pool.obs, np.zeros(2, bool), np.zeros(2))
    assert not behaviour.ready()   # 6 plain steps played: wait for the learner's start states
    model = pool.envs[0].unwrapped.model
    bus.subscription.items.append(received(encode(starts(nq=model.nq, nv=model.nv))))
    assert len(behaviour.restores()) == 0 and behaviour.ready()  # segments of 3 < 5 steps: not yet


# ------------------------------------------------------------------------ the actor around a restore
@pytest.mark.parametrize("seed_steps_per_env", [75, 72])   # a multiple of chunk_length (25), and not
def test_a_restore_begins_a_new_episode_also_right_after_a_chunk_boundary(seed_steps_per_env):
    """When the seed share ends on a chunk boundary the open chunk is empty at the restore; the
    episode under way must still end there: no two chunks of one (env, episode, t0), and its
    summary counts its own steps only."""
    from zforce.actors.actor import Actor
    from zforce.common.envs import env_spec
    from zforce.common.policy import make_policy
    from zforce.common.weights import to_message
    from zforce.deploy.configs import load
    from tests.helpers import ActorBus

    config = load("debug-mbrl", ["actor.behaviour=explore", f"mbrl.seed_steps={2 * seed_steps_per_env}",
                                 "mbrl.explore_len=10"])
    spec = env_spec(config.env)
    policy = make_policy(spec, config.ppo)
    bus = ActorBus(to_message("policy", 0, policy, policy.model_config))
    actor = Actor(config, "a1.0", seed=1, bus=bus)
    for _ in range(200):
        if not actor.behaviour.ready():
            break
        actor.step()
    assert actor.env_steps == 2 * seed_steps_per_env and not actor.behaviour.ready()   # waits for starts
    env = actor.pool.envs[0].unwrapped
    rng = np.random.default_rng(0)
    states = Starts(id=0, env_id=spec.env_id, model_version=1,
                    qpos=np.stack([env.init_qpos + 0.01 * rng.normal(size=env.model.nq) for _ in range(4)]),
                    qvel=np.stack([env.init_qvel + 0.01 * rng.normal(size=env.model.nv) for _ in range(4)]),
                    sources=[["a0.0", s, 0] for s in range(4)])
    bus.subscriptions[bus.topics.starts()].queue.append(Received(bus.topics.starts(), encode(states), 1, 1))
    for _ in range(25):
        actor.step()
    chunks = [decode(p) for p in bus.sent[bus.topics.traj("a1.0")]]
    keys = [(c.env_index, c.episode, c.t0) for c in chunks]
    assert len(keys) == len(set(keys)), keys
    summaries = {(e.env_index, e.episode): e.length for e in map(decode, bus.sent[bus.topics.episodes("a1.0")])}
    length = actor.pool.envs[0].spec.max_episode_steps   # Reacher-v5: 50
    for index in range(2):
        assert summaries[(index, 0)] == length
        assert summaries[(index, 1)] == seed_steps_per_env - length   # the seed episode ends at the restore
        segment = [c for c in chunks if c.env_index == index and c.episode == 2]
        assert segment and segment[0].t0 == 0 and sum(c.steps for c in segment) >= 10   # its own episode


def test_correlated_exploration_noise_is_ar1_fresh_at_each_restore_and_episode_and_logp_is_the_gaussians():
    """mbrl.explore_noise_correlation = rho: eps_t = rho eps_{t-1} + sqrt(1 - rho^2) xi_t per env
    and action dimension, each eps_t N(0, 1); a restored env and an env whose episode ended
    draw afresh; the recorded log pi is the policy's own for the action taken."""
    import torch

    pool = EnvPool(EnvConfig(id="Reacher-v5", num_envs=2), 0, record_state=True)
    policy = GaussianPolicy(pool.spec.state_shape[0], pool.spec.act_shape[0], [16], init_log_std=-0.5)
    rho = 0.9
    behaviour = ExploreBehaviour(PolicyBehaviour("ppo", policy, 0, False, "policy"), 5, seed=0,
                                 noise_correlation=rho)
    behaviour.attach(pool, FakeBus())
    obs = np.zeros((2, pool.spec.state_shape[0]), np.float32)
    mean, std = (t.detach().numpy() for t in (policy.distribution(torch.as_tensor(obs)).mean, policy.log_std.exp()))
    done = np.zeros(2, bool)
    noise = []
    for _ in range(4000):
        actions, logp = behaviour.act(obs)
        eps = (actions - mean) / std
        noise.append(eps)
        logp_pi, _, _ = policy.evaluate(torch.as_tensor(obs), torch.as_tensor(actions))
        np.testing.assert_allclose(logp, logp_pi.detach().numpy(), rtol=1e-5, atol=1e-5)
        behaviour.observe(obs, done, np.zeros(2))
    noise = np.stack(noise)                                          # (steps, envs, A)
    lag1 = np.corrcoef(noise[:-1].reshape(-1), noise[1:].reshape(-1))[0, 1]
    assert abs(lag1 - rho) < 0.03 and abs(noise.std() - 1) < 0.1, (lag1, noise.std())
    # Residuals of the AR(1) recursion are sqrt(1 - rho^2) x N(0, 1), independent of eps_{t-1}.
    residual = noise[1:] - rho * noise[:-1]
    np.testing.assert_allclose(residual.std(), np.sqrt(1 - rho ** 2), rtol=0.05)
    # An episode end marks its env (a restore does too: the next test); a marked env's next draw
    # no longer follows rho x its last one, and the unmarked one's still does.
    behaviour.observe(obs, np.array([True, False]), np.zeros(2))
    assert behaviour.fresh.tolist() == [True, False]
    pairs = []
    for _ in range(400):
        last = behaviour.noise.clone()
        behaviour.fresh[0] = True
        behaviour.act(obs)
        pairs.append((last.numpy(), behaviour.noise.numpy()))
    a, b = (np.stack(x) for x in zip(*pairs))                     # (400, envs, A)
    assert abs(np.corrcoef(a[:, 1].reshape(-1), b[:, 1].reshape(-1))[0, 1] - rho) < 0.06
    a, b = a[:, 0].reshape(-1), b[:, 0].reshape(-1)
    assert abs(np.corrcoef(a, b)[0, 1]) < 0.1
    pool.close()


def test_a_restore_marks_the_env_for_fresh_noise():
    pool = EnvPool(EnvConfig(id="Reacher-v5", num_envs=2), 0, record_state=True)
    policy = GaussianPolicy(pool.spec.state_shape[0], pool.spec.act_shape[0], [16])
    behaviour = ExploreBehaviour(PolicyBehaviour("ppo", policy, 0, False, "policy"), 3, seed=0,
                                 noise_correlation=0.5)
    bus = FakeBus()
    behaviour.attach(pool, bus)
    behaviour.act(pool.obs)
    assert not behaviour.fresh.any()
    model = pool.envs[0].unwrapped.model
    bus.subscription.items.append(received(encode(starts(count=1, nq=model.nq, nv=model.nv))))
    for _ in range(3):
        behaviour.observe(pool.obs, np.zeros(2, bool), np.zeros(2))
    restored = behaviour.restores()
    assert len(restored) == 1 and behaviour.fresh[restored[0][0]] and not behaviour.fresh[1 - restored[0][0]]
    pool.close()


def test_iid_exploration_draws_as_the_ppo_behaviour_does_and_bad_correlations_are_refused():
    from zforce.common.config import ConfigError, MbrlConfig

    pool = EnvPool(EnvConfig(id="Reacher-v5", num_envs=2), 0)
    policy = GaussianPolicy(pool.spec.state_shape[0], pool.spec.act_shape[0], [16])
    iid = ExploreBehaviour(PolicyBehaviour("ppo", policy, 0, False, "policy"), 5, seed=0)
    plain = PolicyBehaviour("ppo", policy, 0, False, "policy")
    for _ in range(3):
        np.testing.assert_array_equal(iid.act(pool.obs)[0], plain.act(pool.obs)[0])
    for bad in (-0.1, 1.0, 2.0):
        with pytest.raises(ConfigError, match="explore_noise_correlation"):
            MbrlConfig(explore_noise_correlation=bad)
    pool.close()


def test_the_explore_factory_passes_the_configured_noise_correlation():
    from zforce.actors.behaviours import make_behaviour
    from zforce.common.config import resolve
    from zforce.common.envs import env_spec
    from zforce.common.weights import to_message

    cfg = resolve({"env": {"id": "Reacher-v5"}}, ["actor.behaviour=\"explore\"", "mbrl.explore_noise_correlation=0.8"])
    spec = env_spec(cfg.env)
    policy = GaussianPolicy(spec.state_shape[0], spec.act_shape[0], [8])
    behaviour = make_behaviour(cfg, spec, 0, fetch=lambda stream: to_message(stream, 0, policy, policy.model_config))
    assert isinstance(behaviour, ExploreBehaviour) and behaviour.rho == 0.8
