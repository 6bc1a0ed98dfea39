"""PPO policies: an MLP actor with a value head and an observation normaliser, Gaussian for Box
actions (:class:`GaussianPolicy`) and categorical for Discrete(n) (:class:`CategoricalPolicy`);
:func:`make_policy` picks by the action space, :func:`policy_from_config` by the weights' kind.

Shared by actors (inference) and the learner (training), so both normalise observations with the
same statistics: the running mean and variance are buffers, and travel inside the weights.
Observations of any shape (a grid view of (7, 7, 3)) are flattened to ``obs_dim`` first.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import nn


def _mlp(sizes: list[int], out_std: float) -> nn.Sequential:
    layers: list[nn.Module] = []
    for i in range(len(sizes) - 1):
        linear = nn.Linear(sizes[i], sizes[i + 1])
        last = i == len(sizes) - 2
        nn.init.orthogonal_(linear.weight, out_std if last else math.sqrt(2))
        nn.init.zeros_(linear.bias)
        layers.append(linear)
        if not last:
            layers.append(nn.Tanh())
    return nn.Sequential(*layers)


class _MLPPolicy(nn.Module):
    """What both policies share: the value MLP, the observation normaliser, the device."""

    obs_dim: int
    obs_shape: tuple

    def _register_obs_stats(self, obs_dim: int, obs_shape) -> None:
        self.obs_dim, self.obs_shape = obs_dim, tuple(obs_shape or (obs_dim,))
        if int(np.prod(self.obs_shape)) != obs_dim:
            raise ValueError(f"obs_shape {self.obs_shape} does not hold obs_dim = {obs_dim} values")
        self.register_buffer("obs_mean", torch.zeros(obs_dim, dtype=torch.float64))
        self.register_buffer("obs_var", torch.ones(obs_dim, dtype=torch.float64))
        self.register_buffer("obs_count", torch.tensor(1e-4, dtype=torch.float64))

    @property
    def device(self) -> torch.device:
        return self.obs_mean.device

    def flat(self, obs: torch.Tensor) -> torch.Tensor:
        """(..., *obs_shape) -> (..., obs_dim)."""
        return obs.reshape(*obs.shape[:obs.dim() - len(self.obs_shape)], self.obs_dim)

    def normalize(self, obs: torch.Tensor) -> torch.Tensor:
        obs = self.flat(obs)
        scaled = (obs - self.obs_mean.to(obs.dtype)) / torch.sqrt(self.obs_var.to(obs.dtype) + 1e-8)
        return scaled.clamp(-self.obs_clip, self.obs_clip)

    @torch.no_grad()
    def update_obs_stats(self, batch: torch.Tensor) -> None:
        """Merge a batch into the running mean/variance (parallel algorithm, as gymnasium's)."""
        batch = batch.to(torch.float64).reshape(-1, self.obs_mean.shape[0])
        count = batch.shape[0]
        if count == 0:
            return
        mean, var = batch.mean(0), batch.var(0, unbiased=False)
        delta = mean - self.obs_mean
        total = self.obs_count + count
        new_mean = self.obs_mean + delta * count / total
        m2 = self.obs_var * self.obs_count + var * count + delta.square() * self.obs_count * count / total
        self.obs_mean.copy_(new_mean)
        self.obs_var.copy_(m2 / total)
        self.obs_count.copy_(total)

    def value(self, obs: torch.Tensor) -> torch.Tensor:
        return self.value_net(self.normalize(obs)).squeeze(-1)


class GaussianPolicy(_MLPPolicy):
    """pi(a | o) = N(mid + half mu(o), diag(half exp(log_std))^2), V(o) from a separate MLP.

    ``act_bounds`` (low, high): the env's action box. The network's mu and log_std live in the
    box scaled to [-1, 1] (mid, half: its centre and half-width per dimension), so that an
    untrained policy explores the whole box, not a unit ball inside it: the wheeled task's wheel
    speeds span +-20, where a unit Gaussian drove the car at a twentieth of its speed and no
    exploration ever reached a goal. For the MuJoCo boxes of [-1, 1] (and without bounds, or with
    infinite ones) it is the plain Gaussian. Actions are sampled, recorded and evaluated in the
    env's units; the scale only adds log(half) to log pi, which PPO's ratio cancels."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: list[int], init_log_std: float = 0.0,
                 obs_clip: float = 10.0, obs_shape=None, act_bounds=None):
        super().__init__()
        self.model_config = {"kind": "gaussian_mlp", "obs_dim": obs_dim, "act_dim": act_dim,
                             "hidden": list(hidden), "init_log_std": init_log_std, "obs_clip": obs_clip}
        self.obs_clip = obs_clip
        self.mean_net = _mlp([obs_dim, *hidden, act_dim], out_std=0.01)
        self.value_net = _mlp([obs_dim, *hidden, 1], out_std=1.0)
        self.log_std = nn.Parameter(torch.full((act_dim,), float(init_log_std)))
        self._register_obs_stats(obs_dim, obs_shape)
        if obs_shape is not None:
            self.model_config["obs_shape"] = list(self.obs_shape)
        mid, half = _box(act_bounds, act_dim)
        # Not in the state dict: the box travels in the config (``act_bounds``), so the weights
        # and the checkpoints of [-1, 1] policies are as before.
        self.register_buffer("act_mid", torch.as_tensor(mid, dtype=torch.float32), persistent=False)
        self.register_buffer("act_half", torch.as_tensor(half, dtype=torch.float32), persistent=False)
        if not (np.all(mid == 0) and np.all(half == 1)):
            # only where it changes anything: a [-1, 1] policy's config is as before
            self.model_config["act_bounds"] = [(mid - half).tolist(), (mid + half).tolist()]

    @classmethod
    def from_config(cls, config: dict) -> "GaussianPolicy":
        if config.get("kind") != "gaussian_mlp":
            raise ValueError(f"weights are for model kind {config.get('kind')!r}, not gaussian_mlp")
        return cls(config["obs_dim"], config["act_dim"], config["hidden"], config["init_log_std"],
                   config["obs_clip"], config.get("obs_shape"), config.get("act_bounds"))

    def distribution(self, obs: torch.Tensor) -> torch.distributions.Normal:
        mean = self.act_mid + self.act_half * self.mean_net(self.normalize(obs))
        return torch.distributions.Normal(mean, (self.act_half * self.log_std.exp()).expand_as(mean))

    def evaluate(self, obs: torch.Tensor, actions: torch.Tensor):
        """(log pi(a|o), entropy, V(o)) for training; the Gaussian written out, which is
        faster than ``torch.distributions`` for small batches."""
        normed = self.normalize(obs)
        mean = self.act_mid + self.act_half * self.mean_net(normed)
        log_std = self.log_std + self.act_half.log()
        z = (actions - mean) * torch.exp(-log_std)
        logp = (-0.5 * z.square() - log_std - 0.5 * math.log(2 * math.pi)).sum(-1)
        entropy = (log_std + 0.5 * (1.0 + math.log(2 * math.pi))).sum()
        return logp, entropy, self.value_net(normed).squeeze(-1)

    @torch.no_grad()
    def act(self, obs: np.ndarray, generator: torch.Generator | None = None,
            deterministic: bool = False, noise: torch.Tensor | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Sample actions for a batch of raw observations; returns (actions, log-probs).
        ``noise`` (batch, A): the standard-normal draws to use (else fresh ones from ``generator``):
        the action is mean + std x noise, its log-probability the Gaussian's."""
        device = self.device
        dist = self.distribution(torch.as_tensor(obs, dtype=torch.float32, device=device))
        if deterministic:
            action = dist.mean
        else:
            if noise is None:
                noise = torch.randn(dist.mean.shape, generator=generator, device=device)
            elif tuple(noise.shape) != tuple(dist.mean.shape):
                raise ValueError(f"noise of shape {tuple(noise.shape)} for actions of shape {tuple(dist.mean.shape)}")
            action = dist.mean + dist.stddev * noise.to(device)
        logp = dist.log_prob(action).sum(-1)
        return action.cpu().numpy(), logp.cpu().numpy()


class CategoricalPolicy(_MLPPolicy):
    """pi(a | o) = Categorical(softmax(logits(o))) over Discrete(n) actions, V(o) from a separate
    MLP; actions are int64 indices."""

    def __init__(self, obs_dim: int, act_n: int, hidden: list[int], obs_clip: float = 10.0, obs_shape=None):
        super().__init__()
        if act_n < 2:
            raise ValueError(f"a categorical policy needs at least 2 actions, not {act_n}")
        self.model_config = {"kind": "categorical_mlp", "obs_dim": obs_dim, "act_n": act_n,
                             "hidden": list(hidden), "obs_clip": obs_clip,
                             "obs_shape": list(obs_shape or (obs_dim,))}
        self.obs_clip = obs_clip
        self.logits_net = _mlp([obs_dim, *hidden, act_n], out_std=0.01)
        self.value_net = _mlp([obs_dim, *hidden, 1], out_std=1.0)
        self._register_obs_stats(obs_dim, obs_shape)

    @classmethod
    def from_config(cls, config: dict) -> "CategoricalPolicy":
        if config.get("kind") != "categorical_mlp":
            raise ValueError(f"weights are for model kind {config.get('kind')!r}, not categorical_mlp")
        return cls(config["obs_dim"], config["act_n"], config["hidden"], config["obs_clip"], config.get("obs_shape"))

    def log_probs(self, normed: torch.Tensor) -> torch.Tensor:
        return torch.log_softmax(self.logits_net(normed), -1)

    def evaluate(self, obs: torch.Tensor, actions: torch.Tensor):
        """(log pi(a|o), mean entropy, V(o)) for training."""
        normed = self.normalize(obs)
        log_probs = self.log_probs(normed)
        logp = log_probs.gather(-1, actions.long().unsqueeze(-1)).squeeze(-1)
        entropy = -(log_probs.exp() * log_probs).sum(-1).mean()
        return logp, entropy, self.value_net(normed).squeeze(-1)

    @torch.no_grad()
    def act(self, obs: np.ndarray, generator: torch.Generator | None = None,
            deterministic: bool = False) -> tuple[np.ndarray, np.ndarray]:
        """Sample (or, ``deterministic``, take the most likely) action indices for a batch of raw
        observations; returns (int64 actions, log-probs)."""
        log_probs = self.log_probs(self.normalize(torch.as_tensor(obs, dtype=torch.float32, device=self.device)))
        if deterministic:
            action = log_probs.argmax(-1)
        else:
            action = torch.multinomial(log_probs.exp(), 1, generator=generator).squeeze(-1)
        logp = log_probs.gather(-1, action.unsqueeze(-1)).squeeze(-1)
        return action.cpu().numpy().astype(np.int64), logp.cpu().numpy()


Policy = GaussianPolicy | CategoricalPolicy


def make_policy(spec, config) -> Policy:
    """The PPO policy for an env (common/envs.EnvSpec: the state observation's size and the
    action space, whose box the Gaussian policy is scaled to) with the sizes of ``config`` (PPOConfig)."""
    obs_dim = int(np.prod(spec.state_shape))
    shape = None if len(spec.state_shape) == 1 else spec.state_shape  # vectors: the configs as before
    if spec.discrete:
        return CategoricalPolicy(obs_dim, spec.act_n, config.hidden, config.obs_clip, shape)
    return GaussianPolicy(obs_dim, spec.act_dim, config.hidden, config.init_log_std, config.obs_clip, shape,
                          act_bounds=(spec.act_low, spec.act_high))


def _box(bounds, act_dim: int) -> tuple[np.ndarray, np.ndarray]:
    """(mid, half) per action dimension of the box ``bounds`` = (low, high); (0, 1) where a
    bound is missing or infinite. A box that is not (act_dim,) or has low >= high is a ValueError."""
    mid, half = np.zeros(act_dim), np.ones(act_dim)
    if bounds is None:
        return mid, half
    low, high = (np.asarray(b, np.float64).reshape(-1) for b in bounds)
    if low.shape != (act_dim,) or high.shape != (act_dim,):
        raise ValueError(f"action bounds of shapes {low.shape}, {high.shape} for {act_dim} action dimensions")
    finite = np.isfinite(low) & np.isfinite(high)
    if np.any(finite & ~(high > low)):
        raise ValueError(f"action bounds with low >= high: {low.tolist()}, {high.tolist()}")
    mid[finite], half[finite] = (low[finite] + high[finite]) / 2, (high[finite] - low[finite]) / 2
    return mid, half


def policy_from_config(config: dict) -> Policy:
    """The policy a weights message's or a checkpoint's model config describes; ValueError or
    KeyError for one that describes none."""
    kinds = {"gaussian_mlp": GaussianPolicy, "categorical_mlp": CategoricalPolicy}
    if config.get("kind") not in kinds:
        raise ValueError(f"weights are for model kind {config.get('kind')!r}, not a PPO policy ({', '.join(kinds)})")
    return kinds[config["kind"]].from_config(config)
