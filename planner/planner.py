"""The planner: Algorithm 1's candidate search over the fused rollout (planner/rollout.py).

Each plan draws candidates for all N envs at once as one batch of N x m rows (row = env * m +
candidate), rolls them out T = horizon steps, scores each by its summed predicted reward and
keeps the best. ``method = cem | mppi`` spend the same m candidates as ``iterations`` rounds of
m // iterations, refitting the sampling distribution between rounds; the plan returned is the
best candidate evaluated in any round.

What is searched over (``space``): in latent space the noise eps of z_t (z_t = eps_t under the
fixed prior, mu(h) + sigma(h) eps_t under the sequential one); round one draws eps ~ N(0, I),
so shooting is Algorithm 1 exactly. With ``action_sample`` (beyond the paper) also the noise
eps^a of each decoded action, a_{t-1} = mean + std eps^a of the action decoder, clipped to the
env's bounds when given (as the actor executes and records it), which the actor executes as
planned (``Plan.action_noise``). In action space the action sequences: round one uniform in
the box act_mean +- 3 act_std (the model's action statistics), clipped to the env's bounds when
given; later rounds Gaussian from the refit, clipped to the same box; z_t comes from the prior
as in latent space, not searched; the best candidate's z_1..z_k come back with its actions,
so that the actor's h follows the latents the candidate was scored under.

The task reward's action is clipped to the env's bounds (``action_bounds``), as the env clips
the action before charging its control cost; the model's observation decoder reads it clipped
as well where the model was trained on the executed actions (``model_actions = "executed"``,
mbrl.model_actions' default), else as decoded.

``Plan.rollouts`` counts one-step model evaluations per environment: rounds x candidates per
round x horizon (m x T for shooting). Every variant spends the same at the same config.
"""

from __future__ import annotations

import dataclasses

import torch

from zforce.planner.rewards import LearnedReward, Reward, learned_reward
from zforce.planner.rollout import FusedRollout


@dataclasses.dataclass
class Plan:
    """One plan for N envs; tensors on the planner's device, float32."""

    latents: torch.Tensor          # (N, k, Z): the best candidate's z_1..z_k
    actions: torch.Tensor          # (N, k, A) real units: to execute (action space) / decoded (latent)
    rewards: torch.Tensor          # (N, T): the best candidate's predicted rewards
    predicted_return: torch.Tensor  # (N,) = rewards[:, :k].sum(1)
    rollouts: int                  # one-step model evaluations per env spent on this plan
    # action_sample: the standard-normal noise of the best candidate's decoded actions (N, k, A),
    # which the actor executes with (a = mean + std x noise for h driven by the real o_t)
    action_noise: torch.Tensor | None = None


def held(eps: torch.Tensor, rho: float) -> torch.Tensor:
    """Independent standard normals (..., T, D) made AR(1) over T in place and returned:
    eps_t = rho eps_{t-1} + sqrt(1 - rho^2) xi_t, so every eps_t is still N(0, 1) and the lag-j
    correlation is rho^j. rho = 0: the draws unchanged."""
    if rho:
        scale = (1.0 - rho * rho) ** 0.5
        steps = eps.unbind(-2)
        for before, now in zip(steps, steps[1:]):
            now.mul_(scale).add_(before, alpha=rho)
    return eps


class Planner:
    """MPC with a NormalisedModel of a LatentModel (real units); see the module docstring.

    ``reward``: a planner/rewards.py Reward; None picks from ``config.reward`` ("learned": the
    model's reward head; "task": an error, since the task's reward needs the env id).
    ``action_bounds``: (low, high) arrays of the env's action space: the box of space = action,
    and what the task reward's action is clipped to. ``model_actions``: what the model was
    trained on (``mbrl.model_actions``); "executed", the actions clipped to the box, so that
    with bounds the observation decoder reads each decoded action clipped as well."""

    def __init__(self, model, config, reward: Reward | None = None, device="cpu", action_bounds=None,
                 model_actions: str = "executed"):
        if reward is None:
            if config.reward != "learned":
                raise ValueError("planner.reward = 'task' needs the task's reward: "
                                 "Planner(..., reward=task_reward(env_id, goals))")
            reward = learned_reward()
        self.config, self.reward, self.device = config, reward, torch.device(device)
        self.action_bounds = action_bounds
        self.rounds = 1 if config.method == "shooting" else config.iterations
        self.per_round = config.candidates // self.rounds
        self.rollout = FusedRollout(model, config.precision, device, config.space, config.prior,
                                    learned=isinstance(reward, LearnedReward), native=config.native,
                                    sampled=config.action_sample, model_actions=model_actions)
        self._box(model)

    def set_model(self, model) -> None:
        """New weights were loaded: rebuild the fused (and bf16) weights and the action box."""
        self.rollout.load(model)
        self._box(model)

    def _box(self, model) -> None:
        mean = model.act_mean.detach().float().to(self.device)
        half = 3 * model.act_std.detach().float().to(self.device)
        low, high = mean - half, mean + half
        self.bounds = None
        if self.action_bounds is not None:
            bound_low, bound_high = (torch.as_tensor(v, dtype=torch.float32, device=self.device).reshape(-1)
                                     for v in self.action_bounds)
            self.bounds = bound_low, bound_high
            low, high = torch.maximum(low, bound_low), torch.minimum(high, bound_high)
            high = torch.maximum(high, low)  # a box wholly outside the bounds collapses onto them
        self.low, self.high = low, high

    # ------------------------------------------------------------------------ planning
    def noise(self, shape, generator: torch.Generator | None = None) -> torch.Tensor:
        """Standard normal draws of ``shape`` (fp32) on the planner's device, a function of the
        generator's state (None: torch's default generator). On CPU with the compiled loops
        (planner/kernels.py): Philox4x32-10 keyed by one 63-bit draw from ``generator``, so that
        a seeded generator gives the same noise (torch.randn there is one serial Mersenne
        Twister, 4 % of a plan); elsewhere torch.randn. With ``noise_correlation`` rho > 0 the
        draws are AR(1) over the steps (``shape``'s second-to-last dimension): :func:`held`."""
        native = self.rollout.native
        if native is None:
            eps = torch.randn(shape, generator=generator, device=self.device)
        else:
            seed = int(torch.randint(0, 2 ** 63 - 1, (), generator=generator))
            eps = native.normal(torch.empty(shape), seed)
        return held(eps, self.config.noise_correlation)

    def _sample(self, shape, mean, std, round_index, generator):
        """Candidates (N, m', T, D) for one round: the first from the search's prior, later
        ones from the refit Gaussian (mean, std (N, 1, T, D))."""
        latent = self.config.space == "latent"
        if round_index == 0:
            if latent:
                return self.noise(shape, generator)
            if self.config.noise_correlation:
                # Uniform draws held over the steps: the correlated normals through their CDF.
                u = torch.special.ndtr(self.noise(shape, generator))
            else:
                u = torch.rand(shape, generator=generator, device=self.device)
            return self.low + (self.high - self.low) * u
        x = mean + std * self.noise(shape, generator)
        return x if latent else torch.maximum(torch.minimum(x, self.high), self.low)

    def _refit(self, candidates, scores):
        """The next round's (mean, std) from this round's candidates (N, m', T, D) and scores (N, m')."""
        cfg = self.config
        elites = min(cfg.elites, scores.shape[1])
        top, index = scores.topk(elites, dim=1)
        chosen = candidates.gather(1, index[:, :, None, None].expand(-1, -1, *candidates.shape[2:]))
        if cfg.method == "cem":
            weights = torch.full_like(top, 1.0 / elites)
        else:  # mppi, as TD-MPC2: softmax over the elites' returns, temperature in units of their std
            scale = top.std(1, keepdim=True).clamp_min(1e-6) * cfg.temperature
            weights = torch.softmax((top - top[:, :1]) / scale, dim=1)
        weights = weights[:, :, None, None]
        mean = (weights * chosen).sum(1, keepdim=True)
        std = (weights * (chosen - mean).square()).sum(1, keepdim=True).sqrt().clamp_min(cfg.min_std)
        return mean, std

    @torch.no_grad()
    def plan(self, recurrent, reward_state=None, generator: torch.Generator | None = None,
             obs: torch.Tensor | None = None) -> Plan:
        """Plan for N envs from their real states ``recurrent`` (h, c), each (N, H);
        ``reward_state`` (N, ...) the reward's state (``Reward.initial_state``; None: its default);
        ``obs`` (N, O) their current real observations, which a model with ``obs_residual``
        needs (it predicts each o_t from o_{t-1}); others ignore it."""
        cfg, c = self.config, self.rollout.config
        h, cell = (s.to(self.device, torch.float32) for s in recurrent)
        n, m, steps = h.shape[0], self.per_round, cfg.horizon
        latent = cfg.space == "latent"
        # latent space searches z's noise (and with action_sample the decoded actions' noise beside it)
        dims = (c.latent + (c.act_dim if cfg.action_sample else 0)) if latent else c.act_dim
        h_rows, c_rows = h.repeat_interleave(m, 0), cell.repeat_interleave(m, 0)
        if reward_state is None:  # the reward's own default (the wheeled task: goal 0)
            reward_state = self.reward.initial_state(n)
        state_rows = None if reward_state is None else reward_state.to(self.device).repeat_interleave(m, 0)
        obs_rows = None if obs is None or not c.obs_residual else \
            torch.as_tensor(obs, dtype=torch.float32, device=self.device).repeat_interleave(m, 0)
        best_score = torch.full((n,), -torch.inf, device=self.device)
        best_latents = torch.zeros(n, steps, c.latent, device=self.device)
        best_actions = torch.zeros(n, steps, c.act_dim, device=self.device)
        best_rewards = torch.zeros(n, steps, device=self.device)
        best_noise = torch.zeros(n, steps, c.act_dim, device=self.device) if cfg.action_sample else None
        mean = std = None
        for round_index in range(self.rounds):
            candidates = self._sample((n, m, steps, dims), mean, std, round_index, generator)
            flat = candidates.reshape(n * m, steps, dims)
            action_eps = None
            if latent:
                eps, planned = flat[..., : c.latent], None
                if cfg.action_sample:
                    action_eps = flat[..., c.latent:]
            else:
                eps = self.noise((n * m, steps, c.latent), generator)
                planned = flat
            result = self.rollout.run((h_rows, c_rows), eps, planned, self.reward, state_rows, self.bounds, obs_rows,
                                      action_eps)
            scores = result.returns.reshape(n, m)
            score, index = scores.max(1)
            rows = torch.arange(n, device=self.device) * m + index
            better = score > best_score
            best_score = torch.where(better, score, best_score)
            best_latents[better] = result.latents[rows][better]
            best_actions[better] = result.actions[rows][better]
            best_rewards[better] = result.rewards[rows][better]
            if best_noise is not None:
                best_noise[better] = action_eps[rows][better]
            if round_index + 1 < self.rounds:
                mean, std = self._refit(candidates, scores)
        k = cfg.execute
        return Plan(latents=best_latents[:, :k].clone(),
                    actions=best_actions[:, :k].clone(), rewards=best_rewards,
                    predicted_return=best_rewards[:, :k].sum(1),
                    rollouts=self.rounds * m * steps,
                    action_noise=None if best_noise is None else best_noise[:, :k].clone())
