"""Actor behaviours: the registry, weights checked before adoption, per-env recurrent state,
and the actor loop's counting of refused weights (in one process, with an in-memory bus), then
a forged weights message in a real ``debug`` run."""

from __future__ import annotations

import dataclasses
import hashlib
import time

import msgpack
import numpy as np
import pytest
import torch

from zforce.actors.actor import Actor
from zforce.actors.adoption import WeightsRejected, checked_state
from zforce.actors.behaviours import REGISTRY, BaseBehaviour, make_behaviour
from zforce.actors.behaviours.imitate import ImitationBehaviour
from zforce.actors.behaviours.policy import PolicyBehaviour
from zforce.actors.behaviours.recurrent import EpisodeVersions
from zforce.common.bus import Bus, Received
from zforce.common.config import ActorConfig, BusConfig, RunConfig
from zforce.common.imitation import NormalisedModel
from zforce.common.model import LatentModel, ModelConfig
from zforce.common.policy import GaussianPolicy
from zforce.common.protocol import Weights, decode, encode
from zforce.common.recording import read_log
from zforce.common.weights import bytes_to_state, load_acting_state, state_to_bytes, to_message
from tests.helpers import ActorBus as FakeBus, final_actor_stats, free_port, kill_group, start_zforce, wait_for

REACHER_OBS, REACHER_ACT = 10, 2


def policy_weights(version: int, seed: int = 0, obs_dim: int = REACHER_OBS, hidden=(8,)) -> Weights:
    torch.manual_seed(seed)
    policy = GaussianPolicy(obs_dim, REACHER_ACT, list(hidden))
    return to_message("policy", version, policy, policy.model_config)


def forged(weights: Weights, version: int, edit) -> Weights:
    """``weights`` with its tensors changed by ``edit(state)``, a valid digest and a new version."""
    state = {k: v.clone() for k, v in bytes_to_state(weights.data).items()}
    edit(state)
    data = state_to_bytes(state)
    return dataclasses.replace(weights, version=version, data=data, sha256=hashlib.sha256(data).hexdigest())


def with_data(weights: Weights, data: bytes) -> Weights:
    return dataclasses.replace(weights, data=data, sha256=hashlib.sha256(data).hexdigest(), version=weights.version + 1)


# ----------------------------------------------------------------------------- the registry
def test_every_configurable_behaviour_is_registered_and_built_by_name():
    choices = dict((f.name, f) for f in dataclasses.fields(ActorConfig))["behaviour"].metadata["choices"]
    assert set(choices) <= set(REGISTRY)
    config = RunConfig(actor=ActorConfig(behaviour="random"))
    from zforce.common.envs import env_spec

    behaviour = make_behaviour(config, env_spec(config.env), 0, fetch=lambda stream: pytest.fail("random fetches nothing"))
    actions, logp = behaviour.act(np.zeros((3, REACHER_OBS), np.float32))
    assert actions.shape == (3, REACHER_ACT) and logp is None
    assert (behaviour.weights_stream, behaviour.version, behaviour.paced) == (None, 0, True)
    base = BaseBehaviour()  # every hook has a no-op default
    assert base.poll() is False and base.offer_weights(policy_weights(0)) is False and not base.holds_weights


# ----------------------------------------------------------------- weights checked before adoption
BAD_POLICY_WEIGHTS = {
    "non_finite": lambda w: forged(w, 5, lambda s: s["mean_net.0.weight"].__setitem__((0, 0), float("nan"))),
    "wrong_shape": lambda w: forged(w, 5, lambda s: s.__setitem__("log_std", torch.zeros(REACHER_ACT + 1))),
    "wrong_dtype": lambda w: forged(w, 5, lambda s: s.__setitem__("log_std", s["log_std"].double())),
    "wrong_tensor_names": lambda w: forged(w, 5, lambda s: s.__setitem__("extra", torch.zeros(1))),
    "bad_safetensors": lambda w: with_data(w, b"\x08\x00\x00\x00\x00\x00\x00\x00not json"),
    "wrong_model_config": lambda w: policy_weights(5, hidden=(16,)),
}


@pytest.mark.parametrize("reason", sorted(BAD_POLICY_WEIGHTS))
def test_bad_weights_are_refused_and_the_held_ones_stay(reason):
    good = policy_weights(1)
    behaviour = PolicyBehaviour.from_learner(good, "cpu", seed=0)
    before = {k: v.clone() for k, v in behaviour.policy.state_dict().items()}
    obs = np.random.default_rng(0).normal(size=(4, REACHER_OBS)).astype(np.float32)
    with pytest.raises(WeightsRejected) as refused:
        behaviour.offer_weights(BAD_POLICY_WEIGHTS[reason](good))
    assert refused.value.reason == reason
    assert behaviour.version == 1
    after = behaviour.policy.state_dict()
    assert all(torch.equal(before[k], after[k]) for k in before)  # not even half-loaded
    actions, _ = behaviour.act(obs)
    assert np.isfinite(actions).all()


def test_good_weights_are_adopted_once_and_extra_config_keys_do_not_matter():
    behaviour = PolicyBehaviour.from_learner(policy_weights(1), "cpu", seed=0)
    newer = policy_weights(2, seed=1)
    newer = dataclasses.replace(newer, config={**newer.config, "note": "the learner's own"})
    assert behaviour.offer_weights(newer) is True and behaviour.version == 2
    assert behaviour.offer_weights(newer) is False  # already held
    expected = bytes_to_state(newer.data)
    assert all(torch.equal(expected[k], v) for k, v in behaviour.policy.state_dict().items())
    # A learner resumed from an older checkpoint is followed (another sha, a lower version).
    assert behaviour.offer_weights(policy_weights(1, seed=2)) is True and behaviour.version == 1


def test_infinity_in_a_buffer_is_refused_too():
    good = policy_weights(1)
    policy = GaussianPolicy.from_config(good.config)
    with pytest.raises(WeightsRejected, match="non_finite: obs_var"):
        checked_state(forged(good, 2, lambda s: s["obs_var"].__setitem__(0, float("inf"))), policy)


# ------------------------------------------------------------ imitation: held until episode starts
SMALL_MODEL = ModelConfig(obs_dim=3, act_dim=2, embed=8, hidden=8, latent=2, mlp=8, kind="latent")


def model_weights(version: int, seed: int, config: ModelConfig = SMALL_MODEL, **extra) -> Weights:
    torch.manual_seed(seed)
    model = NormalisedModel(config)
    return to_message("model", version, model, {**model.model_config, "iteration": version, **extra})


def test_the_model_stream_carries_what_an_actor_runs_and_it_acts_as_the_learners_model():
    """weights/model leaves out the posterior, the backward LSTM and the auxiliary model (only
    the ELBO reads them; the checkpoint keeps them): half the bytes. An actor adopts it and
    acts as the learner's model does; the full state_dict offered instead is refused."""
    torch.manual_seed(3)
    config = dataclasses.replace(SMALL_MODEL, embed=16, hidden=32, latent=8, mlp=16)
    learner_model = NormalisedModel(config)
    message = to_message("model", 1, learner_model, learner_model.model_config)
    sent = bytes_to_state(message.data)
    full = learner_model.state_dict()
    skipped = set(full) - set(sent)
    assert skipped and all(k.startswith(tuple(f"model.{c}." for c in LatentModel.TRAINING_ONLY)) for k in skipped)
    assert set(sent) < set(full) and {"model.cell.weight_ih", "model.prior.net.0.weight", "obs_mean"} <= set(sent)
    full_bytes = len(state_to_bytes(full))
    assert len(message.data) < 0.6 * full_bytes, (len(message.data), full_bytes)
    behaviour = ImitationBehaviour(message, "cpu", seed=0)
    acting = behaviour.model
    recurrent = learner_model.start(torch.zeros(2, 3))
    assert all(torch.equal(a, b) for a, b in zip(recurrent, acting.start(torch.zeros(2, 3))))
    draws = [model.act(recurrent, generator=torch.Generator().manual_seed(0)) for model in (learner_model, acting)]
    assert all(torch.equal(a, b) for a, b in zip(*draws))   # the same action and z
    whole = dataclasses.replace(message, version=2, data=state_to_bytes(full),
                                sha256=hashlib.sha256(state_to_bytes(full)).hexdigest())
    with pytest.raises(WeightsRejected, match="wrong_tensor_names: unexpected"):
        checked_state(whole, acting)
    with pytest.raises(ValueError, match="not the acting state"):
        load_acting_state(acting, full)


def test_evaluation_policy_plays_each_episode_with_the_version_it_started_under():
    behaviour = ImitationBehaviour(model_weights(0, seed=0), "cpu", seed=0)
    obs = np.zeros((2, 3), np.float32)
    actions, _ = behaviour.act(obs)
    assert actions.shape == (2, 2) and behaviour.env_versions(2).tolist() == [0, 0]
    behaviour.observe(obs, np.array([False, False]), np.zeros(2, np.float32))  # mid-episode in both envs
    assert behaviour.offer_weights(model_weights(1, seed=1)) is True  # loaded at once, as the newest
    assert behaviour.version == 1 and not behaviour.holds_weights
    behaviour.act(obs)
    assert behaviour.env_versions(2).tolist() == [0, 0]  # both envs finish their episodes under v0
    behaviour.observe(obs, np.array([True, False]), np.zeros(2, np.float32))  # env 0 starts a new episode
    behaviour.act(obs)
    assert behaviour.env_versions(2).tolist() == [1, 0] and behaviour.metrics()["imitate/versions_in_play"] == 2
    behaviour.offer_weights(model_weights(2, seed=2))  # v1 is played by env 0: kept, and v0 by env 1
    assert behaviour.metrics()["imitate/versions_in_play"] == 3
    behaviour.observe(obs, np.array([False, True]), np.zeros(2, np.float32))
    behaviour.act(obs)
    assert behaviour.env_versions(2).tolist() == [1, 2] and behaviour.metrics()["imitate/versions_in_play"] == 2  # v0 dropped
    assert behaviour.paced
    behaviour.offer_weights(model_weights(3, seed=3, final=True))
    assert behaviour.version == 3 and not behaviour.paced  # the final weights play on unpaced


def test_each_env_acts_exactly_as_its_own_version_would_alone():
    """Two versions in play give each row what that version alone gives it (recurrent-policy:
    no latent draw, so the comparison is exact)."""
    config = dataclasses.replace(SMALL_MODEL, kind="recurrent-policy")
    rng = np.random.default_rng(0)
    steps = [rng.normal(size=(2, 3)).astype(np.float32) for _ in range(6)]
    mixed = ImitationBehaviour(model_weights(0, seed=0, config=config), "cpu", seed=0)
    old = ImitationBehaviour(model_weights(0, seed=0, config=config), "cpu", seed=0)   # v0 only
    new = ImitationBehaviour(model_weights(1, seed=1, config=config), "cpu", seed=0)   # v1 only
    not_done = np.array([False, False])
    mixed.act(steps[0]), old.act(steps[0])
    mixed.observe(steps[1], np.array([True, False]), np.zeros(2)), old.observe(steps[1], not_done, np.zeros(2))
    mixed.offer_weights(model_weights(1, seed=1, config=config))
    for t in range(1, 5):  # env 0: a new episode from steps[1] under v1; env 1: its v0 episode goes on
        got, _ = mixed.act(steps[t])
        assert mixed.env_versions(2).tolist() == [1, 0]
        np.testing.assert_allclose(got[1], old.act(steps[t])[0][1], rtol=0, atol=1e-6)
        np.testing.assert_allclose(got[0], new.act(steps[t])[0][0], rtol=0, atol=1e-6)
        for b in (mixed, old, new):
            b.observe(steps[t + 1], not_done, np.zeros(2))


def test_evaluation_policy_refuses_bad_weights_at_once_even_while_it_would_hold_them():
    behaviour = ImitationBehaviour(model_weights(0, seed=0), "cpu", seed=0)
    obs = np.zeros((2, 3), np.float32)
    behaviour.act(obs)
    behaviour.observe(obs, np.array([False, False]), np.zeros(2, np.float32))
    nan = forged(model_weights(1, seed=1), 1, lambda s: s["obs_std"].fill_(float("nan")))
    with pytest.raises(WeightsRejected, match="non_finite"):
        behaviour.offer_weights(nan)
    assert not behaviour.holds_weights
    other = dataclasses.replace(SMALL_MODEL, hidden=16)
    with pytest.raises(WeightsRejected, match="wrong_model_config: v1 differs in model"):
        behaviour.offer_weights(model_weights(1, seed=1, config=other))
    assert behaviour.version == 0


def test_episode_versions_restart_only_the_rows_whose_episode_ended():
    class Toy:  # h = the observation at the episode start, plus the steps since; c = the model's id
        def __init__(self, ident):
            self.ident = ident

        def start(self, obs):
            return obs[:, :1].clone(), torch.full_like(obs[:, :1], self.ident)

        def act(self, recurrent, generator=None, sample=False):
            return recurrent[0] + recurrent[1], None

        def observe(self, recurrent, obs, z):
            return recurrent[0] + 1, recurrent[1]

    episodes = EpisodeVersions(Toy(100), version=0)
    obs = torch.arange(3, dtype=torch.float32)[:, None].repeat(1, 4)     # env i sees i
    assert episodes.act(obs)[:, 0].tolist() == [100, 101, 102]
    episodes.observe(obs + 5, np.array([False, True, False]))
    episodes.add(1, Toy(200))
    assert episodes.act(obs + 5)[:, 0].tolist() == [101, 206, 103]   # env 1 restarted from its new obs, under v1
    assert episodes.versions(3).tolist() == [0, 1, 0] and set(episodes.models) == {0, 1}
    episodes.observe(obs, np.array([True, False, True]))
    episodes.act(obs)
    assert episodes.versions(3).tolist() == [1, 1, 1] and set(episodes.models) == {1}


# ---------------------------------------------------------- the actor loop counts what it refuses
class _TwoVersions(BaseBehaviour):
    """Env 0 switches from version 10 to 11 at its 4th step; env 1 stays on 20."""
    name = "two-versions"

    def __init__(self):
        self.acts = 0

    def act(self, obs):
        self.acts += 1
        return np.zeros((obs.shape[0], REACHER_ACT), np.float32), None

    def env_versions(self, n):
        return np.array([10 if self.acts < 4 else 11, 20], np.int64)


def test_actor_stamps_each_envs_own_version_on_its_chunks_and_episodes(monkeypatch):
    monkeypatch.setitem(REGISTRY, "two-versions", lambda config, spec, seed, fetch: _TwoVersions())
    config = RunConfig(actor=ActorConfig(behaviour="random", chunk_length=5))
    config.actor.behaviour = "two-versions"  # past the config's choices, straight to the registry
    config.env.num_envs = 2
    bus = FakeBus(policy_weights(1))
    actor = Actor(config, "a0.0", seed=0, bus=bus)
    try:
        for _ in range(50):  # one Reacher-v5 episode in each env
            actor.step()
    finally:
        actor.pool.close()
    chunks = [decode(p) for p in bus.sent[bus.topics.traj("a0.0")]]
    first = {c.env_index: c.policy_version for c in chunks if c.t0 == 0}
    later = {c.env_index: c.policy_version for c in chunks if c.t0 == 5}
    assert first == {0: 10, 1: 20} and later == {0: 11, 1: 20}  # a chunk: the oldest of its steps' versions
    episodes = {e.env_index: e.policy_version for e in map(decode, bus.sent[bus.topics.episodes("a0.0")])}
    assert episodes == {0: 11, 1: 20}  # an episode: its last step's version


def test_actor_counts_each_refused_weights_message_by_reason_and_keeps_acting():
    config = RunConfig(actor=ActorConfig(behaviour="ppo", chunk_length=5))
    config.env.num_envs = 2
    bus = FakeBus(policy_weights(1, hidden=(64, 64)))
    actor = Actor(config, "a0.0", seed=0, bus=bus)
    try:
        assert actor.behaviour.version == 1
        key = bus.topics.weights("policy")
        sub = bus.subscriptions[key]
        good = policy_weights(2, seed=1, hidden=(64, 64))
        nan = forged(good, 3, lambda s: s["log_std"].fill_(float("nan")))
        now = time.time_ns()
        sub.queue.extend([
            Received(key, encode(nan), now, now),
            Received(key, encode(good), 0, now, attachment_error="missing_attachment"),
            Received(key, b"\x00garbage", now, now),
            Received(key, encode(good), now, now),
        ])
        for _ in range(6):
            actor.step()
        assert actor.behaviour.version == 2 and actor.weight_updates == 1
        assert actor.rejected == {"non_finite": 1, "missing_attachment": 1, "malformed": 1}
        actor.stats(0.0)
        metrics = decode(bus.sent[bus.topics.stats("actor", "a0.0")][-1]).metrics
        assert (metrics["rejected/non_finite"], metrics["rejected/missing_attachment"], metrics["rejected/malformed"]) == (1, 1, 1)
        versions = {decode(p).policy_version for p in bus.sent[bus.topics.traj("a0.0")]}
        assert versions <= {1, 2} and 2 in versions
    finally:
        actor.pool.close()


# ------------------------------------------------------------------ a forged message in a real run
@pytest.mark.timeout(300)
def test_forged_weights_in_a_debug_run_are_refused_counted_and_the_run_completes(tmp_path):
    run_dir = tmp_path / "run"
    port = free_port()
    log_path = tmp_path / "launch.log"
    launcher = start_zforce("launch", "debug", "--run-dir", str(run_dir), "--env-steps", "6000",
                            "--set", f"launch.port={port}", log_path=log_path)
    bus = None
    forged_version = 10**6
    try:
        wait_for(lambda: "weights v" in log_path.read_text(), 90, "the run to start")
        bus = Bus(BusConfig(connect=[f"tcp/127.0.0.1:{port}"]), "debug")
        real = wait_for(lambda: next((decode(r.payload) for r in bus.query(bus.topics.latest("policy"))), None),
                        30, "the learner's weights")
        actor_stats = bus.subscribe(bus.topics.stats("actor"), capacity=4096)
        refused: dict[str, dict] = {}

        def both_refused() -> bool:
            for received in actor_stats.drain():
                metrics = decode(received.payload).metrics
                refused[decode(received.payload).id] = metrics
            return len(refused) >= 2 and all(m.get("rejected/non_finite", 0) >= 1 and m.get("rejected/wrong_shape", 0) >= 1
                                             for m in refused.values())

        evil = bus.publisher(bus.topics.weights("policy"))
        nan = forged(real, forged_version, lambda s: s["mean_net.0.weight"].fill_(float("nan")))
        wide = forged(real, forged_version + 1, lambda s: s.__setitem__("log_std", torch.zeros(7)))
        deadline = time.monotonic() + 60
        while not both_refused():  # republished until both actors said so (a ring may hold newer real weights)
            assert time.monotonic() < deadline, ("the actors never counted the forged weights", refused)
            evil.put(encode(nan))
            evil.put(encode(wide))
            time.sleep(0.5)
        assert launcher.wait(240) == 0, log_path.read_text()
    finally:
        if bus is not None:
            bus.close()
        kill_group(launcher) if launcher.poll() is None else None
    finals = final_actor_stats(run_dir)
    assert set(finals) == {"a0.0", "a1.0"}, finals
    for name, metrics in finals.items():
        assert metrics["rejected/non_finite"] >= 1 and metrics["rejected/wrong_shape"] >= 1, (name, metrics)
        assert metrics["actor/policy_version"] < forged_version, (name, metrics)
    # No actor ever acted under the forged version, and training went on through the run.
    stamped = [msgpack.unpackb(m.payload)["policy_version"] for m in read_log(run_dir, topics=["zforce/*/traj/**"])]
    assert stamped and max(stamped) < forged_version and max(stamped) >= 3
    assert "the learner finished its training budget" in log_path.read_text()
