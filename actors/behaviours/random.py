"""Uniform random actions (in the action box, or indices of a Discrete(n)): version 0, needs no
learner (first data, baselines)."""

from __future__ import annotations

import numpy as np

from zforce.actors.behaviours import BaseBehaviour, register


class RandomBehaviour(BaseBehaviour):
    name = "random"
    acts_on = "state_obs"   # only the batch size matters (also when chunks record frames)

    def __init__(self, spec, seed: int):
        self.low, self.high, self.act_n = spec.act_low, spec.act_high, spec.act_n
        self.rng = np.random.default_rng(seed)

    def act(self, obs: np.ndarray):
        if self.act_n:
            return self.rng.integers(0, self.act_n, size=obs.shape[0], dtype=np.int64), None
        actions = self.rng.uniform(self.low, self.high, size=(obs.shape[0], *self.low.shape)).astype(np.float32)
        return actions, None


@register("random")
def random_behaviour(config, spec, seed: int, fetch) -> RandomBehaviour:
    return RandomBehaviour(spec, seed)
