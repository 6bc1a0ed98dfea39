"""Open-loop prediction error: the model rolls out from a prefix on its own predictions."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from zforce.common.imitation import Dataset, Episode, NormalisedModel
from zforce.common.model import ModelConfig
from zforce.common.config import ElboConfig
from zforce.learner.elbo import train_on_sequences
from zforce.learner.evaluation import open_loop_errors


def synthetic(n=12, steps=30, seed=0) -> Dataset:
    """A damped oscillator driven by its actions: predictable, so a model can learn it."""
    rng = np.random.default_rng(seed)
    episodes = []
    for _ in range(n):
        x = rng.normal(size=2)
        obs, actions = [x.copy()], []
        for _ in range(steps):
            a = rng.normal(size=1) * 0.3
            x = np.array([x[0] + 0.1 * x[1], x[1] - 0.1 * x[0] + a[0]])
            obs.append(x.copy())
            actions.append(a)
        episodes.append(Episode(np.array(obs, np.float32), np.array(actions, np.float32), np.zeros(steps, np.float32)))
    return Dataset(episodes, "Synthetic-v0")


@pytest.mark.parametrize("kind", ["latent", "recurrent-decoder"])
def test_open_loop_error_falls_with_training_and_reports_horizons(kind):
    torch.manual_seed(0)
    data = synthetic()
    model = NormalisedModel(ModelConfig(obs_dim=2, act_dim=1, embed=16, hidden=32, latent=4, mlp=32, kind=kind))
    model.set_statistics(data.statistics())
    before = open_loop_errors(model, data, prefix=5, horizons=[1, 10, 100], samples=2)
    assert before[100] is None  # 30-step episodes: no 100-step horizon after a 5-step prefix
    optimizer = torch.optim.Adam(model.parameters(), lr=3e-3)
    rng = np.random.default_rng(0)
    iteration = 0
    for _ in range(150):
        obs, actions, mask = data.batch(8, rng)
        iteration, _ = train_on_sequences(model, optimizer, obs, actions, ElboConfig(chunk_length=30, kl_start=1.0),
                                          iteration, mask, torch.Generator().manual_seed(iteration))
    after = open_loop_errors(model, data, prefix=5, horizons=[1, 10, 100], samples=2)
    assert np.isfinite(after[1]) and np.isfinite(after[10])
    assert after[1] < 0.5 * before[1], (before, after)


def test_recurrent_policy_cannot_predict_observations():
    data = synthetic(n=2)
    model = NormalisedModel(ModelConfig(obs_dim=2, act_dim=1, embed=8, hidden=8, latent=2, mlp=8, kind="recurrent-policy"))
    with pytest.raises(ValueError, match="predict observations"):
        open_loop_errors(model, data, prefix=2, horizons=[1])
