"""Long-horizon prediction (paper, section 4.2): how far into the future a model stays right.

For each held-out episode, the model reads a prefix o_0..o_P teacher-forced (the latent model
with its posterior, as in training), then rolls out open loop: at each step it predicts the
next observation from its own state and the episode's real action, and feeds the prediction,
not the real observation, back in. The latent model samples z_t from its sequential prior
p(z_t | h_{t-1}); the recurrent decoder has no latent. The error at horizon k is the mean
squared error, in the dataset's normalised units, between the predicted and the real o_{P+k},
averaged over episodes and ``samples`` rollouts.
"""

from __future__ import annotations

import numpy as np
import torch

from zforce.common.imitation import Dataset, ImitationModel
from zforce.common.model import LatentModel, RecurrentBaseline


@torch.no_grad()
def _imagine(model, state, action: torch.Tensor, generator: torch.Generator):
    """One open-loop step: (predicted o_t, state after it), normalised units."""
    if isinstance(model, LatentModel):
        h, _ = state
        mean, log_var = model.prior(h)
        z = mean + torch.exp(0.5 * log_var) * torch.randn(mean.shape, generator=generator, device=h.device)
        predicted, _ = model.obs_decoder(torch.cat([action, h, z], -1))
        return predicted, model.cell(torch.cat([model.embed(predicted), z], -1), state)
    if isinstance(model, RecurrentBaseline) and model.obs_decoder is not None:
        predicted, _ = model.obs_decoder(torch.cat([state[0], action], -1))
        return predicted, model.observe(state, predicted)
    raise ValueError("only the latent model and the recurrent decoder predict observations")


@torch.no_grad()
def open_loop_errors(wrapper: ImitationModel, dataset: Dataset, prefix: int, horizons: list[int],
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
    obs = wrapper._obs(obs)
    actions = (actions - wrapper.act_mean) / wrapper.act_std
    errors = np.zeros((samples, steps))
    for sample in range(samples):
        if prefix > 0:
            state = model(obs[:, : prefix + 1], actions[:, :prefix], generator=generator).state
        else:
            state = model.start(obs[:, 0])
        for k in range(steps):
            predicted, state = _imagine(model, state, actions[:, prefix + k], generator)
            errors[sample, k] = (predicted - obs[:, prefix + k + 1]).square().mean().item()
    mean = errors.mean(0)
    return {k: (float(mean[k - 1]) if k <= steps else None) for k in horizons}
