"""The ``mpc`` behaviour (paper, Algorithm 1, in the actor): k real steps per plan, the plan's
latents executed in order, h driven by the real observations, weights adopted between plans."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from zforce.actors.behaviours.mpc import MPCBehaviour
from zforce.common.config import RunConfig, resolve
from zforce.common.envs import EnvPool
from zforce.common.imitation import NormalisedModel
from zforce.common.model import ModelConfig
from zforce.common.weights import to_message


def config(extra: tuple = (), **planner) -> RunConfig:
    overrides = ["model.embed=16", "model.hidden=16", "model.latent=4", "model.mlp=16",
                 "planner.candidates=32", "planner.horizon=6", "planner.execute=4", *extra]
    overrides += [f"planner.{k}={v!r}".replace("'", '"') for k, v in planner.items()]
    return resolve({"env": {"id": "Reacher-v5", "num_envs": 2}}, overrides)


def weights(cfg: RunConfig, pool: EnvPool, version: int = 0, seed: int = 0):
    torch.manual_seed(seed)
    model = NormalisedModel(ModelConfig.from_sizes(cfg.model, obs_dim=pool.spec.obs_shape[0],
                                                   act_dim=pool.spec.act_shape[0], kind="latent"))
    return to_message("model", version, model, model.model_config), model


class Recording:
    """Wraps the planner: every call's rows and plan."""

    def __init__(self, planner):
        self.planner, self.calls = planner, []

    def plan(self, recurrent, reward_state=None, generator=None, obs=None):
        plan = self.planner.plan(recurrent, reward_state=reward_state, generator=generator, obs=obs)
        self.calls.append((recurrent[0].shape[0], plan))
        self.obs = obs
        return plan

    def __getattr__(self, name):
        return getattr(self.planner, name)


def build(cfg: RunConfig):
    pool = EnvPool(cfg.env, 0, record_state=True)
    message, _ = weights(cfg, pool)
    behaviour = MPCBehaviour(message, cfg, pool.spec, seed=0)
    behaviour.attach(pool, None)
    behaviour.planner = Recording(behaviour.planner)
    return behaviour, pool


@pytest.mark.parametrize("residual,sampled", [(False, False), (True, False), (False, True)],
                         ids=["obs", "obs-delta", "sampled-actions"])
def test_plans_every_k_real_steps_executes_its_latents_in_order_and_real_obs_drive_h(residual, sampled):
    """(obs-delta: a model with model.obs_residual, which plans from the real o_t it is given;
    sampled-actions: planner.action_sample, each action the decoder's draw with the plan's noise.)"""
    cfg = config(("model.obs_residual=true",) * residual + ("planner.action_sample=true",) * sampled)
    behaviour, pool = build(cfg)
    assert behaviour.model.config.obs_residual is residual
    k = cfg.planner.execute
    model = behaviour.model
    for step in range(3 * k + 2):
        before = behaviour.recurrent
        obs_now = torch.as_tensor(pool.obs.copy())
        actions, logp = behaviour.act(pool.obs)
        assert logp is None and actions.shape == (2, *pool.spec.act_shape)
        assert len(behaviour.planner.calls) == step // k + 1, step   # a plan at steps 0, k, 2k, ...
        rows, plan = behaviour.planner.calls[-1]
        assert rows == 2                                               # both envs in one batched plan
        if step % k == 0:
            torch.testing.assert_close(behaviour.planner.obs, obs_now)  # the real o_t the plan starts from
        # The action is the decoder's mean for (h_{t-1}, z_t), z_t the plan's latent for this step.
        z = plan.latents[:, step % k]
        torch.testing.assert_close(behaviour.z, z)
        recurrent = behaviour.recurrent if before is None else before
        noise = plan.action_noise[:, step % k] if sampled else None
        assert (plan.action_noise is None) is not sampled
        expected = model.imagine(recurrent, z=z, last_obs=obs_now, action_noise=noise).action.numpy()
        if sampled:  # a drawn action is executed, and recorded, inside the env's box
            expected = np.clip(expected, pool.spec.act_low, pool.spec.act_high)
        if sampled:  # not the decoder's mean
            assert not np.allclose(expected, model.imagine(recurrent, z=z).action.numpy(), atol=1e-3)
        np.testing.assert_allclose(actions, expected, rtol=1e-5, atol=1e-6)
        next_obs, rewards, terminated, truncated, _ = pool.step(actions)
        predicted = model.imagine(recurrent, z=z, last_obs=obs_now).recurrent
        behaviour.observe(next_obs, terminated | truncated, rewards)
        # h_t = f(o_t, h_{t-1}, z_t) with the REAL o_t: not the state the prediction would give.
        real = model.observe(recurrent, torch.as_tensor(next_obs), z)
        torch.testing.assert_close(behaviour.recurrent[0], real[0])
        assert not torch.allclose(behaviour.recurrent[0], predicted[0])
    segments = behaviour.metrics()
    assert segments["mpc/plans"] == 4 and segments["mpc/plan_ms_p50"] > 0
    assert segments["mpc/native"] is True  # the compiled loops (CI's machines have a C compiler)
    assert segments["mpc/bf16"] is (behaviour.config.planner.precision == "bfloat16")
    assert segments["mpc/segment_real_return"] is not None and segments["mpc/segment_return_gap"] >= 0


def run_steps(behaviour, pool, count: int, seen: list) -> None:
    """``count`` real steps; ``seen`` gets env 0's (observation, executed z) of each, copied here,
    outside the behaviour (the pool overwrites its observation array every step)."""
    if not seen:
        seen.append((pool.obs[0].copy(), None))
    for _ in range(count):
        actions, _ = behaviour.act(pool.obs)
        next_obs, rewards, term, trunc, _ = pool.step(actions)
        behaviour.observe(next_obs, term | trunc, rewards)
        seen.append((next_obs[0].copy(), behaviour.z[0].clone()))


def refiltered(model, seen: list) -> torch.Tensor:
    """h of env 0 run through ``model`` over the (observation, z) pairs of ``seen``."""
    recurrent = model.start(torch.as_tensor(seen[0][0])[None])
    for obs, z in seen[1:]:
        recurrent = model.observe(recurrent, torch.as_tensor(obs)[None], z[None])
    return recurrent[0]


def test_new_weights_wait_for_the_plan_boundary_and_h_is_refiltered_under_them():
    cfg = config()
    behaviour, pool = build(cfg)
    k = cfg.planner.execute
    seen = []
    run_steps(behaviour, pool, 2, seen)  # mid-segment
    new, new_model = weights(cfg, pool, version=5, seed=1)
    assert behaviour.offer_weights(new) is False and behaviour.holds_weights  # held: mid-plan
    for _ in range(k - 2):
        assert behaviour.poll() is False
        run_steps(behaviour, pool, 1, seen)
    assert behaviour.poll() is True and behaviour.version == 5   # at the boundary: adopted
    # h is the new model's own: the episode's real observations (as the env gave them, copied
    # outside the behaviour) and executed latents re-run.
    assert len({obs.tobytes() for obs, _ in seen}) == len(seen) == k + 1   # k + 1 distinct observations
    torch.testing.assert_close(behaviour.recurrent[0][:1], refiltered(new_model, seen), rtol=1e-5, atol=1e-6)


def test_bad_weights_are_refused_and_the_held_ones_stay():
    from zforce.actors.adoption import WeightsRejected

    cfg = config()
    behaviour, pool = build(cfg)
    good = behaviour.sha
    message, _ = weights(cfg, pool, version=3)
    wrong = dataclasses.replace(to_message("model", 4, torch.nn.Linear(2, 2), message.config))
    with pytest.raises(WeightsRejected):
        behaviour.offer_weights(wrong)
    assert behaviour.sha == good and not behaviour.holds_weights


@pytest.mark.parametrize("space", ["action"])
def test_action_space_baseline_executes_the_planned_actions(space):
    cfg = config(space=space)
    behaviour, pool = build(cfg)
    actions, _ = behaviour.act(pool.obs)
    _, plan = behaviour.planner.calls[-1]
    np.testing.assert_allclose(actions, plan.actions[:, 0].numpy(), rtol=1e-6)
    # h follows the z its best candidate was scored under, not a fresh draw from the prior.
    torch.testing.assert_close(behaviour.z, plan.latents[:, 0])


def test_with_a_context_each_plan_starts_from_the_last_real_steps_only():
    cfg = config(context=3)
    behaviour, pool = build(cfg)
    k = cfg.planner.execute
    seen = []
    run_steps(behaviour, pool, 2 * k, seen)
    # the plan about to be made reads the last 3 real steps (copied outside the behaviour)
    expected = refiltered(behaviour.model, seen[-4:])
    full = behaviour.recurrent[0][:1].clone()
    behaviour.act(pool.obs)   # plans now
    torch.testing.assert_close(behaviour.planner.calls[-1][1].latents.shape[1], k)
    windowed = behaviour.recurrent[0][:1]
    torch.testing.assert_close(windowed, expected, rtol=1e-5, atol=1e-6)
    assert not torch.allclose(windowed, full)   # not the whole episode's state


def test_a_shaped_reward_is_checked_against_the_real_states_in_its_own_units():
    """planner.reward = "shaped" (the wheeled task): the plan's score includes the shaping terms
    Phi(end) - Phi(start), so each executed segment's real figure gets the same terms from the
    real states (goal index from the env), and the gap is taken against that; the env's reward,
    segment_real_return, stays the sparse one."""
    cfg = resolve({"env": {"id": "zforce/WheeledGoals-v0", "num_envs": 2}},
                  ["model.embed=16", "model.hidden=16", "model.latent=4", "model.mlp=16", "planner.candidates=32",
                   "planner.horizon=6", "planner.execute=4", 'planner.reward="shaped"'])
    behaviour, pool = build(cfg)
    reward, k = behaviour.reward, cfg.planner.execute

    def potential():
        return reward.potential(pool.obs.copy(), goal_index=[env.unwrapped.goal_index for env in pool.envs])

    expected = []
    for _ in range(3):
        start = potential()
        real = np.zeros(2)
        for _ in range(k):
            actions, _ = behaviour.act(pool.obs)
            next_obs, rewards, term, trunc, _ = pool.step(actions)
            assert not (term | trunc).any()
            behaviour.observe(next_obs, term | trunc, rewards)
            real += rewards
        shaping = potential() - start
        assert np.abs(shaping).max() > 0          # the car moved: the terms are not all 0
        expected += [(r, r + s) for r, s in zip(real, shaping)]
    # the segments come in env order at each boundary
    got = [(r, s) for _, r, s in behaviour.segments]
    np.testing.assert_allclose(got, expected, rtol=1e-5, atol=1e-5)
    metrics = behaviour.metrics()
    predicted = np.array([p for p, _, _ in behaviour.segments])
    np.testing.assert_allclose(metrics["mpc/segment_return_gap"], np.abs(predicted - np.array(expected)[:, 1]).mean(), rtol=1e-6)
    np.testing.assert_allclose(metrics["mpc/segment_real_return"], np.mean([r for r, _ in expected]), rtol=1e-6)
    np.testing.assert_allclose(metrics["mpc/segment_real_score"], np.mean([s for _, s in expected]), rtol=1e-6)
    # A segment that the episode's end cuts: the pool has reset the env, its last state's Phi is
    # gone, so the segment's real score is unknown (None) and left out of the gap; its env
    # reward still counts.
    before = len(behaviour.segments)
    for step in range(k):
        actions, _ = behaviour.act(pool.obs)
        next_obs, rewards, term, trunc, _ = pool.step(actions)
        done = term | trunc
        if step == k - 1:
            done[0] = True        # as if env 0's episode ended with the segment
        behaviour.observe(next_obs, done, rewards)
    last = list(behaviour.segments)[before:]
    assert len(last) == 2 and last[0][2] is None and last[1][2] is not None
    metrics = behaviour.metrics()
    kept = [(p, s) for p, _, s in behaviour.segments if s is not None]
    np.testing.assert_allclose(metrics["mpc/segment_return_gap"], np.mean([abs(p - s) for p, s in kept]), rtol=1e-6)
    np.testing.assert_allclose(metrics["mpc/segment_real_return"], np.mean([r for _, r, _ in behaviour.segments]), rtol=1e-6)
    pool.close()


def test_a_task_without_a_reward_function_is_refused_at_attach_with_what_to_use_instead():
    """planner.reward = "task" on an env planner/rewards.py defines no reward for: the actor
    exits saying so (the config cannot check it: common/ does not import planner/)."""
    cfg = resolve({"env": {"id": "InvertedPendulum-v5", "num_envs": 1}},
                  ["model.embed=16", "model.hidden=16", "model.latent=4", "model.mlp=16", "planner.candidates=8"])
    pool = EnvPool(cfg.env, 0)
    message, _ = weights(cfg, pool)
    behaviour = MPCBehaviour(message, cfg, pool.spec, seed=0)
    with pytest.raises(SystemExit, match="InvertedPendulum-v5 has no reward function.*planner.reward = 'learned'"):
        behaviour.attach(pool, None)
    pool.close()


@pytest.mark.parametrize("model_actions", ["executed", "sampled"])
def test_the_planner_reads_decoded_actions_as_the_model_was_trained_on_them(model_actions):
    """mbrl.model_actions says what the learner's model saw of each action; the MPC actor's
    planner gets it with the env's bounds, so that its decoder reads a decoded action clipped to
    the box where the model learned from the clipped ones (planner/rollout.py, clip_decoded)."""
    behaviour, pool = build(config((f'mbrl.model_actions="{model_actions}"',)))
    try:
        assert behaviour.planner.rollout.clip_decoded is (model_actions == "executed")
        low, high = behaviour.planner.bounds
        np.testing.assert_array_equal(low.numpy(), pool.spec.act_low)
        np.testing.assert_array_equal(high.numpy(), pool.spec.act_high)
    finally:
        pool.close()
