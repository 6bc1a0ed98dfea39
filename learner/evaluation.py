"""Long-horizon prediction (paper, section 4.2): how far into the future a model stays right.

For each held-out episode, the model reads a prefix o_0..o_P teacher-forced (the latent model
with its posterior, as in training), then rolls out open loop: at each step it predicts the
next observation from its own state and the episode's real action, and feeds the prediction,
not the real observation, back in. The latent model samples z_t from its sequential prior
p(z_t | h_{t-1}); the recurrent decoder has no latent. Each open-loop step is the model's own
``imagine`` (common/model.py), the primitive the planner rolls out too. The error at horizon k
is the mean squared error, in the dataset's normalised units, between the predicted and the
real o_{P+k}, averaged over episodes and ``samples`` rollouts.
"""

from __future__ import annotations

import numpy as np
import torch

from zforce.common.imitation import Dataset, NormalisedModel


@torch.no_grad()
def open_loop_errors(wrapper: NormalisedModel, dataset: Dataset, prefix: int, horizons: list[int],
                     samples: int = 4, seed: int = 0) -> dict[int, float | None]:
    """Mean squared prediction error at each horizon; None where episodes are too short."""
    training = wrapper.training
    wrapper.eval()  # batch norm (pixel models) must not learn from the rollouts
    try:
        return _open_loop_errors(wrapper, dataset, prefix, horizons, samples, seed)
    finally:
        wrapper.train(training)


def _open_loop_errors(wrapper, dataset, prefix, horizons, samples, seed):
    model = wrapper.model
    device = wrapper.obs_mean.device
    generator = torch.Generator(device=device).manual_seed(seed)
    longest = max(horizons)
    episodes = [e for e in dataset.episodes if e.actions.shape[0] >= prefix + 1]
    if not episodes:
        return {k: None for k in horizons}
    steps = min(min(e.actions.shape[0] for e in episodes) - prefix, longest)
    obs = torch.from_numpy(np.stack([e.obs[: prefix + steps + 1] for e in episodes])).to(device)
    actions = torch.from_numpy(np.stack([e.actions[: prefix + steps] for e in episodes])).to(device)
    # The inner model's units: the errors are in the dataset's normalised units.
    obs = wrapper.normalise_obs(obs)
    actions = wrapper.normalise_actions(actions)
    errors = np.zeros((samples, steps))
    for sample in range(samples):
        if prefix > 0:
            state = model(obs[:, : prefix + 1], actions[:, :prefix], generator=generator).state
        else:
            state = model.start(obs[:, 0])
        for k in range(steps):
            step = model.imagine(state, action=actions[:, prefix + k], generator=generator)
            errors[sample, k] = (step.obs - obs[:, prefix + k + 1]).square().mean().item()
            state = step.recurrent
    mean = errors.mean(0)
    return {k: (float(mean[k - 1]) if k <= steps else None) for k in horizons}
