"""Long-horizon prediction (paper, section 4.2): how far into the future a model stays right,
and (:func:`trajectory_nll`) the test likelihood of whole trajectories (section 4.4, CarRacing).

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
        last = obs[:, prefix]   # o_{t-1} of the first predicted step, then the predictions
        for k in range(steps):
            step = model.imagine(state, action=actions[:, prefix + k], generator=generator, last_obs=last)
            errors[sample, k] = (step.obs - obs[:, prefix + k + 1]).square().mean().item()
            state, last = step.recurrent, step.obs
    mean = errors.mean(0)
    return {k: (float(mean[k - 1]) if k <= steps else None) for k in horizons}


@torch.no_grad()
def trajectory_nll(wrapper: NormalisedModel, dataset: Dataset, chunk_length: int, seed: int = 0,
                   batch: int = 8) -> dict[str, np.ndarray]:
    """The negative log-likelihood of each held-out trajectory, summed over its steps (and a
    frame's pixels), each term per trajectory (E,):

    - ``obs``: sum_t -log p(o_t | ...), the observation decoder's Gaussian on the normalised
      observation (frames: unit variance on [0, 255] / 255 - 0.5, the constant included);
    - ``act``: sum_t -log p(a_{t-1} | ...);
    - ``kl``: sum_t KL(q(z_t | h_{t-1}, b_t) || p(z_t | h_{t-1})), 0 for the baselines;
    - ``nll``: obs + act + kl: for the latent model the negative ELBO, an upper bound on
      -log p(o_{1:T}, a_{0:T-1} | o_0) (one posterior sample); for the recurrent decoder the
      exact -log p(o_{1:T}, a_{0:T-1} | o_0) of its autoregressive factorisation.

    Read the way the models train: consecutive chunks of ``chunk_length`` with the forward
    state carried across, in eval mode (batch norm from its running statistics)."""
    training = wrapper.training
    wrapper.eval()
    generator = torch.Generator(device=wrapper.obs_mean.device).manual_seed(seed)
    device = wrapper.obs_mean.device
    sums = {"obs": [], "act": [], "kl": []}
    try:
        for start in range(0, len(dataset.episodes), batch):
            obs, actions, mask = (t.to(device) for t in Dataset.pad(dataset.episodes[start: start + batch]))
            totals = {key: torch.zeros(obs.shape[0], device=device) for key in sums}
            state = None
            for s in range(0, actions.shape[1], chunk_length):
                e = min(s + chunk_length, actions.shape[1])
                chunk_mask = mask[:, s:e]
                out = wrapper(obs[:, s: e + 1], actions[:, s:e], state=state, generator=generator, mask=chunk_mask)
                totals["obs"] += (out.obs_nll * chunk_mask).sum(1)
                totals["act"] += (out.act_nll * chunk_mask).sum(1)
                totals["kl"] += (out.kl * chunk_mask).sum(1)
                state = out.state
            for key in sums:
                sums[key].append(totals[key].cpu().numpy())
    finally:
        wrapper.train(training)
    result = {key: np.concatenate(values).astype(np.float64) for key, values in sums.items()}
    result["nll"] = result["obs"] + result["act"] + result["kl"]
    return result
