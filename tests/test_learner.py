"""Learner pieces in one process: GAE, reward scaling, intake and ledger, PPO, checkpoints."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from zforce.common.config import PPOConfig, RunConfig, from_dict
from zforce.common.envs import EnvSpec
from zforce.common.policy import GaussianPolicy
from zforce.common.protocol import TrajectoryChunk, encode
from zforce.common.weights import CheckpointError, load_checkpoint, note_published, save_checkpoint
from zforce.learner import ppo
from zforce.learner.intake import Booked, Intake

OBS, ACT = 3, 2
SPEC = EnvSpec("Fake-v0", (OBS,), (ACT,), -np.ones(ACT, np.float32), np.ones(ACT, np.float32), 50)


def make_chunk(seq=0, steps=5, actor="a0.0", version=0, terminated=False, truncated=False, episode=0,
               env_index=0, seed=None, rewards=None) -> TrajectoryChunk:
    rng = np.random.default_rng(seq if seed is None else seed)
    term = np.zeros(steps, bool)
    trunc = np.zeros(steps, bool)
    term[-1], trunc[-1] = terminated, truncated
    return TrajectoryChunk(
        actor=actor, seq=seq, env_index=env_index, episode=episode, t0=0, policy_version=version,
        behaviour="ppo", env_id="Fake-v0", obs=rng.normal(size=(steps + 1, OBS)).astype(np.float32),
        actions=rng.normal(size=(steps, ACT)).astype(np.float32),
        rewards=(rng.normal(size=steps) if rewards is None else np.asarray(rewards)).astype(np.float32),
        terminated=term, truncated=trunc, logp=np.full(steps, -1.0, np.float32))


def reference_gae(rewards, values, last_value, gamma, lam):
    """Textbook GAE for one segment, in plain Python."""
    advantages, running = [], 0.0
    for t in reversed(range(len(rewards))):
        next_value = last_value if t == len(rewards) - 1 else values[t + 1]
        delta = rewards[t] + gamma * next_value - values[t]
        running = delta + gamma * lam * running
        advantages.append(running)
    return advantages[::-1]


@pytest.mark.parametrize("terminated", [True, False])
def test_gae_matches_reference_and_bootstraps_only_without_termination(terminated):
    torch.manual_seed(0)
    policy = GaussianPolicy(OBS, ACT, [8])
    config = PPOConfig(gamma=0.9, gae_lambda=0.8)
    chunks = [make_chunk(0, steps=7, terminated=terminated), make_chunk(1, steps=3, truncated=True),
              make_chunk(2, steps=5)]
    batch = ppo.build_batch(chunks, policy, None, config, torch.device("cpu"))
    offset = 0
    for chunk in chunks:
        with torch.no_grad():
            values = policy.value(torch.as_tensor(chunk.obs)).numpy()
        last = 0.0 if chunk.terminated[-1] else values[-1]
        expected = reference_gae(chunk.rewards, values[:-1], last, config.gamma, config.gae_lambda)
        got = batch.advantages[offset: offset + chunk.steps].numpy()
        np.testing.assert_allclose(got, expected, rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(batch.returns[offset: offset + chunk.steps].numpy(),
                                   np.asarray(expected) + values[:-1], rtol=1e-5, atol=1e-5)
        offset += chunk.steps
    assert batch.obs.shape == (15, OBS) and batch.actions.shape == (15, ACT)


def test_reward_scaler_follows_each_stream_and_resets_at_episode_end():
    scaler = ppo.RewardScaler(gamma=0.5, clip=100.0)
    first = make_chunk(0, steps=2, rewards=[1.0, 1.0])
    scaler.scale(first)
    assert scaler.returns[("a0.0", 0)] == (0, pytest.approx(1.5))  # 1 * 0.5 + 1
    scaler.scale(make_chunk(1, steps=1, rewards=[2.0], env_index=1))  # another stream
    assert scaler.returns[("a0.0", 0)] == (0, pytest.approx(1.5))
    scaler.scale(make_chunk(2, steps=1, rewards=[1.0], terminated=True))
    assert scaler.returns[("a0.0", 0)] == (0, 0.0)  # reset at the episode end
    scaled = scaler.scale(make_chunk(3, steps=3, rewards=[3.0, 3.0, 3.0], episode=1))
    np.testing.assert_allclose(scaled, 3.0 / np.sqrt(scaler.var + 1e-8), rtol=1e-6)


def test_intake_ledger_accounts_for_every_chunk():
    intake = Intake(SPEC, max_policy_lag=1, capacity_steps=20)
    for seq in range(3):
        assert intake.offer(encode(make_chunk(seq, steps=5, version=0)), current_version=0) is not None
    assert intake.offer(encode(make_chunk(1, steps=5)), 0) is None  # duplicate
    assert intake.rejected["duplicate"] == 1
    bad_shape = make_chunk(9)
    bad_shape.obs = np.zeros((6, OBS + 1), np.float32)
    assert intake.offer(encode(bad_shape), 0) is None and intake.rejected["wrong_obs_shape"] == 1
    assert intake.offer(b"\x93garbage", 0) is None and intake.rejected["malformed"] == 1
    no_logp = make_chunk(11)
    no_logp.logp, no_logp.behaviour = None, "random"  # PPO cannot use a chunk without log-probs
    assert intake.offer(encode(no_logp), 0) is None and intake.rejected["missing_logp"] == 1
    other_env = make_chunk(10)
    other_env.env_id = "Other-v0"
    assert intake.offer(encode(other_env), 0) is None and intake.rejected["wrong_env"] == 1
    # The stats count the duplicate apart from the four bad payloads.
    metrics = intake.metrics(100)
    assert (metrics["learner/rejected"], metrics["learner/duplicates"], metrics["rejected/duplicate"]) == (4, 1, 1)

    taken = intake.take(6)  # two chunks: 5 + 5 >= 6
    assert [c.seq for c in taken] == [0, 1]
    intake.consumed(taken)
    assert Booked().union(intake.ledger.booked()).through() == {"a0.0": 1}  # seq 2 is still queued
    for seq in range(3, 6):  # 3 more chunks of 5 steps: queue holds 20 steps = capacity
        intake.offer(encode(make_chunk(seq, steps=5, version=1)), current_version=2)
    intake.offer(encode(make_chunk(6, steps=5, version=2)), current_version=2)  # overflow drops seq 2
    intake.drop_stale(current_version=3)  # lag 2 > 1: the version-1 chunks go
    assert intake.offer(encode(make_chunk(7, steps=5, version=0)), current_version=3) is not None
    intake.close()
    outcomes = intake.ledger.to_json()["a0.0"]
    # seq 7 was stale on arrival (lag 3 > 1), without waiting for the next version's rescan.
    assert outcomes == {"consumed": [0, 1], "overflow": [2], "stale": [3, 4, 5, 7], "pending": [6]}
    assert intake.received_chunks == 8


def test_ppo_update_improves_the_surrogate_on_a_fixed_batch():
    torch.manual_seed(0)
    policy = GaussianPolicy(OBS, ACT, [16, 16])
    optimizer = torch.optim.Adam(policy.parameters(), lr=1e-2, fused=True)
    n = 256
    obs = torch.randn(n, OBS)
    actions = torch.randn(n, ACT)
    with torch.no_grad():
        logp_old = policy.evaluate(obs, actions)[0]
    advantages = actions[:, 0].clone()  # reward actions with a large first component
    batch = ppo.Batch(obs, actions, logp_old, advantages, torch.zeros(n), torch.zeros(n))
    stats = ppo.update(policy, optimizer, batch, PPOConfig(epochs=4, minibatch_size=64), torch.Generator().manual_seed(0))
    with torch.no_grad():
        mean_first = policy.mean_net(policy.normalize(obs))[:, 0].mean().item()
    assert mean_first > 0.05, mean_first  # the policy moved towards the advantaged actions
    assert stats["ppo/clip_frac"] > 0 and np.isfinite(stats["loss/value"])


def test_checkpoint_round_trip_and_digest_check(tmp_path):
    policy = GaussianPolicy(OBS, ACT, [8])
    policy.update_obs_stats(torch.randn(100, OBS) * 3 + 1)
    meta = {"updates": 4}
    path = save_checkpoint(tmp_path, "policy", 7, {"policy": policy.state_dict()}, meta, keep=2)
    for version in (8, 9):
        save_checkpoint(tmp_path, "policy", version, {"policy": policy.state_dict()}, meta, keep=2)
    assert not path.exists() and len(list(tmp_path.glob("policy-v*.json"))) == 2  # pruned
    loaded_meta, states = load_checkpoint(tmp_path)
    assert loaded_meta["version"] == 9 and loaded_meta["updates"] == 4
    fresh = GaussianPolicy(OBS, ACT, [8])
    fresh.load_state_dict(states["policy"])
    x = torch.randn(4, OBS)
    torch.testing.assert_close(fresh.value(x), policy.value(x))
    torch.testing.assert_close(fresh.obs_mean, policy.obs_mean)
    weights_file = tmp_path / loaded_meta["file"]
    weights_file.write_bytes(weights_file.read_bytes()[:-1] + b"\x00")
    with pytest.raises(CheckpointError, match="sha256"):
        load_checkpoint(tmp_path)


def _ppo(tmp_path, resume=False):
    from zforce.learner.learner import PPOMethod
    from zforce.learner.shell import open_method

    config = from_dict(RunConfig, {"env": {"id": "Reacher-v5"}, "ppo": {"batch_steps": 100, "minibatch_size": 50,
                                                                        "epochs": 1}})
    return open_method(PPOMethod, config, tmp_path, resume=resume)


def _publish(learner, tmp_path):
    """What the shell's outlet does before weights go out: note their version."""
    note_published(tmp_path / "checkpoints", "policy", learner.versions()["policy"])


def _checkpoint(learner, tmp_path, journal=None):
    from zforce.learner.shell import write_checkpoint

    return write_checkpoint(learner, tmp_path / "checkpoints", keep=3, journal=journal)


def test_learner_resumes_optimizer_and_version(tmp_path):
    learner = _ppo(tmp_path)
    obs_dim, act_dim = learner.spec.obs_shape[0], learner.spec.act_shape[0]

    def train_once(learner, first_seq):  # a batch of 4 chunks of 25 steps, then one update
        for seq in range(first_seq, first_seq + 4):
            chunk = make_chunk(seq, steps=25, version=learner.version)
            chunk.env_id = "Reacher-v5"
            chunk.obs = np.random.default_rng(seq).normal(size=(26, obs_dim)).astype(np.float32)
            chunk.actions = np.zeros((25, act_dim), np.float32)
            learner.intake.offer(encode(chunk), learner.version)
        return learner.train_step()

    _publish(learner, tmp_path)  # published: version 0
    assert train_once(learner, 0) is not None and learner.version == 1
    _publish(learner, tmp_path)
    _checkpoint(learner, tmp_path)
    # The killed learner went on to publish versions 2 and 3 after its checkpoint.
    note_published(tmp_path / "checkpoints", "policy", 3)
    resumed = _ppo(tmp_path, resume=True)
    # The checkpoint's weights go out as a version none was published as: 4, not 1 again.
    assert resumed.version == 4 and resumed.updates == 1 and resumed.resumed_from == 1
    for key, value in learner.policy.state_dict().items():
        torch.testing.assert_close(resumed.policy.state_dict()[key], value)
    assert resumed.optimizer.state_dict()["state"][0]["exp_avg"].abs().sum() > 0
    # Staleness counts updates, not version numbers: version 1's chunks are as fresh as 4's,
    # the skipped versions 2-3 too (their weights were trained on from the same checkpoint).
    intake = resumed.intake
    assert [intake.behind(4, v) for v in (0, 1, 2, 3, 4)] == [1, 0, 0, 0, 0]
    assert [intake.versions.skipped(v) for v in (1, 2, 3, 4)] == [False, True, True, False]
    assert intake.versions.update_of(7) == 4
    lost = make_chunk(100, steps=25, version=2)
    lost.env_id, lost.obs, lost.actions = "Reacher-v5", np.zeros((26, obs_dim), np.float32), np.zeros((25, act_dim), np.float32)
    assert intake.offer(encode(lost), resumed.version) is not None
    assert intake.counts["skipped_version_chunks"] == 1 and intake.queued_steps == 25  # kept, not stale
    # The map travels in the checkpoint, so a second resume keeps the first one's history.
    for first_seq in (4, 8):
        assert train_once(resumed, first_seq) is not None
        _publish(resumed, tmp_path)
    assert resumed.version == 6 and resumed.updates == 3
    _checkpoint(resumed, tmp_path)
    again = _ppo(tmp_path, resume=True)
    assert again.version == 7 and again.updates == 3
    assert [again.intake.behind(7, v) for v in (0, 1, 3, 4, 6, 7)] == [3, 2, 2, 2, 0, 0]


def test_a_resumed_learner_refuses_a_live_copy_of_a_chunk_its_checkpoint_booked(tmp_path):
    """A resumed learner is a late joiner: the actors' publisher history replays their recent
    chunks to it, some of them booked (trained on) before the checkpoint. Such a copy is a
    duplicate, not a second update's data, whether or not the log holds the chunk."""
    learner = _ppo(tmp_path)
    obs_dim, act_dim = learner.spec.obs_shape[0], learner.spec.act_shape[0]

    def chunk_of(seq):
        chunk = make_chunk(seq, steps=25, version=learner.version)
        chunk.env_id = "Reacher-v5"
        chunk.obs = np.random.default_rng(seq).normal(size=(26, obs_dim)).astype(np.float32)
        chunk.actions = np.zeros((25, act_dim), np.float32)
        return chunk

    for seq in range(4):
        learner.intake.offer(encode(chunk_of(seq)), learner.version)
    assert learner.train_step() is not None
    _publish(learner, tmp_path)
    _checkpoint(learner, tmp_path)
    resumed = _ppo(tmp_path, resume=True)   # no log: the copies come live only
    assert resumed.resolved_before == {"a0.0": 3}
    for seq in range(4):
        assert resumed.intake.offer(encode(chunk_of(seq)), resumed.version) is None
    assert resumed.intake.rejected["duplicate"] == 4 and resumed.intake.queued_steps == 0
    assert resumed.intake.offer(encode(chunk_of(4)), resumed.version) is not None  # the next one is new


def test_the_gaussian_policy_acts_in_the_env_box_and_evaluates_what_it_sampled():
    """The PPO policy's Gaussian is scaled to the env's action box: an untrained policy's samples
    spread over the wheeled task's +-20 wheel speeds (a unit Gaussian there crawled at a
    twentieth of the car's speed), ``evaluate`` gives the log-probability ``act`` sampled with,
    the box rides in the config (not the state dict) through a weights round trip, and a [-1, 1]
    box is the plain Gaussian, its config as before."""
    from zforce.common.envs import EnvPool
    from zforce.common.config import EnvConfig
    from zforce.common.policy import make_policy, policy_from_config

    pool = EnvPool(EnvConfig(id="zforce/WheeledGoals-v0", num_envs=1), 0)
    spec = pool.spec
    pool.close()
    torch.manual_seed(0)
    policy = make_policy(spec, PPOConfig())
    obs = np.random.default_rng(0).normal(size=(4096, spec.state_shape[0])).astype(np.float32)
    actions, logp = policy.act(obs, generator=torch.Generator().manual_seed(0))
    # at init mu = 0 and log_std = 0 in the scaled box: about N(0, 20^2) per wheel (the pool clips to +-20)
    np.testing.assert_allclose(actions.std(0), 20.0, rtol=0.05)
    with torch.no_grad():
        evaluated, entropy, _ = policy.evaluate(torch.as_tensor(obs), torch.as_tensor(actions))
        dist = policy.distribution(torch.as_tensor(obs))
    np.testing.assert_allclose(evaluated.numpy(), logp, rtol=1e-5, atol=1e-4)
    np.testing.assert_allclose(entropy.item(), dist.entropy().sum(-1).mean().item(), rtol=1e-6)
    assert policy.model_config["act_bounds"] == [[-20.0, -20.0], [20.0, 20.0]]
    assert set(policy.state_dict()) == set(GaussianPolicy(spec.state_shape[0], 2, PPOConfig().hidden).state_dict())
    copy = policy_from_config(policy.model_config)
    copy.load_state_dict(policy.state_dict())
    with torch.no_grad():
        np.testing.assert_allclose(copy.distribution(torch.as_tensor(obs)).mean.numpy(), dist.mean.numpy(), rtol=1e-6)
    # [-1, 1] (the MuJoCo tasks): the plain Gaussian, and a config without act_bounds
    plain = GaussianPolicy(OBS, ACT, PPOConfig().hidden, act_bounds=(SPEC.act_low, SPEC.act_high))
    assert "act_bounds" not in plain.model_config
    torch.manual_seed(1)
    unscaled = GaussianPolicy(OBS, ACT, PPOConfig().hidden)
    plain.load_state_dict(unscaled.state_dict())
    x = torch.randn(8, OBS)
    with torch.no_grad():
        torch.testing.assert_close(plain.distribution(x).mean, unscaled.distribution(x).mean)
        torch.testing.assert_close(plain.evaluate(x, torch.zeros(8, ACT))[0], unscaled.evaluate(x, torch.zeros(8, ACT))[0])
    with pytest.raises(ValueError, match="low >= high"):
        GaussianPolicy(OBS, ACT, [8], act_bounds=(np.ones(ACT), np.ones(ACT)))
