"""The planner (planner/): the fused rollout against ``imagine``, the search's choice on
hand-made models whose candidate returns are known, refinement, budgets, bf16, the rewards
against the environments' own."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch
from torch.utils.flop_counter import FlopCounterMode

from zforce.common.config import PlannerConfig
from zforce.common.imitation import NormalisedModel
from zforce.common.model import GaussianHead, ModelConfig
from zforce.common.wheeled import REACH
from zforce.planner import (FusedRollout, Planner, Reward, kernels, macs_per_plan, macs_per_step, planner_reward,
                            require_task_reward, task_reward)
from zforce.planner import rollout as rollout_module
from zforce.planner.rewards import HalfCheetahReward, LearnedReward, WheeledReward, WheeledShapedReward


def random_model(obs_dim=5, act_dim=2, reward_head=False, seed=0, **sizes) -> NormalisedModel:
    """A random small model with non-trivial normalisation statistics."""
    torch.manual_seed(seed)
    sizes = {"embed": 16, "hidden": 16, "latent": 6, "mlp": 16, **sizes}
    model = NormalisedModel(ModelConfig(obs_dim=obs_dim, act_dim=act_dim, **sizes))
    if reward_head:  # the contract of the reward head that the model gains (model.reward_head)
        c = model.config
        model.model.reward_head = GaussianHead(c.hidden + c.latent, c.mlp, 1)
    with torch.no_grad():
        model.obs_mean.normal_()
        model.obs_std.uniform_(0.5, 2.0)
        model.act_mean.normal_()
        model.act_std.uniform_(0.5, 2.0)
    return model


def latent_readout_model(latent=3, obs_dim=3, act_dim=1) -> NormalisedModel:
    """A hand-made model whose predicted o_t equals z_t (o_t[j] = z_t[j], j < obs_dim), whatever
    h: the observation decoder's hidden pair (leaky(z), leaky(-z)) differenced. With the fixed
    prior z_t = eps_t, so every candidate's return is known from its noise."""
    config = ModelConfig(obs_dim=obs_dim, act_dim=act_dim, embed=4, hidden=4, latent=latent, mlp=2 * obs_dim)
    model = NormalisedModel(config)
    with torch.no_grad():
        for p in model.parameters():
            p.zero_()
        first, out = model.model.obs_decoder.net[0], model.model.obs_decoder.net[2]
        offset = act_dim + config.hidden                         # decoder input: [a, h, z]
        for j in range(obs_dim):
            first.weight[2 * j, offset + j] = 1.0
            first.weight[2 * j + 1, offset + j] = -1.0
            out.weight[j, 2 * j] = 1.0 / 1.01                    # leaky(x) - leaky(-x) = 1.01 x
            out.weight[j, 2 * j + 1] = -1.0 / 1.01
    return model


class ObsReward(Reward):
    """reward = sign * sum(weights * o_t): the state is each row's sign (per env)."""

    def __init__(self, weights):
        self.weights = torch.as_tensor(weights, dtype=torch.float32)

    def initial_state(self, n, sign=None, **_):
        return torch.ones(n) if sign is None else torch.as_tensor(sign, dtype=torch.float32)

    def step(self, obs, action, state):
        sign = 1.0 if state is None else state
        return sign * (obs[:, : len(self.weights)] * self.weights).sum(-1), state


class Quadratic(Reward):
    """reward = -|o_t - target|^2: a known optimum at o = target."""

    def __init__(self, target):
        self.target = torch.as_tensor(target, dtype=torch.float32)

    def step(self, obs, action, state):
        return -(obs[:, : len(self.target)] - self.target).square().sum(-1), state


class Recording(Reward):
    """Records what the rollout hands to the reward (for comparing with ``imagine``)."""

    def __init__(self):
        self.seen = []

    def step(self, obs, action, state):
        self.seen.append((obs.clone(), action.clone()))
        return obs[:, 0], state


def zero_state(model, n):
    return model.model.initial_state(n)


# ----------------------------------------------------------------------------------- rollout
def take_path(path: str, monkeypatch) -> None:
    """Make FusedRollout take ``path`` on this CPU, whatever its flags: "plain" is addmm (as on
    CUDA, and fp32 on CPUs without AVX-512), "onednn" oneDNN's packed linear (which fp32 takes
    only on CPUs with AVX-512)."""
    if path == "plain":
        monkeypatch.setattr(rollout_module, "_onednn_for", lambda dtype, device: False)
    else:
        monkeypatch.setattr(rollout_module, "_onednn_fp32", lambda: True)


@pytest.mark.parametrize("residual", [False, True], ids=["obs", "obs-delta"])
@pytest.mark.parametrize("native", [True, False], ids=["compiled-cell", "torch-cell"])
@pytest.mark.parametrize("path", ["onednn", "plain"])
@pytest.mark.parametrize("space,prior", [("latent", "sequential"), ("latent", "fixed"), ("action", "sequential")])
def test_rollout_equals_repeated_imagine(space, prior, path, native, residual, monkeypatch):
    take_path(path, monkeypatch)
    model = random_model(obs_residual=residual)
    rows, steps = 7, 5
    generator = torch.Generator().manual_seed(1)
    h, c = (0.5 * torch.randn(rows, 16, generator=generator) for _ in range(2))
    eps = torch.randn(rows, steps, 6, generator=generator)
    planned = torch.randn(rows, steps, 2, generator=generator) if space == "action" else None
    # o_0 of each row: a model with obs_residual predicts o_t - o_{t-1}; others ignore it.
    last = torch.randn(rows, 5, generator=generator) * 3.0
    reward = Recording()
    fused = FusedRollout(model, space=space, prior=prior, native=native)
    assert (fused.native is not None) == native, kernels.unavailable()  # CI's machines have a C compiler
    assert bool(fused.onednn) == (path == "onednn" and rollout_module._ONEDNN_LINEAR is not None)
    assert fused.folded == (path == "plain" and native)  # bare sgemms, the biases in the compiled loops
    result = fused.run((h, c), eps, planned, reward, obs=last)
    recurrent, worst = (h, c), 0.0
    for t in range(steps):
        if prior == "sequential":
            mean, log_var = model.model.prior(recurrent[0])
            z = mean + torch.exp(0.5 * log_var) * eps[:, t]
        else:
            z = eps[:, t]
        step = model.imagine(recurrent, z=z, action=None if planned is None else planned[:, t],
                             last_obs=last if residual else None)
        obs, action = reward.seen[t]
        expected_action = step.action if planned is None else planned[:, t]
        for got, want in ((result.latents[:, t], z), (obs, step.obs), (action, expected_action),
                          (result.actions[:, t], expected_action), (result.rewards[:, t], step.obs[:, 0])):
            worst = max(worst, (got - want).abs().max().item())
        recurrent, last = step.recurrent, step.obs
    assert worst < 1e-5
    assert torch.allclose(result.returns, result.rewards.sum(1))


def test_a_delta_model_needs_the_start_observation_and_keeps_it_in_fp32():
    """With model.obs_residual the rollout refuses to run without o_0 (or with the wrong shape),
    and in bf16 it adds the decoded deltas to o_{t-1} in fp32: a position of 1.5 m is not rounded
    to bf16's 8 mm, so o_1 - o_0 is the fp32 rollout's delta to bf16's relative error."""
    model = random_model(obs_residual=True, seed=5)
    rows, steps = 16, 4
    generator = torch.Generator().manual_seed(6)
    h, c = (0.5 * torch.randn(rows, 16, generator=generator) for _ in range(2))
    eps = torch.randn(rows, steps, 6, generator=generator)
    with pytest.raises(ValueError, match="obs_residual"):
        FusedRollout(model).run((h, c), eps, None, Recording())
    with pytest.raises(ValueError, match="obs_residual"):
        FusedRollout(model).run((h, c), eps, None, Recording(), obs=torch.zeros(rows, 4))
    with pytest.raises(ValueError, match="last_obs"):
        model.imagine((h, c), z=eps[:, 0])
    with torch.no_grad():
        model.obs_std.fill_(0.01)   # deltas of about a centimetre
    start = 1.5 + 1e-3 * torch.randn(rows, 5, generator=generator)
    want, got = Recording(), Recording()
    FusedRollout(model, precision="float32").run((h, c), eps, None, want, obs=start)
    FusedRollout(model, precision="bfloat16").run((h, c), eps, None, got, obs=start)
    delta_want, delta_got = want.seen[0][0] - start, got.seen[0][0] - start
    assert got.seen[0][0].dtype == torch.float32
    assert (delta_got - delta_want).abs().max() < 0.03 * delta_want.abs().max()
    # What o_1 held in bf16 would have given: off by a good part of the delta itself.
    rounded = (start + delta_want).bfloat16().float() - start
    assert (rounded - delta_want).abs().max() > 0.1 * delta_want.abs().max()


@pytest.mark.parametrize("native", [True, False], ids=["compiled-loops", "torch-ops"])
@pytest.mark.parametrize("path", ["onednn", "plain"])
def test_learned_reward_reads_the_head_on_h_and_z(path, native, monkeypatch):
    take_path(path, monkeypatch)
    model = random_model(reward_head=True)
    rows, steps = 5, 3
    generator = torch.Generator().manual_seed(2)
    h, c = (0.5 * torch.randn(rows, 16, generator=generator) for _ in range(2))
    eps = torch.randn(rows, steps, 6, generator=generator)
    fused = FusedRollout(model, learned=True, native=native)
    assert fused.folded == (path == "plain" and native)
    result = fused.run((h, c), eps)
    recurrent = (h, c)
    for t in range(steps):
        z = result.latents[:, t]
        expected, _ = model.model.reward_head(torch.cat([recurrent[0], z], -1))
        assert torch.allclose(result.rewards[:, t], expected[:, 0], atol=1e-5)
        recurrent = model.imagine(recurrent, z=z).recurrent
    planner = Planner(model, PlannerConfig(candidates=16, horizon=3, execute=2, reward="learned"))
    assert planner.plan(model.model.initial_state(2)).rewards.shape == (2, 3)


@pytest.mark.parametrize("space,prior,learned,sampled", [
    ("latent", "sequential", False, False), ("latent", "fixed", False, False), ("action", "sequential", False, False),
    ("latent", "sequential", True, False), ("latent", "sequential", False, True)])
def test_the_plans_multiply_adds_are_the_ones_the_rollout_does(space, prior, learned, sampled, monkeypatch):
    """macs_per_plan (the bench's compute bound counts it) against torch's FLOP counter over the
    rollout's matmuls on the plain path: T steps less the last one's recurrence, which it skips."""
    take_path("plain", monkeypatch)

    def addmm_in_place(self_shape, a_shape, b_shape, *args, out_shape=None, **kwargs):  # not in torch's table
        return 2 * a_shape[0] * a_shape[1] * b_shape[1]

    model = random_model(reward_head=learned, embed=24, hidden=12, latent=5, mlp=20)
    rows, steps = 3, 4
    fused = FusedRollout(model, space=space, prior=prior, learned=learned, native=False, sampled=sampled)
    recurrent = model.model.initial_state(rows)
    eps, planned = torch.randn(rows, steps, 5), torch.randn(rows, steps, 2) if space == "action" else None
    action_eps = torch.randn(rows, steps, 2) if sampled else None
    with FlopCounterMode(display=False, custom_mapping={torch.ops.aten.addmm_: addmm_in_place}) as counter:
        fused.run(recurrent, eps, planned, None if learned else Recording(), action_eps=action_eps)
    macs = macs_per_plan(model.config, steps, space, prior, learned, sampled)
    assert counter.get_total_flops() == 2 * rows * macs
    full = steps * macs_per_step(model.config, space, prior, learned, sampled)
    assert macs == full - 24 * 5 - 4 * 12 * (12 + 5 + 24)
    if sampled:  # the action decoder's log-variance rows: 2 x 20 more a step
        assert macs == macs_per_plan(model.config, steps, space, prior, learned) + steps * 2 * 20


def test_refused_models_and_rewards():
    with pytest.raises(ValueError, match="reward head"):
        Planner(random_model(), PlannerConfig(reward="learned"))
    with pytest.raises(ValueError, match="task_reward"):
        Planner(random_model(), PlannerConfig(reward="task"))
    baseline = NormalisedModel(ModelConfig(obs_dim=5, act_dim=2, kind="recurrent-decoder", embed=8, hidden=8, mlp=8))
    with pytest.raises(ValueError, match="latent model"):
        Planner(baseline, PlannerConfig(), reward=Recording())
    assert task_reward("Nonexistent-v0") is None
    with pytest.raises(ValueError, match="HalfCheetah-v5"):
        require_task_reward("Nonexistent-v0")


def test_planner_reward_builds_what_each_config_value_names_and_refuses_the_rest():
    """What the MPC behaviour and bench/plan_ranking.py plan with (planner.reward)."""
    goals = np.array([[1.0, 0.0], [0.0, 1.0]])
    assert type(planner_reward("task", "HalfCheetah-v5")) is HalfCheetahReward
    assert type(planner_reward("task", "zforce/WheeledGoals-v0", goals)) is WheeledReward
    shaped = planner_reward("shaped", "zforce/WheeledGoals-v0", goals)
    assert type(shaped) is WheeledShapedReward and shaped.shaped
    assert type(planner_reward("learned", "Nonexistent-v0")) is LearnedReward
    with pytest.raises(ValueError, match="reward_head = true"):
        planner_reward("task", "Nonexistent-v0")
    with pytest.raises(ValueError, match="not 'HalfCheetah-v5'"):
        planner_reward("shaped", "HalfCheetah-v5")
    with pytest.raises(ValueError, match="expected 'task', 'shaped' or 'learned'"):
        planner_reward("sparse", "HalfCheetah-v5")


# ----------------------------------------------------------------------------------- choice
def test_picks_the_best_of_known_candidates_per_env():
    """o_t = z_t = eps_t, reward = sign * o_t[0]: each candidate's return is the sum of its
    noise, known before planning; env 0 maximises it, env 1 minimises it (its own best)."""
    model = latent_readout_model()
    config = PlannerConfig(candidates=64, horizon=6, execute=4, prior="fixed")
    reward = ObsReward([1.0])
    planner = Planner(model, config, reward=reward)
    n = 2
    seed = 7
    plan = planner.plan(zero_state(model, n), reward.initial_state(n, sign=[1.0, -1.0]),
                        generator=torch.Generator().manual_seed(seed))
    eps = planner.noise((n, 64, 6, 3), torch.Generator().manual_seed(seed))  # the same draw
    returns = eps[..., 0].sum(-1) * torch.tensor([[1.0], [-1.0]])
    best = returns.argmax(1)
    for env in range(n):
        assert torch.allclose(plan.latents[env], eps[env, best[env], :4], atol=1e-6)
        assert torch.allclose(plan.rewards.sum(1)[env], returns[env, best[env]], atol=1e-5)
    assert best[0] != best[1]
    assert plan.latents.shape == (n, 4, 3) and plan.actions.shape == (n, 4, 1) and plan.rewards.shape == (n, 6)
    assert torch.allclose(plan.predicted_return, plan.rewards[:, :4].sum(1))
    assert plan.rollouts == 64 * 6


def test_envs_plan_from_their_own_states():
    """N envs with different h in one batch: each env's plan is the best of its own candidates
    rolled out from its own state, as a rollout of that env alone finds."""
    model = random_model(seed=3)
    n, m, steps = 3, 32, 4
    config = PlannerConfig(candidates=m, horizon=steps, execute=2)
    reward = ObsReward([1.0, -1.0])
    generator = torch.Generator().manual_seed(11)
    h, c = (torch.randn(n, 16, generator=generator) for _ in range(2))
    planner = Planner(model, config, reward=reward)
    plan = planner.plan((h, c), generator=torch.Generator().manual_seed(5))
    eps = planner.noise((n, m, steps, 6), torch.Generator().manual_seed(5))  # the same draw
    alone = FusedRollout(model)
    for env in range(n):
        result = alone.run((h[env].expand(m, -1), c[env].expand(m, -1)), eps[env], reward=reward)
        best = int(result.returns.argmax())
        assert torch.allclose(plan.latents[env], result.latents[best, :2], atol=1e-5)
        assert torch.allclose(plan.rewards[env], result.rewards[best], atol=1e-5)


def test_refinement_beats_shooting_on_a_quadratic_at_equal_rollouts():
    model = latent_readout_model(latent=4, obs_dim=4)
    target = [1.5, -1.0, 2.0, 0.5]
    base = dict(candidates=512, horizon=4, execute=4, prior="fixed")
    scores = {}
    for method, iterations in (("shooting", 1), ("cem", 4), ("mppi", 4)):
        planner = Planner(model, PlannerConfig(method=method, iterations=iterations, elites=16, **base),
                          reward=Quadratic(target))
        assert planner.plan(zero_state(model, 1)).rollouts == 512 * 4
        scores[method] = np.mean([planner.plan(zero_state(model, 1), generator=torch.Generator().manual_seed(s))
                                  .rewards.sum().item() for s in range(5)])
    # Shooting's best of 512 stays far from the optimum (0) in 16 dimensions; refinement closes in.
    assert scores["cem"] > 0.5 * scores["shooting"], scores
    assert scores["mppi"] > 0.5 * scores["shooting"], scores


def count_rollouts(planner):
    """Wrap the planner's rollout to count the one-step evaluations it really runs per env."""
    counted = {"steps": 0}
    run = planner.rollout.run

    def counting(recurrent, eps, *args, **kwargs):
        counted["steps"] += eps.shape[0] * eps.shape[1]
        return run(recurrent, eps, *args, **kwargs)

    planner.rollout.run = counting
    return counted


def test_every_variant_spends_the_same_rollouts():
    model = random_model()
    n, spent = 3, {}
    for name, fields in {"latent": {}, "fixed prior": {"prior": "fixed"}, "action": {"space": "action"},
                         "cem": {"method": "cem", "iterations": 3}, "mppi": {"method": "mppi", "iterations": 3},
                         "action cem": {"space": "action", "method": "cem", "iterations": 3}}.items():
        planner = Planner(model, PlannerConfig(candidates=96, horizon=5, execute=3, elites=8, **fields),
                          reward=ObsReward([1.0]), action_bounds=(-np.ones(2), np.ones(2)))
        counted = count_rollouts(planner)
        plan = planner.plan(zero_state(model, n))
        assert counted["steps"] == n * plan.rollouts
        spent[name] = plan.rollouts
        assert plan.latents.shape == (n, 3, model.config.latent)   # the best candidate's z, both spaces
        if fields.get("space") == "action":
            assert (plan.actions.abs() <= 1 + 1e-6).all()  # inside the env's bounds
    assert set(spent.values()) == {96 * 5}, spent


def test_action_space_plans_the_actions_it_returns():
    """Action space: o_t[0] = a_{t-1}[0] through a hand-set decoder; reward = o_t[0], so the best
    sequence is the one with the largest actions, and the plan returns those actions."""
    model = latent_readout_model(latent=1, obs_dim=1, act_dim=1)
    with torch.no_grad():  # read the action (decoder input 0) instead of z
        first = model.model.obs_decoder.net[0]
        first.weight.zero_()
        first.weight[0, 0], first.weight[1, 0] = 1.0, -1.0   # act_std 1: the box is +-3, clipped to +-1
    planner = Planner(model, PlannerConfig(candidates=256, horizon=3, execute=3, space="action"),
                      reward=ObsReward([1.0]), action_bounds=(np.array([-1.0]), np.array([1.0])))
    plan = planner.plan(zero_state(model, 1), generator=torch.Generator().manual_seed(0))
    assert torch.allclose(plan.rewards[0], plan.actions[0, :, 0], atol=1e-5)
    assert plan.actions.min() > 0.8 and plan.actions.max() <= 1.0  # near the top of the clipped box


@pytest.mark.parametrize("prior", ["sequential", "fixed"])
def test_action_space_returns_the_latents_its_best_candidate_was_scored_under(prior):
    """The actor executes them (actors/behaviours/mpc.py), so h follows the plan's z: under the
    fixed prior z_t = eps_t, the N(0, I) noise, not a draw from p(z | h)."""
    model = random_model()
    planner = Planner(model, PlannerConfig(candidates=32, horizon=4, execute=3, space="action", prior=prior),
                      reward=ObsReward([1.0, -1.0]), action_bounds=(-np.ones(2), np.ones(2)))
    runs = []
    run = planner.rollout.run

    def recorded(*args):
        runs.append((args[1], _kept(run(*args))))
        return runs[-1][1]

    planner.rollout.run = recorded
    plan = planner.plan(zero_state(model, 2), generator=torch.Generator().manual_seed(0))
    (eps, result), = runs
    best = result.returns.reshape(2, 32).argmax(1) + torch.arange(2) * 32
    torch.testing.assert_close(plan.latents, result.latents[best, :3])
    torch.testing.assert_close(plan.actions, result.actions[best, :3])
    if prior == "fixed":
        torch.testing.assert_close(plan.latents, eps[best, :3])


def _kept(result):
    """A copy of a rollout's result (its tensors are views of buffers the next run reuses)."""
    return type(result)(*(t.clone() for t in (result.returns, result.rewards, result.latents, result.actions)))


@pytest.mark.parametrize("space, model_actions", [("latent", "executed"), ("latent", "sampled"), ("action", "executed")])
def test_the_task_reward_is_charged_the_action_the_env_would_clip(space, model_actions):
    """The env clips an action to its bounds before charging its control cost (common/envs.py),
    so the reward reads the decoded (or planned) action clipped to the planner's bounds. The
    observation decoder reads a decoded action clipped as well where the model was trained on
    the executed actions (mbrl.model_actions = "executed"; rollout and ``imagine`` on the clipped
    action agree), as decoded where it was trained on the draws (the same observations as with
    no bounds), and a planned action (space = action) as given."""
    model = random_model()
    bound = 0.2
    reward = Recording()
    planner = Planner(model, PlannerConfig(candidates=16, horizon=3, execute=3, space=space), reward=reward,
                      action_bounds=(-bound * np.ones(2), bound * np.ones(2)), model_actions=model_actions)
    h, c = zero_state(model, 16)
    eps = torch.randn(16, 3, 6)
    planned = 3 * torch.randn(16, 3, 2) if space == "action" else None   # far outside: the rollout takes them as given
    actions = planner.rollout.run((h, c), eps, planned, reward, None, planner.bounds).actions.transpose(0, 1).clone()
    unbounded = Recording()
    free = planner.rollout.run((h, c), eps, planned, unbounded, None).actions.transpose(0, 1).clone()
    assert free.abs().max() > 2 * bound                           # the model's actions leave the bounds
    for t, (_, charged) in enumerate(reward.seen):
        torch.testing.assert_close(charged, actions[t].clamp(-bound, bound))
    if space == "latent" and model_actions == "executed":
        assert actions.abs().max() <= bound + 1e-6
        recurrent = (h, c)
        for t, (obs, _) in enumerate(reward.seen):
            mean, log_var = model.model.prior(recurrent[0])
            z = mean + torch.exp(0.5 * log_var) * eps[:, t]
            decoded = model.imagine(recurrent, z=z).action
            step = model.imagine(recurrent, z=z, action=decoded.clamp(-bound, bound))
            torch.testing.assert_close(actions[t], decoded.clamp(-bound, bound), rtol=1e-5, atol=1e-5)
            torch.testing.assert_close(obs, step.obs, rtol=1e-5, atol=1e-5)
            recurrent = step.recurrent
        assert max((obs - want).abs().max().item() for (obs, _), (want, _) in zip(reward.seen, unbounded.seen)) > 1e-3
    else:
        torch.testing.assert_close(actions, free)
        for (obs, _), (want, _) in zip(reward.seen, unbounded.seen):
            torch.testing.assert_close(obs, want)
    with pytest.raises(ValueError, match="model_actions"):
        Planner(model, PlannerConfig(space=space), reward=reward, model_actions="drawn")


def test_bf16_chooses_as_well_as_fp32():
    model = latent_readout_model()
    config = dict(candidates=256, horizon=8, execute=8, prior="fixed")
    reward = ObsReward([1.0, 0.5])
    plans = {precision: Planner(model, PlannerConfig(precision=precision, **config), reward=reward)
             .plan(zero_state(model, 2), generator=torch.Generator().manual_seed(3))
             for precision in ("float32", "bfloat16")}
    # Score the bf16 choice in fp32 (its latents are exact: they are the noise under the fixed prior).
    fp32 = FusedRollout(model, prior="fixed")
    chosen = fp32.run(zero_state(model, 2), plans["bfloat16"].latents, reward=reward).returns
    best = plans["float32"].predicted_return
    assert (chosen >= best - 0.01 * best.abs()).all(), (chosen, best)
    # On a random model the bf16 rollout tracks the fp32 one closely.
    model = random_model(seed=2)
    h, c = model.model.initial_state(64)
    eps = torch.randn(64, 10, 6)
    reward = Recording()
    r32 = FusedRollout(model).run((h, c), eps, reward=reward).returns.clone()
    bf16 = FusedRollout(model, precision="bfloat16")
    r16 = bf16.run((h, c), eps, reward=reward).returns.clone()
    assert torch.corrcoef(torch.stack([r32, r16]))[0, 1] > 0.99
    bf16.onednn = {}  # the plain path, as on a CPU without native bf16 in oneDNN
    plain = bf16.run((h, c), eps, reward=reward).returns
    assert torch.corrcoef(torch.stack([r32, plain]))[0, 1] > 0.99


@pytest.mark.parametrize("space,prior,learned", [("latent", "sequential", False), ("latent", "fixed", False),
                                                 ("action", "sequential", False), ("latent", "sequential", True)])
def test_bf16_rollout_tracks_fp32_in_every_variant(space, prior, learned):
    """Every layout the rollout builds (the stacked heads with and without the action decoder or
    the reward head; the gates over [h, z, e]) gives the fp32 rollout's rewards in bf16, on
    oneDNN's path and on the plain one."""
    model = random_model(reward_head=learned, seed=3, embed=24, hidden=32, latent=8, mlp=32)
    rows, steps = 96, 6
    generator = torch.Generator().manual_seed(4)
    h, c = (0.5 * torch.randn(rows, 32, generator=generator) for _ in range(2))
    eps = torch.randn(rows, steps, 8, generator=generator)
    planned = torch.randn(rows, steps, 2, generator=generator) if space == "action" else None
    kwargs = dict(space=space, prior=prior, learned=learned)
    want = FusedRollout(model, native=False, **kwargs).run((h, c), eps, planned, Recording()).rewards.clone()
    for native in (True, False):  # the compiled cell and prior sample, and the torch ops
        bf16 = FusedRollout(model, precision="bfloat16", native=native, **kwargs)
        assert (bf16.native is not None) == native, kernels.unavailable()
        for path in ("onednn", "plain"):
            if path == "plain":
                bf16.onednn = {}
            got = bf16.run((h, c), eps, planned, Recording()).rewards
            assert got.shape == want.shape == (rows, steps)
            assert torch.corrcoef(torch.stack([got.flatten(), want.flatten()]))[0, 1] > 0.99, (path, native)
            assert (got - want).abs().max() < 0.05 * want.abs().max() + 0.05, (path, native)


def test_set_model_rebuilds_the_fused_weights():
    model = random_model(seed=0)
    planner = Planner(model, PlannerConfig(candidates=8, horizon=3, execute=3), reward=Recording())
    newer = random_model(seed=5)
    planner.set_model(newer)
    h, c = newer.model.initial_state(8)
    eps = torch.randn(8, 3, 6)
    got = planner.rollout.run((h, c), eps, reward=Recording()).returns.clone()
    want = FusedRollout(newer).run((h, c), eps, reward=Recording()).returns
    assert torch.allclose(got, want)


# ----------------------------------------------------------------------------------- rewards
def env_transitions(env_id, steps, seed=0):
    env = gym.make(env_id)
    env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(steps):
        action = rng.uniform(env.action_space.low, env.action_space.high).astype(np.float32)
        obs, reward, terminated, truncated, info = env.step(action)
        out.append((obs, action, reward, info))
        if terminated or truncated:
            env.reset()
    env.close()
    return out


def score(reward, transitions):
    obs = torch.tensor(np.stack([t[0] for t in transitions]), dtype=torch.float32)
    action = torch.tensor(np.stack([t[1] for t in transitions]))
    return reward.step(obs, action, None)[0].numpy()


def test_reacher_reward_is_the_envs():
    transitions = env_transitions("Reacher-v5", 120)
    np.testing.assert_allclose(score(task_reward("Reacher-v5"), transitions),
                               [t[2] for t in transitions], atol=1e-5)


def test_halfcheetah_reward_tracks_the_envs():
    """The control cost is the env's; the forward term reads qvel[0] at the end of the step where
    the env uses the step's mean velocity (x_after - x_before) / dt: close, not equal."""
    transitions = env_transitions("HalfCheetah-v5", 400)
    mine = score(task_reward("HalfCheetah-v5"), transitions)
    theirs = np.array([t[2] for t in transitions])
    ctrl = np.array([t[3]["reward_ctrl"] for t in transitions])
    velocity = np.array([t[0][8] for t in transitions])
    np.testing.assert_allclose(mine - velocity, ctrl, atol=1e-5)
    assert np.corrcoef(mine, theirs)[0, 1] > 0.85
    # Over a plan's horizon (20 steps) the sums agree much better than step by step.
    windows = lambda x: x[: len(x) // 20 * 20].reshape(-1, 20).sum(1)  # noqa: E731
    assert np.abs(windows(mine) - windows(theirs)).mean() < 0.25 * np.abs(windows(theirs)).mean() + 1.0


def test_wheeled_reward_carries_the_goal_index():
    goals = np.array([[1.0, 0.0], [2.0, 0.0], [3.0, 0.0], [4.0, 0.0]])
    reward = task_reward("zforce/WheeledGoals-v0", goals=goals)
    assert isinstance(reward, WheeledReward)
    # Two candidates of one env: one drives through every goal, one stays put.
    path = torch.tensor([[0.5, 0.0], [1.0, 0.0], [2.0, 0.1], [3.0, 0.0], [3.0, 0.0], [4.0, 0.0]])
    state = reward.initial_state(1, goal_index=np.array([0])).repeat_interleave(2, 0)
    total = torch.zeros(2)
    for xy in path:
        obs = torch.zeros(2, 4)
        obs[0, :2] = xy
        r, state = reward.step(obs, torch.zeros(2, 2), state)
        total += r
    assert state.tolist() == [4, 0]
    assert total.tolist() == [1.0, 0.0]  # goal index 2 is the one rewarded
    # Started at goal 2 the first candidate is rewarded at once when it gets there.
    state = reward.initial_state(2, goal_index=[2, 3])
    obs = torch.tensor([[3.0 + 0.9 * REACH, 0.0, 0.0, 0.0], [4.0, 0.0, 0.0, 0.0]])
    r, state = reward.step(obs, torch.zeros(2, 2), state)
    assert r.tolist() == [1.0, 0.0] and state.tolist() == [3, 4]
    with pytest.raises(ValueError, match="goals"):
        task_reward("zforce/WheeledGoals-v0")


def test_wheeled_reward_is_the_envs_when_registered():
    try:
        env = gym.make("zforce/WheeledGoals-v0")
    except gym.error.Error:
        pytest.skip("zforce/WheeledGoals-v0 is not registered in this checkout")
    goals = getattr(env.unwrapped, "goals", None)
    if goals is None:
        pytest.skip("the wheeled env exposes no goals attribute")
    reward = task_reward("zforce/WheeledGoals-v0", goals=np.asarray(goals))
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    state = reward.initial_state(1)
    for _ in range(200):
        action = rng.uniform(env.action_space.low, env.action_space.high).astype(np.float32)
        obs, env_reward, terminated, truncated, _ = env.step(action)
        r, state = reward.step(torch.tensor(obs[None], dtype=torch.float32), torch.tensor(action[None]), state)
        assert r.item() == pytest.approx(env_reward)
        if terminated or truncated:
            break
    env.close()


@pytest.mark.parametrize("native", [True, False], ids=["philox", "torch-randn"])
def test_held_noise_is_ar1_over_the_steps_with_unit_marginals(native):
    """planner.noise_correlation = rho: the search's normals are AR(1) over the plan's steps
    (lag-1 correlation rho, lag-j rho^j, each step still N(0, 1), rows and dimensions
    independent); rho = 0 gives exactly the iid draws; in action space round one's draws
    stay uniform over the box and are held too."""
    model = random_model()
    rho = 0.9
    draws = {}
    for value in (0.0, rho):
        planner = Planner(model, PlannerConfig(candidates=64, horizon=12, execute=4, noise_correlation=value,
                                               native=native), reward=ObsReward([1.0]))
        draws[value] = planner.noise((4000, 12, 3), torch.Generator().manual_seed(0))
    iid, held = draws[0.0], draws[rho]
    torch.testing.assert_close(held[:, 0], iid[:, 0])          # the first step is the iid draw
    assert not torch.allclose(held[:, 1], iid[:, 1])
    flat = lambda x: x.permute(1, 0, 2).reshape(12, -1)   # noqa: E731  (step, row x dim)
    steps = flat(held)
    assert (steps.std(1) - 1).abs().max() < 0.04 and steps.mean(1).abs().max() < 0.04
    corr = torch.corrcoef(steps)
    assert abs(corr[5, 6] - rho) < 0.02 and abs(corr[2, 5] - rho ** 3) < 0.03
    assert abs(torch.corrcoef(flat(iid))[5, 6]) < 0.03
    # across rows and across dimensions: independent
    assert abs(torch.corrcoef(torch.stack([held[:, 6, 0], held[:, 6, 1]]))[0, 1]) < 0.05
    # action space: round one uniform over the box, held over the steps
    planner = Planner(model, PlannerConfig(candidates=64, horizon=12, execute=4, space="action",
                                           noise_correlation=rho, native=native),
                      reward=ObsReward([1.0]), action_bounds=(-np.ones(2), np.ones(2)))
    u = planner._sample((1, 4000, 12, 2), None, None, 0, torch.Generator().manual_seed(1))[0]
    low, high = planner.low, planner.high
    assert (u >= low).all() and (u <= high).all()
    unit = ((u - low) / (high - low)).permute(1, 0, 2).reshape(12, -1)
    assert (unit.mean(1) - 0.5).abs().max() < 0.02 and (unit.std(1) - 12 ** -0.5).abs().max() < 0.02
    assert torch.corrcoef(unit)[5, 6] > 0.8


def test_held_noise_outside_zero_to_one_is_refused():
    from zforce.common.config import ConfigError

    for bad in (-0.1, 1.0, 1.5):
        with pytest.raises(ConfigError, match="noise_correlation"):
            PlannerConfig(noise_correlation=bad)


@pytest.mark.parametrize("native", [True, False], ids=["compiled-cell", "torch-cell"])
@pytest.mark.parametrize("path", ["onednn", "plain"])
def test_sampled_actions_roll_out_as_imagine_draws_them(path, native, monkeypatch):
    """planner.action_sample: each decoded action is the action decoder's draw mean + std x
    eps^a for the candidate's own eps^a, in the rollout as in ``imagine(action_noise=)``; with
    eps^a = 0 it is the mean, as without; the rollout refuses to run without eps^a."""
    take_path(path, monkeypatch)
    model = random_model()
    rows, steps = 7, 5
    generator = torch.Generator().manual_seed(2)
    h, c = (0.5 * torch.randn(rows, 16, generator=generator) for _ in range(2))
    eps = torch.randn(rows, steps, 6, generator=generator)
    action_eps = torch.randn(rows, steps, 2, generator=generator)
    fused = FusedRollout(model, native=native, sampled=True)
    with pytest.raises(ValueError, match="action_eps"):
        fused.run((h, c), eps, None, Recording())
    reward = Recording()
    result = fused.run((h, c), eps, None, reward, action_eps=action_eps)
    recurrent, worst = (h, c), 0.0
    for t in range(steps):
        mean, log_var = model.model.prior(recurrent[0])
        z = mean + torch.exp(0.5 * log_var) * eps[:, t]
        step = model.imagine(recurrent, z=z, action_noise=action_eps[:, t])
        for got, want in ((result.actions[:, t], step.action), (reward.seen[t][0], step.obs)):
            worst = max(worst, (got - want).abs().max().item())
        recurrent = step.recurrent
    assert worst < 1e-5
    drawn = result.actions.clone()   # the result is a view of buffers the next run reuses
    mean_actions = FusedRollout(model, native=native).run((h, c), eps, None, Recording()).actions.clone()
    zero = fused.run((h, c), eps, None, Recording(), action_eps=torch.zeros(rows, steps, 2)).actions
    torch.testing.assert_close(zero, mean_actions, rtol=1e-5, atol=1e-5)
    assert (drawn - mean_actions).abs().max() > 0.1
    # With the env's bounds the draws are clipped to them, and the decoder reads them clipped.
    low, high = -0.3 * torch.ones(2), 0.3 * torch.ones(2)
    bounded = Recording()
    clipped = fused.run((h, c), eps, None, bounded, bounds=(low, high), action_eps=action_eps).actions
    torch.testing.assert_close(clipped[:, 0], drawn[:, 0].clamp(-0.3, 0.3))
    assert clipped.abs().max() <= 0.3 + 1e-6 and drawn.abs().max() > 0.3
    step = model.imagine((h, c), z=result.latents[:, 0], action=drawn[:, 0].clamp(-0.3, 0.3))
    torch.testing.assert_close(bounded.seen[0][0], step.obs, rtol=1e-5, atol=1e-5)


def test_a_sampled_plan_returns_the_noise_of_its_best_candidate():
    """The plan's action_noise is the eps^a its best candidate was scored under: re-rolling that
    candidate alone gives the plan's predicted rewards. Action space refuses action_sample."""
    from zforce.common.config import ConfigError

    model = random_model(seed=4)
    planner = Planner(model, PlannerConfig(candidates=64, horizon=5, execute=3, action_sample=True),
                      reward=ObsReward([1.0, -0.5]))
    recurrent = zero_state(model, 2)
    plan = planner.plan(recurrent, generator=torch.Generator().manual_seed(5))
    assert plan.action_noise.shape == (2, 3, 2) and plan.latents.shape == (2, 3, 6)
    assert plan.rollouts == 64 * 5
    # The best candidate replayed: its z come from the prior with its latents as given, its actions
    # from its noise; the predicted rewards of the first k steps are the plan's.
    state, rewards = recurrent, []
    for t in range(3):
        step = model.imagine(state, z=plan.latents[:, t], action_noise=plan.action_noise[:, t])
        rewards.append(step.obs[:, 0] - 0.5 * step.obs[:, 1])
        state = step.recurrent
    torch.testing.assert_close(torch.stack(rewards, 1), plan.rewards[:, :3], rtol=1e-4, atol=1e-4)
    with pytest.raises(ConfigError, match="action_sample"):
        PlannerConfig(space="action", action_sample=True)
    assert Planner(model, PlannerConfig(candidates=8, horizon=3, execute=2), reward=ObsReward([1.0])) \
        .plan(recurrent).action_noise is None


def test_bf16_sampled_actions_track_fp32():
    model = random_model(seed=3, embed=24, hidden=32, latent=8, mlp=32)
    rows, steps = 96, 6
    generator = torch.Generator().manual_seed(4)
    h, c = (0.5 * torch.randn(rows, 32, generator=generator) for _ in range(2))
    eps, action_eps = torch.randn(rows, steps, 8, generator=generator), torch.randn(rows, steps, 2, generator=generator)
    want = FusedRollout(model, native=False, sampled=True).run((h, c), eps, None, Recording(), action_eps=action_eps)
    want = want.actions.clone()
    for native in (True, False):
        got = FusedRollout(model, precision="bfloat16", native=native, sampled=True).run(
            (h, c), eps, None, Recording(), action_eps=action_eps).actions
        assert (got - want).abs().max() < 0.05 * want.abs().max() + 0.05, native
