"""The mbrl learner method in one process: replay buffer, exploration reward, the method driven
offline with chunks of a real Reacher-v5 rollout, and its resume from a checkpoint + MCAP log."""

from __future__ import annotations

import collections
import dataclasses

import gymnasium as gym
import numpy as np
import pytest
import torch

from zforce.common.config import ElboConfig, RunConfig, from_dict
from zforce.common.imitation import NormalisedModel
from zforce.common.model import ModelConfig
from zforce.common.protocol import Starts, TrajectoryChunk, decode, encode
from zforce.common.topics import Topics
from zforce.learner.elbo import objective
from zforce.learner.mbrl import MBRLMethod, exploration_rewards
from zforce.learner.replay import ReplayBuffer

OBS, ACT = 2, 1
CHUNK = 10        # steps per chunk of the rollout
OBS_DIM_REACHER = 10


def toy_chunk(seq, t0, steps=5, episode=0, actor="a0.0", env_index=0) -> TrajectoryChunk:
    """obs[t] = (episode, t0 + t): a window's contents say where they came from."""
    t = np.arange(t0, t0 + steps + 1, dtype=np.float32)
    return TrajectoryChunk(
        actor=actor, seq=seq, env_index=env_index, episode=episode, t0=t0, policy_version=0, behaviour="mpc",
        env_id="Fake-v0", obs=np.stack([np.full_like(t, episode), t], 1), actions=t[:-1, None] * 10,
        rewards=t[:-1] * 100, terminated=np.zeros(steps, bool), truncated=np.zeros(steps, bool))


# ------------------------------------------------------------------------ replay buffer
def test_replay_joins_runs_in_t0_order_and_evicts_the_oldest_first():
    buffer = ReplayBuffer(capacity_steps=25)
    for seq, t0 in [(0, 0), (1, 10), (2, 5)]:   # t0 = 5 arrives after 10: joins the run it continues
        buffer.add(toy_chunk(seq, t0))
    buffer.add(toy_chunk(3, 0, episode=1))       # another episode: another run
    runs = sorted([[c.t0 for c in run] for run in buffer.runs()])
    assert runs == [[0], [0, 5], [10]] and buffer.steps == 20
    window = buffer.sample(16, 8, np.random.default_rng(0))
    for obs, actions, mask in zip(window.obs, window.actions, window.mask):
        n = int(mask.sum())
        t = obs[: n + 1, 1].numpy()
        np.testing.assert_array_equal(np.diff(t), 1)        # consecutive steps of one episode
        assert len(set(obs[:, 0].tolist())) == 1
        np.testing.assert_array_equal(actions[:n, 0].numpy(), t[:-1] * 10)
    buffer.add(toy_chunk(4, 30, episode=2))      # 25 steps: full
    buffer.add(toy_chunk(5, 40, episode=2))      # the oldest (seq 0, t0 = 0) goes; 35 -> 40 is a gap
    assert buffer.steps == 25 and [c.seq for c in buffer.chunks] == [1, 2, 3, 4, 5]
    assert sorted([[c.t0 for c in run] for run in buffer.runs()]) == [[0], [5], [10], [30], [40]]
    # Out of the middle of a run: the run splits in two.
    middle = ReplayBuffer(capacity_steps=15)
    for seq, t0 in [(0, 5), (1, 0), (2, 10)]:
        middle.add(toy_chunk(seq, t0))
    middle.add(toy_chunk(3, 0, episode=9))
    assert sorted([[c.t0 for c in run] for run in middle.runs()]) == [[0], [0], [10]] and middle.evicted_chunks == 1


def test_replay_pads_and_masks_short_runs():
    buffer = ReplayBuffer(capacity_steps=100)
    buffer.add(toy_chunk(0, 0, steps=3))
    window = buffer.sample(4, 8, np.random.default_rng(0))
    assert window.obs.shape == (4, 9, OBS) and window.actions.shape == (4, 8, ACT) and window.rewards.shape == (4, 8)
    np.testing.assert_array_equal(window.mask.numpy(), np.repeat([[1, 1, 1, 0, 0, 0, 0, 0]], 4, 0))
    np.testing.assert_array_equal(window.obs[0, :, 1].numpy(), [0, 1, 2, 3, 3, 3, 3, 3, 3])  # last obs repeated
    assert float(window.actions[:, 3:].abs().sum()) == 0 and float(window.rewards[:, 3:].abs().sum()) == 0
    np.testing.assert_array_equal(window.rewards[0, :3].numpy(), [0, 100, 200])


def test_replay_draws_the_steps_of_short_and_long_runs_alike():
    """Half the buffer's steps in one long (MPC-like) run, half in 20-step (exploration-like)
    runs: the uniform windows' real steps come half from each."""
    buffer = ReplayBuffer(capacity_steps=100_000)
    for seq in range(40):
        buffer.add(toy_chunk(seq, 25 * seq, steps=25, episode=0), trained=True)     # 1,000 steps
    for episode in range(1, 51):
        buffer.add(toy_chunk(100 + episode, 0, steps=20, episode=episode), trained=True)   # 50 x 20
    shares = {}
    for weighting in ("steps", "windows"):
        window = buffer.sample(4000, 50, np.random.default_rng(0), weighting=weighting)
        real = window.mask.sum(1).numpy()
        long_run = window.obs[:, 0, 0].numpy() == 0
        shares[weighting] = real[~long_run].sum() / real.sum()
    assert 0.45 < shares["steps"] < 0.55, shares
    assert shares["windows"] < 0.05, shares   # mbrl.replay_weighting = "windows": the long run dominates
    with pytest.raises(ValueError, match="weighting"):
        buffer.sample(4, 50, np.random.default_rng(0), weighting="episodes")


def test_replay_fresh_share_touches_untrained_chunks_then_they_count_as_trained():
    buffer = ReplayBuffer(capacity_steps=10_000)
    for seq in range(40):                         # one long trained-on episode ...
        buffer.add(toy_chunk(seq, 5 * seq), trained=True)
    buffer.add(toy_chunk(99, 0, episode=7))       # ... and one fresh chunk
    assert buffer.fresh_steps == 5
    rng = np.random.default_rng(1)
    window = buffer.sample(10, 8, rng, fresh_fraction=0.3)
    assert window.fresh.tolist() == [True] * 3 + [False] * 7
    assert (window.obs[:3, 0, 0] == 7).all()      # the fresh windows hold the fresh chunk's episode
    assert buffer.fresh_steps == 0
    again = buffer.sample(10, 8, rng, fresh_fraction=0.3)
    assert not again.fresh.any()                  # nothing untrained left: all uniform
    # Uniform windows cover the whole buffer, not only its newest part.
    starts = [float(w[0, 1]) for w in buffer.sample(400, 8, rng).obs if float(w[0, 0]) == 0]
    assert min(starts) < 20 and max(starts) > 170


# ------------------------------------------------------------------------ exploration reward
def test_exploration_reward_is_the_negative_elbo_per_step():
    torch.manual_seed(0)
    model = NormalisedModel(ModelConfig(embed=8, hidden=8, latent=3, mlp=8, obs_dim=OBS, act_dim=ACT))
    model.set_statistics({"obs_mean": np.array([1.0, 10.0]), "obs_std": np.array([1.0, 5.0]),
                          "act_mean": np.array([50.0]), "act_std": np.array([30.0])})
    config = ElboConfig(kl_start=0.3, kl_step=0.01, aux_weight=0.1)
    chunks = [toy_chunk(s, 0, steps=6, episode=s) for s in range(3)]
    iteration = 20
    rewards = exploration_rewards(model, chunks, config, iteration, torch.Generator().manual_seed(5))
    obs = torch.as_tensor(np.stack([c.obs for c in chunks]))
    actions = torch.as_tensor(np.stack([c.actions for c in chunks]))
    with torch.no_grad():
        out = model(obs, actions, generator=torch.Generator().manual_seed(5))
        elbo_loss, aux_loss, _ = objective(out, config, iteration)
    weight = min(1.0, 0.3 + 0.01 * iteration)
    # -L_t: the per-step terms of the loss (the loss is the negative regularised ELBO)
    expected = out.obs_nll + out.act_nll + weight * out.kl + config.aux_weight * out.aux_nll
    for row, reward in enumerate(rewards):
        assert reward.shape == (6,) and reward.dtype == np.float32
        np.testing.assert_allclose(reward, expected[row].numpy(), rtol=1e-5, atol=1e-5)
    assert sum(r.sum() for r in rewards) / len(chunks) == pytest.approx(float(elbo_loss + aux_loss), rel=1e-5)
    assert float(out.kl.abs().sum()) > 0 and float(out.aux_nll.abs().sum()) > 0  # every term takes part
    # A chunk of another length runs as its own batch; the scale multiplies.
    mixed = exploration_rewards(model, chunks[:1] + [toy_chunk(9, 0, steps=4)], config, iteration,
                                torch.Generator().manual_seed(5), scale=2.0)
    alone = exploration_rewards(model, chunks[:1], config, iteration, torch.Generator().manual_seed(5))
    np.testing.assert_allclose(mixed[0], 2 * alone[0], rtol=1e-5, atol=1e-5)
    assert mixed[1].shape == (4,)


def test_exploration_pays_more_for_trajectories_the_model_does_not_explain():
    """The paper's intent (section 3.2.2): pi_omega maximises -L, so trajectories unlike the
    model's training data must pay more than those it was trained on."""
    torch.manual_seed(0)
    model = NormalisedModel(ModelConfig(embed=16, hidden=16, latent=4, mlp=16, obs_dim=OBS, act_dim=ACT))
    config = ElboConfig(kl_start=1.0, aux_weight=0.1)
    rng = np.random.default_rng(0)

    def chunks(offset: float, count: int = 16, steps: int = 8):
        out = []
        for i in range(count):
            walk = np.cumsum(rng.normal(0.0, 0.1, (steps + 1, OBS)), 0).astype(np.float32) + offset
            chunk = toy_chunk(i, 0, steps=steps, episode=i)
            out.append(dataclasses.replace(chunk, obs=walk, actions=np.diff(walk[:, :ACT], axis=0)))
        return out

    trained = chunks(0.0)
    obs = torch.as_tensor(np.stack([c.obs for c in trained]))
    actions = torch.as_tensor(np.stack([c.actions for c in trained]))
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-2)
    for iteration in range(150):
        elbo_loss, aux_loss, _ = objective(model(obs, actions), config, iteration)
        optimizer.zero_grad()
        (elbo_loss + aux_loss).backward()
        optimizer.step()
    familiar = np.concatenate(exploration_rewards(model, chunks(0.0), config, 150, torch.Generator().manual_seed(1)))
    novel = np.concatenate(exploration_rewards(model, chunks(3.0), config, 150, torch.Generator().manual_seed(1)))
    assert novel.mean() > familiar.mean() + 1.0, (novel.mean(), familiar.mean())


# ------------------------------------------------------------------------ the method, offline
def mbrl_config(name="mbrltest", **mbrl) -> RunConfig:
    return from_dict(RunConfig, {
        "name": name, "env": {"id": "Reacher-v5"},
        "model": {"embed": 32, "hidden": 32, "latent": 8, "mlp": 32},
        "elbo": {"lr": 3e-3, "chunk_length": 50},
        "ppo": {"batch_steps": 100, "minibatch_size": 50, "epochs": 1, "hidden": [16]},
        "learner": {"env_steps": 10**9, "checkpoint_every": 10},
        "mbrl": {"seed_steps": 200, "batch_size": 8, "seq_len": 10, "model_updates_per_chunk": 2.0,
                 "publish_every": 5, "starts_every": 5, "starts_per_message": 4, "starts_from_last": 8,
                 "replay_steps": 5000, **mbrl}})


def rollout_chunks(episodes=12, seed=0) -> list[TrajectoryChunk]:
    """Chunks of a real Reacher-v5 rollout with random actions, with qpos/qvel per step; even
    episodes from an MPC actor, odd ones from an exploration actor (with log-probs)."""
    env = gym.make("Reacher-v5")
    env.action_space.seed(seed)
    chunks, seqs = [], {"m0.0": 0, "e0.0": 0}
    for episode in range(episodes):
        actor, behaviour = ("m0.0", "mpc") if episode % 2 == 0 else ("e0.0", "explore")
        obs, _ = env.reset(seed=seed + episode)
        data = env.unwrapped.data
        rows = [(obs, data.qpos.copy(), data.qvel.copy())]
        actions, rewards, done = [], [], False
        while not done:
            action = env.action_space.sample()
            obs, reward, terminated, truncated, _ = env.step(action)
            rows.append((obs, data.qpos.copy(), data.qvel.copy()))
            actions.append(action)
            rewards.append(reward)
            done = terminated or truncated
        for t0 in range(0, len(actions), CHUNK):
            steps = min(CHUNK, len(actions) - t0)
            part = rows[t0: t0 + steps + 1]
            trunc = np.zeros(steps, bool)
            trunc[-1] = t0 + steps == len(actions)
            chunks.append(TrajectoryChunk(
                actor=actor, seq=seqs[actor], env_index=0, episode=episode, t0=t0, policy_version=0,
                behaviour=behaviour, env_id="Reacher-v5", obs=np.stack([r[0] for r in part]).astype(np.float32),
                actions=np.stack(actions[t0: t0 + steps]).astype(np.float32),
                rewards=np.asarray(rewards[t0: t0 + steps], np.float32), terminated=np.zeros(steps, bool),
                truncated=trunc, logp=np.full(steps, -2.0, np.float32) if behaviour == "explore" else None,
                qpos=np.stack([r[1] for r in part]), qvel=np.stack([r[2] for r in part])))
            seqs[actor] += 1
    env.close()
    return chunks


@pytest.fixture(scope="module")
def rollout():
    return rollout_chunks()


class Capture:
    """Stands in for the bus publisher of starts messages."""

    def __init__(self):
        self.payloads = []

    def put(self, payload):
        self.payloads.append(payload)


def key_of(config, chunk):
    return Topics(config.name).traj(chunk.actor)


def feed(method, config, chunks, versions=None, steps_per_chunk=1, losses=None):
    """Offer each chunk (explore chunks as made by the current policy) and step after it;
    the versions after each step and the model loss of each update go to the lists given."""
    for chunk in chunks:
        chunk = dataclasses.replace(chunk, policy_version=method.policy_version) if chunk.logp is not None else chunk
        assert method.offer(encode(chunk), key=key_of(config, chunk)) is not None
        for _ in range(steps_per_chunk):
            updates = method.model_updates
            method.step()
            if versions is not None:
                versions.append(method.versions())
            if losses is not None and method.model_updates > updates:
                losses.append(method.metrics["loss/total"])


def test_mbrl_method_trains_publishes_starts_and_books_every_chunk(tmp_path, rollout):
    config = mbrl_config(max_updates_owed=10**6)  # starts never held: counted exactly below
    method = MBRLMethod(config, tmp_path)
    capture = Capture()
    method._starts_pub = capture
    seed_chunks = config.mbrl.seed_steps // CHUNK
    versions, losses = [], []
    feed(method, config, rollout[: seed_chunks - 1], versions)
    assert method.model_updates == 0 and not method.frozen       # seed phase: collect only
    assert float(method.model.obs_std.sum()) == OBS_DIM_REACHER  # the initial normalisation (ones)
    feed(method, config, rollout[seed_chunks - 1: seed_chunks], versions, losses=losses)
    assert method.frozen and method.model_updates == 1

    def seed_loss():  # the model's loss on the seed phase's data (fixed noise)
        rewards = exploration_rewards(method.model, rollout[:seed_chunks], config.elbo, 0,
                                      torch.Generator().manual_seed(0))
        return float(np.mean([r.sum() for r in rewards]))   # the reward is the loss's per-step terms

    before = seed_loss()
    feed(method, config, rollout[seed_chunks:], versions, steps_per_chunk=3, losses=losses)
    assert method.frozen and float(method.model.obs_std.sum()) != OBS_DIM_REACHER
    # Two updates per arriving chunk (model_updates_per_chunk = 2), the seed phase's owed ones
    # included (a step makes at most one: they are made up in steps without a chunk).
    assert method.model_updates == 2 * len(rollout) and method.credit == 0
    assert len(losses) == method.model_updates and seed_loss() < 0.85 * before, (before, seed_loss())
    # Both streams rise, one by one, never back.
    for stream in ("model", "policy"):
        seen = [v[stream] for v in versions]
        assert all(0 <= b - a <= 1 for a, b in zip(seen, seen[1:])) and seen[-1] >= 2, (stream, seen[-1])
    assert method.model_version == method.model_updates // config.mbrl.publish_every
    assert method.weights("model").version == method.model_version
    assert method.weights("policy").config == method.policy.model_config
    # Starts: only from MPC chunks, equal to the recorded state at (seq, t).
    by_source = {(c.actor, c.seq): c for c in rollout}
    messages = [decode(p) for p in capture.payloads]
    assert len(messages) == method.starts_published == 1 + method.model_updates // config.mbrl.starts_every
    assert [m.id for m in messages] == list(range(len(messages)))
    for message in messages:
        assert isinstance(message, Starts) and message.env_id == "Reacher-v5" and len(message.sources) == 4
        for row, (actor, seq, t) in enumerate(message.sources):
            chunk = by_source[(actor, seq)]
            assert chunk.behaviour == "mpc" and 0 <= t < chunk.steps
            np.testing.assert_array_equal(message.qpos[row], chunk.qpos[t])
            np.testing.assert_array_equal(message.qvel[row], chunk.qvel[t])
    # Every chunk booked once, as consumed; bad payloads are counted rejections.
    forged = rollout[0]
    assert method.offer(encode(forged), key=Topics(config.name).traj("evil")) is None
    assert method.offer(encode(rollout[1]), key=key_of(config, rollout[1])) is None
    wrong = dataclasses.replace(rollout[2], seq=10_000, obs=np.zeros((CHUNK + 1, 3), np.float32))
    assert method.offer(encode(wrong), key=key_of(config, wrong)) is None
    # MuJoCo states of the wrong width would reach a starts message (and the explore actors'
    # set_state): refused where they arrive, and the start states go on being picked.
    mpc = next(c for c in rollout if c.behaviour == "mpc")
    for seq, field in ((10_001, "qpos"), (10_002, "qvel")):
        narrow = dataclasses.replace(mpc, seq=seq, **{field: getattr(mpc, field)[:, :-1]})
        assert method.offer(encode(narrow), key=key_of(config, narrow)) is None
    assert method.pick_starts().qpos.shape == (4, 4)
    assert dict(method.intake.rejected) == {"impersonation": 1, "duplicate": 1, "wrong_obs_shape": 1,
                                            "wrong_state_shape": 2}
    book = method.ledger.to_json()
    for actor in ("m0.0", "e0.0"):
        expected = sorted(c.seq for c in rollout if c.actor == actor)
        assert book[actor]["consumed"] == expected and not any(book[actor][o] for o in ("stale", "overflow", "pending"))
    # An explore chunk of a policy more than learner.max_policy_lag updates old trains the model, not pi_omega.
    explore = next(c for c in rollout if c.behaviour == "explore")
    old = dataclasses.replace(explore, seq=20_000, policy_version=0)
    assert method.policy_version > config.learner.max_policy_lag
    stale_before = method.intake.counts["ppo_stale_chunks"]
    assert method.offer(encode(old), key=key_of(config, old)) is not None
    assert method.intake.counts["ppo_stale_chunks"] == stale_before + 1
    assert 20_000 not in [c.seq for c in method.ppo_queue]
    assert method.ledger.to_json()["e0.0"]["consumed"][-1] == 20_000
    method.replay = ReplayBuffer(config.mbrl.replay_steps)  # (the counts below are of the rollout)
    for chunk in rollout:
        method.replay.add(chunk)
    method.intake.received_steps -= old.steps
    method.behaviour_steps["explore"] -= old.steps
    stats = method.stats()
    total = sum(c.steps for c in rollout)
    assert stats["learner/received_steps"] == total and stats["mbrl/replay_steps"] == total
    assert stats["mbrl/steps/mpc"] + stats["mbrl/steps/explore"] == total and stats["mbrl/steps/mpc"] > 0
    assert stats["learner/ppo_updates"] == method.policy_version and "loss/policy" in stats
    assert np.isfinite(stats["mbrl/explore_reward"])


def test_starts_wait_while_the_model_owes_updates_so_the_replay_ratio_holds(tmp_path, rollout, caplog):
    config = mbrl_config(max_updates_owed=6)
    method = MBRLMethod(config, tmp_path)
    capture = Capture()
    method._starts_pub = capture
    seed_chunks = config.mbrl.seed_steps // CHUNK
    for chunk in rollout[:seed_chunks]:                    # the seed phase: 2 updates owed a chunk
        assert method.offer(encode(chunk), key=key_of(config, chunk)) is not None
    owed = 2 * seed_chunks
    assert owed > 2 * config.mbrl.max_updates_owed and not any(method.holds.values())   # nothing trains before the seed
    published_at, explore, mpc = [], [], []
    while method.model_updates < owed:                     # a learner catching up, no new data
        method.step()
        stats = method.stats()
        assert stats["mbrl/updates_owed"] == owed - method.model_updates
        # The most owed counts from when it first owed no more than it may (the seed's backlog is not in it).
        caught_up = stats["mbrl/updates_owed"] <= config.mbrl.max_updates_owed
        assert stats["mbrl/updates_owed_max"] == (config.mbrl.max_updates_owed if caught_up else None)
        explore.append(method.holds["explore"])
        mpc.append(method.holds["mpc"])
        if len(capture.payloads) > len(published_at):
            published_at.append(method.model_updates)
    # It held exploration (learner/hold/explore) and, past 2 x 6 owed, the MPC actors too
    # (learner/hold/mpc) from the first step, seeded, until half of max_updates_owed (3) was
    # left (both: an MPC hold ending higher would let the planners refill the learner before
    # exploration is released); the first message was due at the first update and went out
    # when exploration was released, held once (counted); then one every starts_every updates.
    first = owed - config.mbrl.max_updates_owed // 2
    assert explore == [True] * (first - 1) + [False] * (owed - first + 1)
    assert mpc == explore
    assert published_at[0] == first and method.intake.counts["starts_held"] == 1
    assert published_at[1:] == [u for u in range(first + 1, owed + 1) if u % config.mbrl.starts_every == 0]
    # A learner slower than its actors: chunks come faster than it trains, so the next starts
    # wait (exploration waits for the model) and what is owed is in the stats.
    # (One update a step, two owed a chunk: after the i-th chunk i are owed. The message due at
    # update owed + 5 goes out, 5 owed; the one due at owed + 10 waits, 10 owed.)
    before = len(capture.payloads)
    explore, mpc = [], []
    for chunk in rollout[seed_chunks: seed_chunks + 10]:
        assert method.offer(encode(chunk), key=key_of(config, chunk)) is not None
        explore.append(method.holds["explore"])            # a hold begins as the chunk arrives
        method.step()
        mpc.append(method.holds["mpc"])
    assert explore == [False] * 5 + [True] * 5             # from the chunk that makes 7 owed (> 6) on
    assert mpc == [False] * 10                             # 11 owed at most: the planners play on
    stats = method.stats()
    assert method.model_updates == owed + 10 and stats["mbrl/updates_owed"] == 10
    assert stats["mbrl/updates_owed_max"] == 11          # the 10th chunk's 2, before its step's update
    assert stats["mbrl/updates_per_chunk"] == method.model_updates / (seed_chunks + 10)
    assert len(capture.payloads) == before + 1 and method.intake.counts["starts_held"] == 2
    assert method._starts_due                              # still due: it goes once the model catches up
    with caplog.at_level("WARNING", logger="zforce.learner.mbrl"):
        method.finish(lambda: 0)                           # a stop before the budget: no wait
    assert f"owing {stats['mbrl/updates_owed']} model updates" in caplog.text
    assert method.intake.counts["updates_at_finish"] == 0 and method.stats()["mbrl/updates_owed"] == 10


def test_planners_that_alone_outrun_the_learner_are_held_and_exploration_is_not_starved(tmp_path, rollout):
    """Exploration is held first (past 6 owed), the MPC actors past 12; both until 3 are left.
    Where the planners alone send faster than the learner trains (two MPC chunks, 4 owed, per
    update here), each MPC hold drains the learner to where exploration is released too, so its
    start states go out. (An MPC hold that ended at 6 let the planners refill the learner before
    exploration's end at 3: no starts message went out after the seed phase.)"""
    config = mbrl_config(max_updates_owed=6, mpc_hold_factor=2.0)
    method = MBRLMethod(config, tmp_path)
    capture = Capture()
    method._starts_pub = capture
    for chunk in rollout[:config.mbrl.seed_steps // CHUNK]:
        assert method.offer(encode(chunk), key=key_of(config, chunk)) is not None
    while any(method.holds.values()) or not method.frozen:   # the seed phase's backlog
        method.step()
    mpc = [c for c in rollout if c.behaviour == "mpc"]
    seq, held, explore_free, published = 10_000, [], 0, len(capture.payloads)
    for _ in range(150):
        for _ in range(2):
            if not method.holds["mpc"]:     # a held planner sends nothing until released
                chunk = dataclasses.replace(mpc[seq % len(mpc)], seq=seq)
                assert method.offer(encode(chunk), key=key_of(config, chunk)) is not None
                seq += 1
        method.step()
        holds = method.holds
        held.append(holds["mpc"])
        assert holds["explore"] or not holds["mpc"]          # the planners never held alone
        assert method.credit <= 2 * 6 + 2 * 2                # the MPC level and one step's chunks
        explore_free += not holds["explore"]
    assert sum(held) > 50 and held.count(False) > 20, held   # held and released, over and over
    assert explore_free > 10 and len(capture.payloads) > published + 3, (explore_free, len(capture.payloads))


@pytest.mark.parametrize("limit, per_chunk", [(1, 0.35), (1, 0.65), (5, 2.0)])   # 7.7, 14.3, 44 owed
def test_a_hold_always_ends_by_the_learners_own_updates(tmp_path, rollout, limit, per_chunk):
    """Held actors send nothing, so the learner must be able to end a hold on its own: it
    holds only while it owes a whole update (0.8 owed at a release level of 0.5 would wait
    for a chunk that a held actor never sends)."""
    config = mbrl_config(max_updates_owed=limit, model_updates_per_chunk=per_chunk)
    method = MBRLMethod(config, tmp_path)
    for chunk in rollout[:config.mbrl.seed_steps // CHUNK + 2]:
        assert method.offer(encode(chunk), key=key_of(config, chunk)) is not None
    method.step()
    assert all(method.holds.values()), method.credit       # the backlog of the seed phase
    for _ in range(100):
        if not any(method.holds.values()):
            break
        updates = method.model_updates
        method.step()
        assert method.model_updates == updates + 1         # every held step pays one
    assert not any(method.holds.values()) and method.credit <= max(limit / 2, 1), method.credit


@pytest.mark.parametrize("seconds", [30.0, 0.0])
def test_at_the_budget_the_learner_makes_the_updates_it_owes_and_publishes_its_final_weights(
        tmp_path, rollout, caplog, seconds):
    config = mbrl_config(max_updates_owed=10**6, finish_updates_s=seconds)
    chunks = rollout[:config.mbrl.seed_steps // CHUNK + 6]
    config.learner.env_steps = sum(c.steps for c in chunks)
    method = MBRLMethod(config, tmp_path)
    for chunk in chunks:                                   # the budget arrives faster than it trains
        assert method.offer(encode(chunk), key=key_of(config, chunk)) is not None
    method.step()
    owed = 2 * len(chunks)
    assert method.done and method.model_updates == 1 and method.stats()["mbrl/updates_owed"] == owed - 1
    assert method.model_version == 0                       # publish_every = 5
    with caplog.at_level("WARNING", logger="zforce.learner.mbrl"):
        method.finish(lambda: 0)                           # 0 s: the time bound, reached at once
    made = owed - 1 if seconds else 0
    stats = method.stats()
    assert method.intake.counts["updates_at_finish"] == made and method.model_updates == 1 + made
    assert stats["mbrl/updates_owed"] == owed - 1 - made
    assert stats["mbrl/updates_per_chunk"] == (1 + made) / len(chunks)
    assert ("the run ends owing" in caplog.text) == (made < owed - 1)
    # The updates since the last broadcast go out as one more version: the final checkpoint,
    # named by it, holds what was published under it.
    assert method.model_version == (1 + made) // 5 + ((1 + made) % 5 > 0)
    assert method.weights("model").version == method.model_version
    method.finish(lambda: 0)                               # nothing new: the version stays
    assert method.model_version == (1 + made) // 5 + ((1 + made) % 5 > 0)


def test_mbrl_resume_rebuilds_the_replay_buffer_from_the_log(tmp_path, rollout):
    from zforce.common.recording import RunLog
    from zforce.learner.journal import Journal
    from zforce.learner.shell import open_method, write_checkpoint

    config = mbrl_config()
    log = RunLog(tmp_path)
    for i, chunk in enumerate(rollout):
        log.write(key_of(config, chunk), encode(chunk), log_time_ns=i + 1, publish_time_ns=i + 1)
    log.write(Topics(config.name).traj("evil"), encode(rollout[0]), log_time_ns=10**6, publish_time_ns=10**6)
    log.close()

    # A learner that died before its first checkpoint: the resumed one books the whole log.
    Journal(tmp_path, "0", None).close()
    fresh = open_method(MBRLMethod, config, tmp_path, resume=True)
    assert fresh.intake.counts["recovered_from_log"] == len(rollout) == fresh.intake.counts["replay_rebuilt_chunks"]
    assert fresh.intake.rejected == {"impersonation": 1} and fresh.replay.steps == sum(c.steps for c in rollout)

    # A learner that trained on the first half, checkpointed, and was killed.
    first = MBRLMethod(config, tmp_path / "first")
    half = len(rollout) // 2
    feed(first, config, rollout[:half])
    assert first.model_updates > 0
    first.run_dir = tmp_path
    write_checkpoint(first, tmp_path / "checkpoints", keep=3)
    resumed = open_method(MBRLMethod, config, tmp_path, resume=True)
    assert resumed.resumed_from == first.model_version and resumed.model_updates == first.model_updates
    assert resumed.versions()["model"] > first.model_version and resumed.versions()["policy"] > first.policy_version
    assert resumed.frozen and resumed.ppo_updates == first.ppo_updates >= 1
    assert resumed.scaler.state() == first.scaler.state() and resumed.scaler.count > 1
    assert resumed.policy_optimizer.state_dict()["state"][0]["exp_avg"].abs().sum() > 0
    for key, value in first.model.state_dict().items():
        torch.testing.assert_close(resumed.model.state_dict()[key], value)
    for key, value in first.policy.state_dict().items():
        torch.testing.assert_close(resumed.policy.state_dict()[key], value)
    assert resumed.model_optimizer.state_dict()["state"][0]["exp_avg"].abs().sum() > 0
    counts = resumed.intake.counts
    assert counts["replay_rebuilt_chunks"] == len(rollout) and len(resumed.replay) == len(rollout)
    assert counts["recovered_from_log"] == len(rollout) - half
    # Only the chunks the checkpoint had not booked are booked now; the rest refill the buffer as trained on.
    booked = {actor: outcomes["consumed"] for actor, outcomes in resumed.ledger.to_json().items()}
    expected = {}
    for chunk in rollout[half:]:
        expected.setdefault(chunk.actor, []).append(chunk.seq)
    assert booked == expected
    assert resumed.replay.fresh_steps == sum(c.steps for c in rollout[half:])
    assert resumed.intake.received_steps == sum(c.steps for c in rollout)
    # The ratio as run is the whole run's, and what the checkpoint owed is owed still, with the
    # recovered chunks' share on top.
    assert resumed.stats()["mbrl/updates_per_chunk"] == resumed.model_updates / len(rollout)
    assert resumed.credit == first.credit + 2 * (len(rollout) - half)
    # A live copy of a chunk the checkpoint had booked is a duplicate, not booked again.
    assert resumed.offer(encode(rollout[0]), key=key_of(config, rollout[0])) is None
    assert resumed.intake.rejected["duplicate"] == 1
    # It trains on from there: the owed updates of the recovered chunks.
    before = resumed.model_updates
    for _ in range(5):
        resumed.step()
    assert resumed.model_updates == before + 5


def test_mbrl_resume_books_a_chunk_the_checkpoint_had_not_received_yet(tmp_path, rollout):
    """A checkpoint written while a gap is open (m0.0 seq 3 not arrived, seq 4 booked): the
    resumed learner books seq 3 from the log like a new chunk (counted, owed its updates, fresh
    in the buffer); what the checkpoint booked on both sides of the gap refills the buffer only."""
    from zforce.common.recording import RunLog
    from zforce.learner.journal import Journal, journal_paths, merge_journals
    from zforce.learner.shell import open_method, write_checkpoint

    config = mbrl_config()
    log = RunLog(tmp_path)
    for i, chunk in enumerate(rollout):
        log.write(key_of(config, chunk), encode(chunk), log_time_ns=i + 1, publish_time_ns=i + 1)
    log.close()
    half = len(rollout) // 2
    gap = next(c for c in rollout[:half] if c.actor == "m0.0" and c.seq == 3)
    first = MBRLMethod(config, tmp_path)
    journal = Journal(tmp_path, "0", None)
    feed(first, config, [c for c in rollout[:half] if c is not gap])
    assert first.model_updates > 0 and max(first.ledger.seen["m0.0"]) > 3
    write_checkpoint(first, tmp_path / "checkpoints", keep=3, journal=journal)
    journal.close()

    resumed = open_method(MBRLMethod, config, tmp_path, resume=True)
    assert resumed.ledger.to_json()["m0.0"]["consumed"][0] == 3
    assert resumed.resolved_before["m0.0"] == 2   # the checkpoint did not pass the gap's chunk off as booked
    assert resumed.intake.counts["recovered_from_log"] == len(rollout) - half + 1
    assert resumed.intake.received_steps == sum(c.steps for c in rollout)
    assert resumed.intake.received_chunks == len(rollout)
    assert resumed.credit == first.credit + 2 * (len(rollout) - half + 1)
    assert resumed.replay.fresh_steps == sum(c.steps for c in rollout[half:]) + gap.steps
    assert resumed.behaviour_steps == collections.Counter(
        {b: sum(c.steps for c in rollout if c.behaviour == b) for b in ("mpc", "explore")})
    # Both incarnations' journals together book every chunk of the log, each once.
    journal2 = Journal(tmp_path, "1", resumed.resumed_from)
    journal2.write(resumed.ledger)
    journal2.close()
    union, _ = merge_journals(journal_paths(tmp_path))
    for actor in ("m0.0", "e0.0"):
        booked = sorted(s for seqs in union[actor].values() for s in seqs)
        assert booked == sorted(c.seq for c in rollout if c.actor == actor)
    # The chunks the checkpoint booked above the gap stay booked: a live copy is a duplicate, and
    # the next checkpoint books the actor through its last seq.
    above = next(c for c in rollout[:half] if c.actor == "m0.0" and c.seq == 4)
    assert resumed.offer(encode(above), key=key_of(config, above)) is None
    assert resumed.intake.rejected["duplicate"] == 1
    assert resumed.last_seq()["m0.0"] == max(c.seq for c in rollout if c.actor == "m0.0")


def test_mbrl_resume_gives_ppo_back_the_explore_chunks_it_had_not_used(tmp_path, rollout):
    """Explore chunks booked before the checkpoint and still waiting for a PPO batch queue for
    PPO again on --resume (from the log, in their order); one the log lacks is counted unused."""
    from zforce.common.recording import RunLog
    from zforce.learner.shell import open_method, write_checkpoint

    config = mbrl_config()
    config.ppo.batch_steps = 120
    first = MBRLMethod(config, tmp_path)
    stamped = []
    for chunk in rollout:   # as the actors made them (explore chunks by the current policy)
        if chunk.logp is not None:
            chunk = dataclasses.replace(chunk, policy_version=first.policy_version)
        stamped.append(chunk)
        assert first.offer(encode(chunk), key=key_of(config, chunk)) is not None
        first.step()
    queued = [(c.actor, c.seq) for c in first.ppo_queue]
    assert first.ppo_updates >= 1 and len(queued) >= 2
    log = RunLog(tmp_path)   # the recorder's copy, lacking the last queued chunk (lost with a log cut short)
    for i, chunk in enumerate(stamped):
        if (chunk.actor, chunk.seq) != queued[-1]:
            log.write(key_of(config, chunk), encode(chunk), log_time_ns=i + 1, publish_time_ns=i + 1)
    log.close()
    write_checkpoint(first, tmp_path / "checkpoints", keep=3)

    resumed = open_method(MBRLMethod, config, tmp_path, resume=True)
    assert [(c.actor, c.seq) for c in resumed.ppo_queue] == queued[:-1]
    counts = resumed.intake.counts
    assert counts["ppo_requeued_chunks"] == len(queued) - 1 and counts["ppo_unused_chunks"] == 1
    assert counts["recovered_from_log"] == 0 and resumed.intake.received_chunks == len(rollout)
    assert resumed.stats()["count/ppo_unused_chunks"] == 1
    # PPO trains on them as on chunks that arrived live.
    resumed.step(idle_s=100.0)
    assert resumed.ppo_updates == first.ppo_updates + 1
    assert counts["ppo_chunks"] == len(queued) - 1 and not resumed.ppo_queue


def test_mbrl_model_update_in_bfloat16(tmp_path, rollout):
    config = mbrl_config(precision="bfloat16")
    method = MBRLMethod(config, tmp_path)
    feed(method, config, rollout[:30], steps_per_chunk=2)
    assert method.model_updates > 0 and np.isfinite(method.metrics["loss/total"])
    assert all(p.dtype == torch.float32 for p in method.model.parameters())  # fp32 master weights
    assert method.stats()["mbrl/bf16"] is True


@pytest.mark.parametrize("is_native,bf16", [(False, False), (True, True)])
def test_mbrl_auto_precision_trains_in_bf16_only_where_native(tmp_path, monkeypatch, is_native, bf16):
    from zforce.common import precision
    monkeypatch.setattr(precision, "bf16_native", lambda device="cpu": is_native)
    method = MBRLMethod(mbrl_config(precision="auto"), tmp_path)
    assert method.precision == ("bfloat16" if bf16 else "float32") and method.stats()["mbrl/bf16"] is bf16


def test_pi_omega_waits_for_the_model_and_explore_chunks_without_logp_train_the_model_only(tmp_path, rollout):
    config = mbrl_config()
    method = MBRLMethod(config, tmp_path)
    explore = [c for c in rollout if c.behaviour == "explore"]
    mpc = [c for c in rollout if c.behaviour == "mpc"]
    feed(method, config, explore[:5])                     # 50 steps with log-probs: queued for PPO
    assert method.step(idle_s=100.0) is None              # no model yet: no ELBO reward, no PPO update
    assert method.ppo_updates == 0 and sum(c.steps for c in method.ppo_queue) == 50
    bare = dataclasses.replace(explore[5], logp=None)
    assert method.offer(encode(bare), key=key_of(config, bare)) is not None
    assert method.intake.counts["explore_without_logp"] == 1 and len(method.ppo_queue) == 5
    feed(method, config, mpc[:14])                        # the seed phase ends: the model trains
    assert method.frozen and method.model_updates >= 1 and method.ppo_updates == 0
    method.step(idle_s=0.0)
    assert method.ppo_updates == 0                        # 50 < ppo.batch_steps queued, not idle
    method.step(idle_s=100.0)                             # idle: the partial batch goes
    assert method.ppo_updates == 1 and method.policy_version == 1 and not method.ppo_queue
    assert method.intake.counts["ppo_steps"] == 50
    assert method.ledger.to_json()["e0.0"]["consumed"] == [c.seq for c in explore[:6]]


@pytest.mark.parametrize("model_actions", ["executed", "sampled"])
def test_the_model_sees_the_actions_the_env_executed_and_ppo_the_ones_drawn(tmp_path, rollout, monkeypatch,
                                                                            model_actions):
    """pi_omega's Gaussian draws beyond the box (Reacher-v5: +-1) are clipped by the env before it
    steps: with mbrl.model_actions = "executed" the replay, the normalisation and the exploration
    reward see them clipped, PPO the draws as recorded; "sampled" keeps them as recorded for all."""
    config = mbrl_config(model_actions=model_actions)
    method = MBRLMethod(config, tmp_path)
    # every action times 3: about two thirds of them lie outside the box
    wide = [dataclasses.replace(c, actions=3 * c.actions) for c in rollout]
    outside = {b: sum(int((np.abs(c.actions) > 1).any(-1).sum()) for c in wide if c.behaviour == b)
               for b in ("mpc", "explore")}
    assert min(outside.values()) > 0
    scored = []
    real_rewards = exploration_rewards

    def spy(model, chunks, *args, **kwargs):
        scored.extend(chunks)
        return real_rewards(model, chunks, *args, **kwargs)

    monkeypatch.setattr("zforce.learner.mbrl.exploration_rewards", spy)
    feed(method, config, wide[:30])
    method.step(idle_s=100.0)
    assert method.frozen and method.ppo_updates >= 1 and scored
    by_seq = {(c.actor, c.seq): c for c in wide}
    box = np.abs(np.concatenate([c.actions for c in method.replay.chunks])).max()
    if model_actions == "executed":
        assert box <= 1.0
        for chunk in list(method.replay.chunks) + scored:
            np.testing.assert_array_equal(chunk.actions, np.clip(by_seq[chunk.actor, chunk.seq].actions, -1, 1))
        assert float(method.model.act_std.max()) < 1.0      # the normalisation of the clipped actions
    else:
        assert box > 2.0
        for chunk in list(method.replay.chunks) + scored:
            np.testing.assert_array_equal(chunk.actions, by_seq[chunk.actor, chunk.seq].actions)
    # PPO's queue keeps the draws as recorded (their log-probs are theirs)
    for chunk in method.ppo_queue:
        np.testing.assert_array_equal(chunk.actions, by_seq[chunk.actor, chunk.seq].actions)
    stats = method.stats()
    fed = {b: sum(int((np.abs(c.actions) > 1).any(-1).sum()) for c in wide[:30] if c.behaviour == b)
           for b in ("mpc", "explore")}
    assert {b: stats[f"mbrl/outside_box_steps/{b}"] for b in fed} == fed
    # ... and they survive a checkpoint
    _, meta = method.state()
    assert meta["outside_box_steps"] == fed


def test_mbrl_resume_refuses_a_live_copy_of_a_booked_chunk_the_log_lacks(tmp_path, rollout):
    """The publisher history replays recent chunks to a resumed learner; one its checkpoint had
    booked is a duplicate even where the recorder never logged it (the rebuild cannot mark it)."""
    from zforce.common.recording import RunLog
    from zforce.learner.shell import open_method, write_checkpoint

    config = mbrl_config()
    RunLog(tmp_path).close()   # the recorder logged nothing
    first = MBRLMethod(config, tmp_path)
    half = len(rollout) // 2
    feed(first, config, rollout[:half])
    write_checkpoint(first, tmp_path / "checkpoints", keep=3)
    resumed = open_method(MBRLMethod, config, tmp_path, resume=True)
    assert resumed.intake.counts["replay_rebuilt_chunks"] == 0
    for chunk in rollout[:half]:
        assert resumed.offer(encode(chunk), key=key_of(config, chunk)) is None
    assert resumed.intake.rejected["duplicate"] == half and len(resumed.replay) == 0
    assert resumed.intake.received_chunks == half   # the checkpoint's count, not doubled
    fresh = rollout[half]
    assert resumed.offer(encode(fresh), key=key_of(config, fresh)) is not None
