"""PPO on environment reward, from trajectory chunks (Schulman et al. 2017; CleanRL's settings).

Reads top to bottom: reward scaling, chunks -> padded batch, GAE, the clipped-surrogate update.

Chunks come from distributed actors, so each carries the behaviour policy's log-probabilities;
the ratio ``pi_new(a|o) / pi_behaviour(a|o)`` is taken against those, which keeps the update
correct for chunks a version or two old (the learner drops older ones). A chunk that ends
without termination (truncated episode, or cut at the chunk length) is bootstrapped with the
value of its last observation; only a terminated one bootstraps with zero.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import torch

from zforce.common.config import PPOConfig
from zforce.common.policy import Policy
from zforce.common.protocol import TrajectoryChunk


class RewardScaler:
    """Divide rewards by the running std of each stream's discounted return (as gymnasium's
    NormalizeReward), one stream per (actor, env_index), chunks fed in their sequence order."""

    def __init__(self, gamma: float, clip: float):
        self.gamma, self.clip = gamma, clip
        self.returns: dict[tuple[str, int], tuple[int, float]] = {}
        self.mean, self.var, self.count = 0.0, 1.0, 1e-4

    def _update(self, values: np.ndarray) -> None:
        mean, var, count = float(values.mean()), float(values.var()), values.size
        delta, total = mean - self.mean, self.count + count
        self.mean += delta * count / total
        self.var = (self.var * self.count + var * count + delta**2 * self.count * count / total) / total
        self.count = total

    def scale(self, chunk: TrajectoryChunk) -> np.ndarray:
        key = (chunk.actor, chunk.env_index)
        episode, running = self.returns.get(key, (chunk.episode, 0.0))
        if episode != chunk.episode:
            running = 0.0
        discounted = np.empty(chunk.steps)
        for t, reward in enumerate(chunk.rewards):
            running = running * self.gamma + float(reward)
            discounted[t] = running
        self.returns[key] = (chunk.episode, 0.0 if chunk.terminated[-1] or chunk.truncated[-1] else running)
        self._update(discounted)
        return np.clip(chunk.rewards / np.sqrt(self.var + 1e-8), -self.clip, self.clip).astype(np.float32)

    def state(self) -> dict:
        return {"mean": self.mean, "var": self.var, "count": self.count}

    def load(self, state: dict) -> None:
        self.mean, self.var, self.count = state["mean"], state["var"], state["count"]


@dataclasses.dataclass
class Batch:
    obs: torch.Tensor         # (N, *obs_shape)
    actions: torch.Tensor     # (N, act_dim) float, or (N,) int64 indices
    logp: torch.Tensor        # (N,)
    advantages: torch.Tensor  # (N,)
    returns: torch.Tensor     # (N,)
    values: torch.Tensor      # (N,)


@torch.no_grad()
def build_batch(chunks: list[TrajectoryChunk], policy: Policy, scaler: RewardScaler | None,
                config: PPOConfig, device: torch.device) -> Batch:
    """Pad chunks to (B, T), compute values and GAE(lambda), flatten the valid steps."""
    lengths = np.array([c.steps for c in chunks])
    batch, horizon = len(chunks), int(lengths.max())
    obs = np.zeros((batch, horizon + 1, *chunks[0].obs.shape[1:]), np.float32)
    rewards = np.zeros((batch, horizon), np.float32)
    mask = np.zeros((batch, horizon), bool)
    for i, chunk in enumerate(chunks):
        n = chunk.steps
        obs[i, : n + 1] = chunk.obs
        rewards[i, :n] = scaler.scale(chunk) if scaler is not None else chunk.rewards
        mask[i, :n] = True
    obs_t = torch.as_tensor(obs, device=device)
    values = policy.value(obs_t).cpu().numpy()  # (B, T+1)
    # Bootstrap value after each chunk's last step: zero only where the episode terminated.
    last_value = values[np.arange(batch), lengths] * np.array([not c.terminated[-1] for c in chunks])
    advantages = np.zeros((batch, horizon), np.float32)
    running = np.zeros(batch, np.float32)
    for t in reversed(range(horizon)):
        valid = mask[:, t]
        is_last = lengths - 1 == t
        next_value = np.where(is_last, last_value, values[:, t + 1])  # values holds T+1 columns
        delta = rewards[:, t] + config.gamma * next_value - values[:, t]
        # At a chunk's last step the recursion restarts: nothing after it is in this chunk.
        running = np.where(is_last, 0.0, running)
        running = delta + config.gamma * config.gae_lambda * running
        running = np.where(valid, running, 0.0)
        advantages[:, t] = running
    returns = advantages + values[:, :horizon]
    flat = lambda array: torch.as_tensor(array[mask], device=device)  # noqa: E731
    return Batch(
        obs=flat(obs[:, :horizon]),
        # Box: float vectors; Discrete(n): int64 indices
        actions=torch.as_tensor(np.concatenate([c.actions for c in chunks]),
                                dtype=torch.int64 if chunks[0].actions.dtype.kind == "i" else torch.float32, device=device),
        logp=torch.as_tensor(np.concatenate([c.logp for c in chunks]), dtype=torch.float32, device=device),
        advantages=flat(advantages), returns=flat(returns), values=flat(values[:, :horizon]),
    )


def update(policy: Policy, optimizer: torch.optim.Optimizer, batch: Batch, config: PPOConfig,
           generator: torch.Generator) -> dict[str, float]:
    """Epochs of shuffled minibatches of the clipped surrogate + clipped value loss - entropy."""
    n = batch.obs.shape[0]
    totals = torch.zeros(5, device=batch.obs.device)  # policy, value, entropy, approx_kl, clip_frac
    updates = 0
    for _ in range(config.epochs):
        order = torch.randperm(n, generator=generator).to(batch.obs.device)
        for start in range(0, n, config.minibatch_size):
            index = order[start: start + config.minibatch_size]
            logp, entropy, value = policy.evaluate(batch.obs[index], batch.actions[index])
            log_ratio = logp - batch.logp[index]
            ratio = log_ratio.exp()
            adv = batch.advantages[index]
            if adv.numel() > 1:
                adv = (adv - adv.mean()) / (adv.std() + 1e-8)
            policy_loss = torch.max(-adv * ratio, -adv * ratio.clamp(1 - config.clip, 1 + config.clip)).mean()
            old_value = batch.values[index]
            clipped_value = old_value + (value - old_value).clamp(-config.clip, config.clip)
            value_loss = 0.5 * torch.max((value - batch.returns[index]).square(),
                                         (clipped_value - batch.returns[index]).square()).mean()
            loss = policy_loss + config.vf_coef * value_loss - config.ent_coef * entropy
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(policy.parameters(), config.max_grad_norm, foreach=True)
            optimizer.step()
            with torch.no_grad():
                totals += torch.stack([policy_loss, value_loss, entropy, ((ratio - 1) - log_ratio).mean(),
                                       ((ratio - 1).abs() > config.clip).float().mean()])
            updates += 1
    means = (totals / max(updates, 1)).tolist()
    stats = dict(zip(("loss/policy", "loss/value", "loss/entropy", "ppo/approx_kl", "ppo/clip_frac"), means))
    variance = batch.returns.var().item()
    stats["ppo/explained_variance"] = (
        float("nan") if variance == 0 else 1 - (batch.returns - batch.values).var().item() / variance)
    if hasattr(policy, "log_std"):  # the Gaussian's; the categorical's spread is loss/entropy
        stats["ppo/log_std"] = policy.log_std.mean().item()
    return stats
