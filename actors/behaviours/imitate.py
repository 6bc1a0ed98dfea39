"""The imitation policy as a behaviour (evaluation actors of the imitation presets).

It runs the learner's current sequence model in the real environment: for the latent model,
z_t from the prior p(z_t | h_{t-1}), the action decoder's mean for (h_{t-1}, z_t) (its mode; a
draw from it with ``actor.deterministic = false``, as the BabyAI presets play), then
h_t = f(o_t, h_{t-1}, z_t) with the real observation (paper, section 3.1); for the baselines,
their LSTM on the real observations. Each environment has its own recurrent state and plays each
episode with the version it started under; new weights are loaded at once, and each env takes
them at its next episode start (:class:`EpisodeVersions`), so chunks and episode summaries
carry each env's own version (:meth:`env_versions`). The learner's final weights (marked
``final``) are played continuously, not paced, until the learner has its final test episodes.
"""

from __future__ import annotations

import copy

import numpy as np
import torch

from zforce.actors.adoption import WeightsRejected, checked_state
from zforce.actors.behaviours import BaseBehaviour, register
from zforce.actors.behaviours.recurrent import EpisodeVersions
from zforce.common.imitation import NormalisedModel
from zforce.common.protocol import Weights
from zforce.common.weights import load_acting_state


class ImitationBehaviour(BaseBehaviour):
    name = "imitate"
    acts_on = "obs"   # what the chunks record: state vectors or frames, as the model was trained
    weights_stream = "model"

    def __init__(self, weights: Weights, device: str, seed: int, sample: bool = False):
        self.device = torch.device(device)
        self.sample = sample   # draw from the action decoder instead of taking its mode
        try:
            model = NormalisedModel.from_config(weights.config).to(self.device).eval()
        except (KeyError, TypeError, ValueError) as exc:
            raise WeightsRejected("bad_model_config", str(exc)) from None
        load_acting_state(model, checked_state(weights, model))
        self.generator = torch.Generator(device=self.device).manual_seed(seed)
        self.episodes = EpisodeVersions(model, weights.version)
        self._take(weights)

    def _take(self, weights: Weights) -> None:
        self.version, self.sha = weights.version, weights.sha256   # the newest, which new episodes start with
        # The learner's last weights: play them on without waiting (no newer version will come).
        self.final = bool(weights.config.get("final", False))

    @property
    def model(self) -> NormalisedModel:
        """The newest version's model."""
        return self.episodes.model

    @property
    def paced(self) -> bool:
        return not self.final

    def env_versions(self, n: int) -> np.ndarray:
        return self.episodes.versions(n)

    def metrics(self) -> dict:
        return {"imitate/versions_in_play": len(self.episodes.models)}

    def offer_weights(self, weights: Weights) -> bool:
        """Check the weights and load them as the newest version (True); each env plays them
        from its next episode start on."""
        if weights.sha256 == self.sha and weights.version == self.version:
            return False
        state = checked_state(weights, self.model)
        model = copy.deepcopy(self.model)
        load_acting_state(model, state)
        self.episodes.add(weights.version, model)
        self._take(weights)
        return True

    def act(self, obs: np.ndarray):
        obs_t = torch.as_tensor(obs, dtype=torch.float32, device=self.device)
        action = self.episodes.act(obs_t, generator=self.generator, sample=self.sample).cpu().numpy()
        # int64 indices for Discrete actions, else float32 vectors
        return action if action.dtype == np.int64 else action.astype(np.float32), None

    def observe(self, next_obs: np.ndarray, done: np.ndarray, rewards: np.ndarray) -> None:
        """After the env step: h_t from the real o_t; where an episode ended, the next act starts
        the new one (with the newest version)."""
        self.episodes.observe(torch.as_tensor(next_obs, dtype=torch.float32, device=self.device), done)


@register("imitate")
def imitation_behaviour(config, spec, seed: int, fetch) -> ImitationBehaviour:
    behaviour = ImitationBehaviour(fetch("model"), config.actor.device, seed, sample=not config.actor.deterministic)
    trained_on = tuple(behaviour.model.config.obs_shape)
    if trained_on != tuple(spec.obs_shape):
        raise SystemExit(f"the learner's model takes observations of shape {trained_on}, but this "
                         f"actor's env gives {tuple(spec.obs_shape)} (env.obs / env.image_size)")
    return behaviour
