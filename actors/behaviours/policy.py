"""A Gaussian MLP policy (common/policy.py) as a behaviour, from one of two sources:

- ``ppo`` (:meth:`PolicyBehaviour.from_learner`): the learner's weights, fetched at start and
  then adopted from ``weights/policy`` as they arrive; any newer message from the learner wins,
  even with a lower version (a learner resumed from an older checkpoint), once it passed the
  checks of ``actors/adoption.py``.
- ``expert`` (:meth:`PolicyBehaviour.from_checkpoint`): a trained policy from a checkpoint,
  fixed for the actor's life (experts for imitation datasets), stamped with its version.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from zforce.actors.adoption import WeightsRejected, checked_state
from zforce.actors.behaviours import BaseBehaviour, register
from zforce.common.policy import GaussianPolicy
from zforce.common.protocol import Weights


class PolicyBehaviour(BaseBehaviour):
    acts_on = "state_obs"

    def __init__(self, name: str, policy: GaussianPolicy, seed: int, deterministic: bool,
                 weights_stream: str | None):
        self.name = name
        self.policy = policy
        self.device = policy.log_std.device
        self.generator = torch.Generator(device=self.device).manual_seed(seed)
        self.deterministic = deterministic
        self.weights_stream = weights_stream
        self.version, self.sha = -1, ""

    @classmethod
    def from_learner(cls, weights: Weights, device: str, seed: int) -> "PolicyBehaviour":
        try:
            policy = GaussianPolicy.from_config(weights.config).to(torch.device(device))
        except (KeyError, TypeError, ValueError) as exc:
            raise WeightsRejected("bad_model_config", str(exc)) from None
        behaviour = cls("ppo", policy, seed, deterministic=False, weights_stream="policy")
        behaviour.offer_weights(weights)
        return behaviour

    @classmethod
    def from_checkpoint(cls, checkpoint: str, device: str, seed: int, deterministic: bool) -> "PolicyBehaviour":
        from zforce.common.weights import load_checkpoint

        meta, states = load_checkpoint(Path(checkpoint), "policy")
        policy = GaussianPolicy.from_config(meta["model_config"]).to(torch.device(device))
        policy.load_state_dict(states["policy"])
        behaviour = cls("expert", policy, seed, deterministic, weights_stream=None)
        behaviour.version, behaviour.sha = meta["version"], meta["sha256"]
        return behaviour

    def offer_weights(self, weights: Weights) -> bool:
        if weights.sha256 == self.sha and weights.version == self.version:
            return False
        state = checked_state(weights, self.policy)
        self.policy.load_state_dict(state)
        self.version, self.sha = weights.version, weights.sha256
        return True

    def act(self, obs: np.ndarray):
        actions, logp = self.policy.act(obs, self.generator, deterministic=self.deterministic)
        return actions.astype(np.float32), logp.astype(np.float32)


def _check_obs(behaviour: PolicyBehaviour, spec) -> PolicyBehaviour:
    obs_dim = behaviour.policy.model_config["obs_dim"]
    if (obs_dim,) != tuple(spec.state_shape):
        raise SystemExit(f"the {behaviour.name} policy takes state vectors of size {obs_dim}, but "
                         f"{spec.env_id} gives {tuple(spec.state_shape)} (env.id)")
    return behaviour


@register("ppo")
def ppo_behaviour(config, spec, seed: int, fetch) -> PolicyBehaviour:
    return _check_obs(PolicyBehaviour.from_learner(fetch("policy"), config.actor.device, seed), spec)


@register("expert")
def expert_behaviour(config, spec, seed: int, fetch) -> PolicyBehaviour:
    return _check_obs(PolicyBehaviour.from_checkpoint(config.actor.expert, config.actor.device, seed,
                                                      config.actor.deterministic), spec)
