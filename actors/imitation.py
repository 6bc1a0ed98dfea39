"""The imitation policy as an actor behaviour (evaluation actors of the imitation presets).

It runs the learner's current sequence model in the real environment: for the latent model,
z_t from the prior p(z_t | h_{t-1}), the action decoder's mean for (h_{t-1}, z_t), then
h_t = f(o_t, h_{t-1}, z_t) with the real observation (paper, section 3.1); for the baselines,
their LSTM on the real observations. Each environment has its own recurrent state. New weights
are adopted only when every environment is at the start of an episode (MuJoCo episodes have a
fixed length, so the actor's envs stay in step), so that each episode is played by one model
version and its return is that version's test return. The learner's final weights (marked
``final``) are played continuously, not paced, until the learner has its final test episodes.
"""

from __future__ import annotations

import logging

import numpy as np
import torch

from zforce.common.imitation import ImitationModel
from zforce.common.protocol import Weights
from zforce.common.weights import bytes_to_state

log = logging.getLogger(__name__)


class ImitationBehaviour:
    name = "imitate"
    acts_on = "obs"   # what the chunks record: state vectors or frames, as the model was trained

    def __init__(self, weights: Weights, device: str, seed: int):
        self.device = torch.device(device)
        self.model = ImitationModel.from_config(weights.config).to(self.device).eval()
        self.generator = torch.Generator(device=self.device).manual_seed(seed)
        self.version, self.sha = -1, ""
        self.pending: Weights | None = None
        self._load(weights)
        self.state = None
        self.z = None
        self.at_start: np.ndarray | None = None  # per env: at the first step of an episode (None: all)

    def _load(self, weights: Weights) -> None:
        self.model.load_state_dict(bytes_to_state(weights.data))
        self.version, self.sha = weights.version, weights.sha256
        # The learner's last weights: play them on without waiting (no newer version will come).
        self.paced = not weights.config.get("final", False)

    def adopt(self, weights: Weights) -> bool:
        """Load the weights now if every environment is at an episode start, else hold them
        until that happens (``apply_pending``). Returns whether they were loaded now."""
        if weights.sha256 == self.sha and weights.version == self.version:
            return False
        self.pending = weights
        return self.apply_pending()

    def apply_pending(self) -> bool:
        """Load held weights if every environment is at an episode start; the actor calls
        this before each step (and while it waits for weights)."""
        if self.pending is None or not (self.at_start is None or self.at_start.all()):
            return False
        self._load(self.pending)
        self.pending, self.state = None, None
        return True

    def act(self, obs: np.ndarray):
        obs_t = torch.as_tensor(obs, dtype=torch.float32, device=self.device)
        if self.state is None:
            self.state = self.model.start(obs_t)
        action, self.z = self.model.act(self.state, generator=self.generator)
        return action.cpu().numpy().astype(np.float32), None

    def observe(self, next_obs: np.ndarray, done: np.ndarray) -> None:
        """After the env step: h_t from the real o_t; a fresh state where an episode restarted."""
        obs_t = torch.as_tensor(next_obs, dtype=torch.float32, device=self.device)
        h, c = self.model.observe(self.state, obs_t, self.z)
        if done.any():
            index = torch.as_tensor(np.flatnonzero(done), device=self.device)
            h0, c0 = self.model.start(obs_t[index])
            h, c = h.clone(), c.clone()
            h[index], c[index] = h0, c0
        self.state = (h, c)
        self.at_start = done.copy()
