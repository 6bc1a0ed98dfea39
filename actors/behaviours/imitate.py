"""The imitation policy as a behaviour (evaluation actors of the imitation presets).

It runs the learner's current sequence model in the real environment: for the latent model,
z_t from the prior p(z_t | h_{t-1}), the action decoder's mean for (h_{t-1}, z_t) (its mode; a
draw from it with ``actor.deterministic = false``, as the BabyAI presets play), then
h_t = f(o_t, h_{t-1}, z_t) with the real observation (paper, section 3.1); for the baselines,
their LSTM on the real observations. Each environment has its own recurrent state, and new
weights wait for every environment's episode start (:class:`EpisodeRecurrence`). The learner's
final weights (marked ``final``) are played continuously, not paced, until the learner has its
final test episodes.
"""

from __future__ import annotations

import numpy as np
import torch

from zforce.actors.adoption import WeightsRejected, checked_state
from zforce.actors.behaviours import BaseBehaviour, register
from zforce.actors.behaviours.recurrent import EpisodeRecurrence
from zforce.common.imitation import NormalisedModel
from zforce.common.protocol import Weights


class ImitationBehaviour(BaseBehaviour):
    name = "imitate"
    acts_on = "obs"   # what the chunks record: state vectors or frames, as the model was trained
    weights_stream = "model"

    def __init__(self, weights: Weights, device: str, seed: int, sample: bool = False):
        self.device = torch.device(device)
        self.sample = sample   # draw from the action decoder instead of taking its mode
        try:
            self.model = NormalisedModel.from_config(weights.config).to(self.device).eval()
        except (KeyError, TypeError, ValueError) as exc:
            raise WeightsRejected("bad_model_config", str(exc)) from None
        self.generator = torch.Generator(device=self.device).manual_seed(seed)
        self.version, self.sha = -1, ""
        self.final = False
        self.episodes = EpisodeRecurrence()
        self.z = None
        self._load(weights, checked_state(weights, self.model))

    def _load(self, weights: Weights, state: dict) -> None:
        self.model.load_state_dict(state)
        self.version, self.sha = weights.version, weights.sha256
        # The learner's last weights: play them on without waiting (no newer version will come).
        self.final = bool(weights.config.get("final", False))

    @property
    def paced(self) -> bool:
        return not self.final

    @property
    def holds_weights(self) -> bool:
        return self.episodes.holding

    def offer_weights(self, weights: Weights) -> bool:
        """Check the weights now; load them if every env is at an episode start, else hold
        them until that happens (:meth:`poll`)."""
        if weights.sha256 == self.sha and weights.version == self.version:
            return False
        self.episodes.hold((weights, checked_state(weights, self.model)))
        return self.poll()

    def poll(self) -> bool:
        held = self.episodes.release()
        if held is None:
            return False
        self._load(*held)
        return True

    def act(self, obs: np.ndarray):
        obs_t = torch.as_tensor(obs, dtype=torch.float32, device=self.device)
        recurrent = self.episodes.current(self.model.start, obs_t)
        action, self.z = self.model.act(recurrent, generator=self.generator, sample=self.sample)
        action = action.cpu().numpy()  # int64 indices for Discrete actions, else float32 vectors
        return action if action.dtype == np.int64 else action.astype(np.float32), None

    def observe(self, next_obs: np.ndarray, done: np.ndarray, rewards: np.ndarray) -> None:
        """After the env step: h_t from the real o_t; a fresh state where an episode restarted."""
        obs_t = torch.as_tensor(next_obs, dtype=torch.float32, device=self.device)
        advanced = self.model.observe(self.episodes.recurrent, obs_t, self.z)
        self.episodes.advance(advanced, obs_t, done, self.model.start)


@register("imitate")
def imitation_behaviour(config, spec, seed: int, fetch) -> ImitationBehaviour:
    behaviour = ImitationBehaviour(fetch("model"), config.actor.device, seed, sample=not config.actor.deterministic)
    trained_on = tuple(behaviour.model.config.obs_shape)
    if trained_on != tuple(spec.obs_shape):
        raise SystemExit(f"the learner's model takes observations of shape {trained_on}, but this "
                         f"actor's env gives {tuple(spec.obs_shape)} (env.obs / env.image_size)")
    return behaviour
