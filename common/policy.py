"""The PPO exploration policy: a Gaussian MLP actor with a value head and observation normaliser.

Shared by actors (inference) and the learner (training), so both normalise observations with the
same statistics: the running mean and variance are buffers, and travel inside the weights.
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


class GaussianPolicy(nn.Module):
    """pi(a | o) = N(mu(o), diag(exp(log_std))^2), V(o) from a separate MLP."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: list[int], init_log_std: float = 0.0,
                 obs_clip: float = 10.0):
        super().__init__()
        self.model_config = {"kind": "gaussian_mlp", "obs_dim": obs_dim, "act_dim": act_dim,
                             "hidden": list(hidden), "init_log_std": init_log_std, "obs_clip": obs_clip}
        self.obs_clip = obs_clip
        self.mean_net = _mlp([obs_dim, *hidden, act_dim], out_std=0.01)
        self.value_net = _mlp([obs_dim, *hidden, 1], out_std=1.0)
        self.log_std = nn.Parameter(torch.full((act_dim,), float(init_log_std)))
        self.register_buffer("obs_mean", torch.zeros(obs_dim, dtype=torch.float64))
        self.register_buffer("obs_var", torch.ones(obs_dim, dtype=torch.float64))
        self.register_buffer("obs_count", torch.tensor(1e-4, dtype=torch.float64))

    @classmethod
    def from_config(cls, config: dict) -> "GaussianPolicy":
        if config.get("kind") != "gaussian_mlp":
            raise ValueError(f"weights are for model kind {config.get('kind')!r}, not gaussian_mlp")
        return cls(config["obs_dim"], config["act_dim"], config["hidden"], config["init_log_std"],
                   config["obs_clip"])

    def normalize(self, obs: torch.Tensor) -> torch.Tensor:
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

    def distribution(self, obs: torch.Tensor) -> torch.distributions.Normal:
        mean = self.mean_net(self.normalize(obs))
        return torch.distributions.Normal(mean, self.log_std.exp().expand_as(mean))

    def evaluate(self, obs: torch.Tensor, actions: torch.Tensor):
        """(log pi(a|o), entropy, V(o)) for training; the Gaussian written out, which is
        faster than ``torch.distributions`` for small batches."""
        normed = self.normalize(obs)
        mean = self.mean_net(normed)
        log_std = self.log_std
        z = (actions - mean) * torch.exp(-log_std)
        logp = (-0.5 * z.square() - log_std - 0.5 * math.log(2 * math.pi)).sum(-1)
        entropy = (log_std + 0.5 * (1.0 + math.log(2 * math.pi))).sum()
        return logp, entropy, self.value_net(normed).squeeze(-1)

    def value(self, obs: torch.Tensor) -> torch.Tensor:
        return self.value_net(self.normalize(obs)).squeeze(-1)

    @torch.no_grad()
    def act(self, obs: np.ndarray, generator: torch.Generator | None = None,
            deterministic: bool = False) -> tuple[np.ndarray, np.ndarray]:
        """Sample actions for a batch of raw observations; returns (actions, log-probs)."""
        device = self.log_std.device
        dist = self.distribution(torch.as_tensor(obs, dtype=torch.float32, device=device))
        if deterministic:
            action = dist.mean
        else:
            noise = torch.randn(dist.mean.shape, generator=generator, device=device)
            action = dist.mean + dist.stddev * noise
        logp = dist.log_prob(action).sum(-1)
        return action.cpu().numpy(), logp.cpu().numpy()
