"""Discrete actions end to end in-process: the wire protocol's checks, the categorical PPO policy
(and that PPO with it learns a tiny grid task), the categorical action decoder of the latent
model and the baselines, datasets and the normalised model with integer actions."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch

from zforce.common.config import EnvConfig, ModelSizes, PPOConfig
from zforce.common.envs import EnvPool, env_spec
from zforce.common.imitation import Dataset, Episode, NormalisedModel
from zforce.common.model import CategoricalActions, ModelConfig
from zforce.common.policy import CategoricalPolicy, make_policy, policy_from_config
from zforce.common.protocol import (ProtocolError, TrajectoryChunk, check_chunk_against_space, decode, encode,
                                    pack_array)
from zforce.learner import ppo
from zforce.learner.intake import Intake

import msgpack


# ------------------------------------------------------------------------ a tiny grid task
class Corridor(gym.Env):
    """A 4x4 grid: start in one corner, reward 1 and the end on reaching the opposite one; the
    observation is the one-hot cell; actions up, down, left, right; 16 steps at most."""

    def __init__(self):
        self.observation_space = gym.spaces.Box(0, 1, (16,), np.float32)
        self.action_space = gym.spaces.Discrete(4)
        self.moves = [(0, -1), (0, 1), (-1, 0), (1, 0)]

    def _obs(self):
        obs = np.zeros(16, np.float32)
        obs[self.y * 4 + self.x] = 1
        return obs

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.x = self.y = self.t = 0
        return self._obs(), {}

    def step(self, action):
        dx, dy = self.moves[int(action)]
        self.x, self.y = min(3, max(0, self.x + dx)), min(3, max(0, self.y + dy))
        self.t += 1
        done = self.x == 3 and self.y == 3
        return self._obs(), float(done), done, self.t >= 16 and not done, {}


gym.register("zforce-test/Corridor-v0", entry_point=Corridor)
CORRIDOR = EnvConfig(id="zforce-test/Corridor-v0", num_envs=8)


def chunk(actions, **fields) -> TrajectoryChunk:
    steps = len(actions)
    values = dict(actor="a0.0", seq=0, env_index=0, episode=0, t0=0, policy_version=0, behaviour="ppo",
                  env_id="zforce-test/Corridor-v0", obs=np.zeros((steps + 1, 16), np.float32),
                  actions=np.asarray(actions), rewards=np.zeros(steps, np.float32),
                  terminated=np.zeros(steps, bool), truncated=np.zeros(steps, bool),
                  logp=np.zeros(steps, np.float32))
    values.update(fields)
    return TrajectoryChunk(**values)


# ------------------------------------------------------------------------ protocol
def test_integer_actions_round_trip_and_fit_a_discrete_space():
    sent = chunk(np.array([0, 3, 1, 2], np.int64))
    got = decode(encode(sent))
    assert got.actions.dtype == np.int64 and got.actions.tolist() == [0, 3, 1, 2]
    check_chunk_against_space(got, (16,), (), act_n=4)


@pytest.mark.parametrize("actions,reason", [
    (np.array([0, 4, 1], np.int64), "action_out_of_range"),
    (np.array([0, -1, 1], np.int64), "action_out_of_range"),
    (np.array([0, 1, 1], np.int32) * 9, "action_out_of_range"),
    (np.array([0.0, 1.0, 2.0], np.float32), "wrong_action_dtype"),   # not integers
    (np.array([0.5, 1.0, 2.0], np.float64), "wrong_action_dtype"),
])
def test_discrete_receiver_refuses_out_of_range_and_non_integer_actions(actions, reason):
    got = decode(encode(chunk(actions)))
    with pytest.raises(ProtocolError) as caught:
        check_chunk_against_space(got, (16,), (), act_n=4)
    assert caught.value.reason == reason


def test_box_receiver_refuses_integer_actions_and_decode_refuses_integer_vectors():
    got = decode(encode(chunk(np.array([1, 2], np.int64))))
    with pytest.raises(ProtocolError) as caught:
        check_chunk_against_space(got, (16,), (), act_n=0)
    assert caught.value.reason == "wrong_action_dtype"
    # 2-D integer actions are no Discrete space's: refused at decoding already
    body = msgpack.unpackb(encode(chunk(np.array([1, 2], np.int64))), raw=False)
    body["actions"] = pack_array(np.zeros((2, 3), np.int64))
    with pytest.raises(ProtocolError) as caught:
        decode(msgpack.packb(body, use_bin_type=True))
    assert caught.value.reason == "wrong_dtype"


def test_learner_intake_counts_out_of_range_actions_and_takes_good_ones():
    intake = Intake(env_spec(CORRIDOR), max_policy_lag=2, capacity_steps=1000, need_logp=True)
    key = "zforce/run/traj/a0.0"
    intake.offer(encode(chunk(np.array([0, 7, 1], np.int64))), 0, key=key)
    intake.offer(encode(chunk(np.array([0.0, 1.0, 2.0], np.float32), seq=1)), 0, key=key)
    assert intake.offer(encode(chunk(np.array([0, 3, 1], np.int64), seq=2)), 0, key=key) is not None
    assert intake.rejected["action_out_of_range"] == 1
    assert intake.rejected["wrong_action_dtype"] == 1
    assert intake.ready_steps() == 3


def test_pool_steps_discrete_envs_with_indices_and_refuses_others():
    pool = EnvPool(CORRIDOR, seed=0)
    assert pool.spec.discrete and pool.spec.act_n == 4 and pool.spec.act_dim == 4
    pool.step(np.array([3] * 8))
    assert pool.obs[0].argmax() == 1  # moved right
    with pytest.raises(ValueError):
        pool.step(np.array([4] * 8))
    pool.close()


# ------------------------------------------------------------------------ categorical PPO
def test_categorical_policy_log_probs_and_entropy_match_torch_categorical():
    torch.manual_seed(0)
    policy = make_policy(env_spec(CORRIDOR), PPOConfig(hidden=[32]))
    assert isinstance(policy, CategoricalPolicy)
    policy.logits_net[-1].weight.data.normal_()  # away from the near-uniform initialisation
    obs = torch.randn(50, 16)
    actions = torch.randint(0, 4, (50,))
    logp, entropy, value = policy.evaluate(obs, actions)
    reference = torch.distributions.Categorical(logits=policy.logits_net(policy.normalize(obs)))
    torch.testing.assert_close(logp, reference.log_prob(actions))
    torch.testing.assert_close(entropy, reference.entropy().mean())
    assert value.shape == (50,)
    sampled, sampled_logp = policy.act(obs.numpy(), torch.Generator().manual_seed(1))
    assert sampled.dtype == np.int64 and set(sampled.tolist()) <= {0, 1, 2, 3}
    np.testing.assert_allclose(sampled_logp, reference.log_prob(torch.from_numpy(sampled)).detach().numpy(), rtol=1e-4, atol=1e-6)
    best, _ = policy.act(obs.numpy(), deterministic=True)
    assert best.tolist() == reference.logits.argmax(-1).tolist()
    again = policy_from_config(policy.model_config)
    assert isinstance(again, CategoricalPolicy) and again.model_config == policy.model_config


def _returns(pool: EnvPool, policy, episodes: int, generator) -> float:
    total, done_count, running = 0.0, 0, np.zeros(pool.num_envs)
    while done_count < episodes:
        actions, _ = policy.act(pool.obs, generator) if isinstance(policy, torch.nn.Module) else policy(pool.obs)
        _, rewards, term, trunc, _ = pool.step(actions)
        running += rewards
        for i in np.flatnonzero(term | trunc):
            total, done_count, running[i] = total + running[i], done_count + 1, 0.0
    return total / done_count


def test_categorical_ppo_learns_a_tiny_grid_task_above_random():
    torch.manual_seed(0)
    config = PPOConfig(hidden=[32], lr=3e-3, batch_steps=512, minibatch_size=128, epochs=4, ent_coef=0.01,
                       norm_reward=False, gamma=0.95)
    pool = EnvPool(CORRIDOR, seed=0)
    policy = make_policy(pool.spec, config)
    optimizer = torch.optim.Adam(policy.parameters(), lr=config.lr)
    generator = torch.Generator().manual_seed(0)
    rng = np.random.default_rng(0)
    random_return = _returns(EnvPool(CORRIDOR, seed=100), lambda obs: (rng.integers(0, 4, len(obs)), None), 200, None)
    for update in range(10):
        steps = [[] for _ in range(pool.num_envs)]
        chunks = []
        for _ in range(config.batch_steps // pool.num_envs):
            obs = pool.obs.copy()
            actions, logp = policy.act(obs, generator)
            _, rewards, term, trunc, final = pool.step(actions)
            for i in range(pool.num_envs):
                steps[i].append((obs[i], actions[i], rewards[i], logp[i], final[i], term[i], trunc[i]))
                if term[i] or trunc[i] or len(steps[i]) == 16:
                    s = steps[i]
                    terminated, truncated = np.zeros(len(s), bool), np.zeros(len(s), bool)
                    terminated[-1], truncated[-1] = s[-1][5], s[-1][6]
                    chunks.append(chunk(np.array([x[1] for x in s]), obs=np.stack([x[0] for x in s] + [s[-1][4]]),
                                        rewards=np.array([x[2] for x in s], np.float32),
                                        logp=np.array([x[3] for x in s], np.float32),
                                        terminated=terminated, truncated=truncated))
                    steps[i] = []
        policy.update_obs_stats(torch.from_numpy(np.concatenate([c.obs for c in chunks])))
        batch = ppo.build_batch(chunks, policy, None, config, torch.device("cpu"))
        assert batch.actions.dtype == torch.int64
        stats = ppo.update(policy, optimizer, batch, config, generator)
        assert "ppo/log_std" not in stats and np.isfinite(stats["loss/policy"])
    learned = _returns(EnvPool(CORRIDOR, seed=100), policy, 200, generator)
    # Random play reaches the far corner of a 4x4 grid in 16 steps in about 18 % of episodes;
    # the shortest path takes 6 steps.
    assert learned > random_return + 0.3, (learned, random_return)
    assert learned > 0.9, learned


# ------------------------------------------------------------------------ categorical decoders
def test_categorical_action_decoder_nll_matches_torch_categorical():
    torch.manual_seed(0)
    head = CategoricalActions(12, 32, 7)
    x = torch.randn(5, 9, 12)
    actions = torch.randint(0, 7, (5, 9))
    nll = head.nll(x, torch.nn.functional.one_hot(actions, 7).float())
    expected = -torch.distributions.Categorical(logits=head.net(x)).log_prob(actions)
    torch.testing.assert_close(nll, expected)
    assert head.mode(x).argmax(-1).tolist() == head.net(x).argmax(-1).tolist()


def _grid_episodes(count: int, steps: int, seed: int) -> list[Episode]:
    rng = np.random.default_rng(seed)
    return [Episode(obs=rng.integers(0, 10, (steps + 1, 7, 7, 3)).astype(np.float32),
                    actions=rng.integers(0, 7, steps).astype(np.int64),
                    rewards=np.zeros(steps, np.float32)) for _ in range(count)]


@pytest.mark.parametrize("kind", ["latent", "recurrent-policy", "recurrent-decoder"])
def test_models_on_grids_with_discrete_actions(kind):
    torch.manual_seed(0)
    dataset = Dataset(_grid_episodes(3, 11, 0) + _grid_episodes(1, 6, 1), "zforce/BabyAI-UnlockPickup-v0")
    fields = dataset.model_obs()
    assert fields == {"obs": "grid", "image_size": 7, "obs_dim": 147} and dataset.discrete
    sizes = ModelSizes(embed=32, hidden=32, latent=8, mlp=32)
    model = NormalisedModel(ModelConfig.from_sizes(sizes, **fields, act_dim=7, act_n=7, kind=kind))
    stats = dataset.statistics()
    assert set(stats) == {"obs_mean", "obs_std"} and stats["obs_mean"].shape == (3,)  # per channel
    model.set_statistics(stats)
    obs, actions, mask = Dataset.pad(dataset.episodes)
    assert actions.dtype == torch.int64 and actions.shape == (4, 11) and mask[3].sum() == 6
    out = model(obs, actions, generator=torch.Generator().manual_seed(0))
    # The action term is the softmax's NLL of the recorded actions: ~log 7 at initialisation.
    assert out.act_nll.shape == (4, 11) and abs(out.act_nll.mean().item() - np.log(7)) < 0.3
    assert out.obs_nll.shape == (4, 11)
    (out.act_nll.mean() + out.obs_nll.mean() + out.kl.mean() + out.aux_nll.mean()).backward()
    recurrent = model.start(obs[:, 0])
    action, z = model.act(recurrent, generator=torch.Generator().manual_seed(0))
    assert action.dtype == torch.int64 and action.shape == (4,) and int(action.max()) < 7
    if kind != "recurrent-policy":
        step = model.imagine(recurrent, action=actions[:, 0], generator=torch.Generator().manual_seed(0))
        assert step.obs.shape == (4, 7, 7, 3) and step.action.dtype == torch.int64


def test_model_config_refuses_a_discrete_size_that_does_not_match():
    with pytest.raises(ValueError, match="act_n"):
        ModelConfig(obs_dim=4, act_dim=3, act_n=7)
