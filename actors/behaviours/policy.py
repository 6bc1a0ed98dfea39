"""A PPO policy (common/policy.py: Gaussian for Box actions, categorical for Discrete) as a
behaviour, from one of two sources:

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
from zforce.common.policy import CategoricalPolicy, Policy, policy_from_config
from zforce.common.protocol import Weights
from zforce.common.weights import load_acting_state


MAX_ENV_OPTIONS = 8


def env_options(config: dict) -> dict | None:
    """The reset options a policy weights message carries (learner/curriculum.py), checked:
    a small map of names to numbers or strings; WeightsRejected otherwise."""
    options = config.get("env_options")
    if options is None:
        return None
    if (not isinstance(options, dict) or len(options) > MAX_ENV_OPTIONS
            or not all(isinstance(k, str) and len(k) <= 64 and type(v) in (int, float, str) for k, v in options.items())):
        raise WeightsRejected("bad_env_options", repr(options)[:120])
    return dict(options)


class PolicyBehaviour(BaseBehaviour):
    acts_on = "state_obs"

    def __init__(self, name: str, policy: Policy, seed: int, deterministic: bool,
                 weights_stream: str | None):
        self.name = name
        self.policy = policy
        self.device = policy.device
        self.generator = torch.Generator(device=self.device).manual_seed(seed)
        self.deterministic = deterministic
        self.weights_stream = weights_stream
        self.version, self.sha = -1, ""

    @classmethod
    def from_learner(cls, weights: Weights, device: str, seed: int) -> "PolicyBehaviour":
        try:
            policy = policy_from_config(weights.config).to(torch.device(device))
        except (KeyError, TypeError, ValueError) as exc:
            raise WeightsRejected("bad_model_config", str(exc)) from None
        behaviour = cls("ppo", policy, seed, deterministic=False, weights_stream="policy")
        behaviour.offer_weights(weights)
        return behaviour

    @classmethod
    def from_checkpoint(cls, checkpoint: str, device: str, seed: int, deterministic: bool) -> "PolicyBehaviour":
        from zforce.common.weights import load_checkpoint

        meta, states = load_checkpoint(Path(checkpoint), "policy")
        policy = policy_from_config(meta["model_config"]).to(torch.device(device))
        policy.load_state_dict(states["policy"])
        behaviour = cls("expert", policy, seed, deterministic, weights_stream=None)
        behaviour.version, behaviour.sha = meta["version"], meta["sha256"]
        return behaviour

    def offer_weights(self, weights: Weights) -> bool:
        if weights.sha256 == self.sha and weights.version == self.version:
            return False
        state = checked_state(weights, self.policy)
        options = env_options(weights.config)
        load_acting_state(self.policy, state)
        self.version, self.sha = weights.version, weights.sha256
        self.env_options = options
        return True

    def act(self, obs: np.ndarray):
        actions, logp = self.policy.act(obs, self.generator, deterministic=self.deterministic)
        # Box: float32 vectors; Discrete: int64 indices, as the policy gave them
        return actions if actions.dtype == np.int64 else actions.astype(np.float32), logp.astype(np.float32)


def _check_obs(behaviour: PolicyBehaviour, spec) -> PolicyBehaviour:
    obs_shape, discrete = behaviour.policy.obs_shape, isinstance(behaviour.policy, CategoricalPolicy)
    if int(np.prod(obs_shape)) != int(np.prod(spec.state_shape)):
        raise SystemExit(f"the {behaviour.name} policy takes observations of shape {obs_shape}, but "
                         f"{spec.env_id} gives {tuple(spec.state_shape)} (env.id)")
    if discrete != spec.discrete or (discrete and behaviour.policy.model_config["act_n"] != spec.act_n):
        raise SystemExit(f"the {behaviour.name} policy's actions ({behaviour.policy.model_config.get('act_n') or 'a Box'}) "
                         f"do not fit {spec.env_id}'s ({spec.act_n or 'a Box'})")
    return behaviour


@register("ppo")
def ppo_behaviour(config, spec, seed: int, fetch) -> PolicyBehaviour:
    return _check_obs(PolicyBehaviour.from_learner(fetch("policy"), config.actor.device, seed), spec)


@register("expert")
def expert_behaviour(config, spec, seed: int, fetch) -> PolicyBehaviour:
    return _check_obs(PolicyBehaviour.from_checkpoint(config.actor.expert, config.actor.device, seed,
                                                      config.actor.deterministic), spec)
