"""Latent model-predictive control as a behaviour (paper, Algorithm 1).

Each env has its own recurrent state (h, c), driven by the REAL observations. Every
``planner.execute`` (k) steps, or when its episode restarts, an env plans (zforce.planner): m
candidate sequences rolled out in the model from its current state, the best one kept. For the
next k real steps its action is the action decoder's mean for (h_{t-1}, z_t) with z_t the
plan's latents in turn, and after each step h_t = f(o_t, h_{t-1}, z_t) with the observation the
environment returned, not the predicted one. Envs that need a plan on the same step are planned
in one batched call. The action-space baseline (planner.space = "action") executes the plan's
actions instead, with z_t from the prior to advance h.

New model weights are adopted between plans: once every env is at a plan boundary (envs of one
actor stay in step while their episodes have one length), or, if they are not, at the next
boundary of any env after the weights were held for 2k steps. Adopting re-runs each env's
recurrent state through the new model over its episode so far (the real observations and the
latents executed), so h is the new model's own.

While the learner holds its MPC actors (``learner/hold/mpc`` in its stats: it owes more model
updates than ``mbrl.mpc_hold_factor`` x ``mbrl.max_updates_owed``, with its exploration actors
already held), a plan that is due waits (actors/hold.py), so the model-based learner's replay
ratio holds even where the planners alone outrun it.

Metrics (``mpc/...``): plan latency, plans made, whether the planner runs its compiled loops
(``mpc/native``) and in bf16 (``mpc/bf16``), and the model's honesty per executed segment:
the return the plan predicted for its first k steps against the real return of those steps.
"""

from __future__ import annotations

import collections
import logging
import time

import numpy as np
import torch

from zforce.actors.adoption import WeightsRejected, checked_state
from zforce.actors.behaviours import BaseBehaviour, register
from zforce.actors.hold import LearnerHold, hold_times
from zforce.common.imitation import NormalisedModel
from zforce.common.protocol import Weights
from zforce.common.weights import load_acting_state

log = logging.getLogger(__name__)


class MPCBehaviour(BaseBehaviour):
    name = "mpc"
    acts_on = "obs"
    weights_stream = "model"
    record_state = True   # exploration starts from the states MPC visits

    def __init__(self, weights: Weights, config, spec, seed: int):
        self.config = config
        self.device = torch.device(config.actor.device)
        try:
            self.model = NormalisedModel.from_config(weights.config).to(self.device).eval()
        except (KeyError, TypeError, ValueError) as exc:
            raise WeightsRejected("bad_model_config", str(exc)) from None
        if self.model.config.kind != "latent":
            raise WeightsRejected("bad_model_config", f"MPC plans with the latent model, not {self.model.config.kind}")
        self.k = config.planner.execute
        self.space = config.planner.space
        self.spec = spec
        self.generator = torch.Generator(device=self.device).manual_seed(seed)
        self.version, self.sha = -1, ""
        self._load(weights, checked_state(weights, self.model))
        self.planner = None           # a zforce.planner.Planner, built in attach
        self.reward = None            # its planner/rewards.py Reward, chosen in attach
        self.hold: LearnerHold | None = None   # the learner's ask to wait (actors/hold.py)
        self.pool = None
        self.recurrent = None
        self.z = None
        self.held = None
        self.held_steps = 0
        self.plan_latency_ms: collections.deque = collections.deque(maxlen=100)
        self.segments: collections.deque = collections.deque(maxlen=100)  # (predicted, real, real + shaping or None) of executed segments
        self.plans = 0

    def _load(self, weights: Weights, state: dict) -> None:
        load_acting_state(self.model, state)
        self.version, self.sha = weights.version, weights.sha256

    def attach(self, pool, bus) -> None:
        self.pool = pool
        n = pool.num_envs
        from zforce.planner import Planner, planner_reward  # planner/ is the actors' only

        goals = getattr(pool.envs[0].unwrapped, "goals", None)
        try:
            self.reward = planner_reward(self.config.planner.reward, self.spec.env_id,
                                         goals=None if goals is None else np.asarray(goals))
        except ValueError as error:
            raise SystemExit(str(error)) from None
        self.planner = Planner(self.model, self.config.planner, reward=self.reward, device=self.device,
                               action_bounds=(self.spec.act_low, self.spec.act_high),
                               model_actions=self.config.mbrl.model_actions)
        self.step_in_plan = np.full(n, self.k, np.int64)   # k: needs a plan
        self.latents = None            # (N, k, Z) the executed plans' latents (both spaces)
        self.action_noise = None       # (N, k, A) their decoded actions' noise (planner.action_sample)
        self.actions = None            # (N, k, A) their actions (space = action: executed)
        self.predicted = np.zeros(n)   # the plan's predicted return of its first k steps
        self.real = np.zeros(n)        # the real return so far of the segment being executed
        # A shaped reward (Reward.shaped): Phi of each env's real state where its segment began.
        # Its terms over a segment sum to Phi(end) - Phi(start), so the plan's score is checked
        # against real + that, Phi(end) taken where the segment ends.
        self.phi_start = np.zeros(n)
        self.history: list[list] = [[] for _ in range(n)]   # per env: (obs, z) of the episode so far
        self.hold = None if bus is None else LearnerHold(bus, "mpc", *hold_times(self.config))

    def ready(self) -> bool:
        """False while a plan is due and the learner holds MPC actors (it owes more model updates
        than mbrl.mpc_hold_factor x max_updates_owed): the next plan is then made with the model
        it catches up to."""
        if self.hold is None:
            return True
        if not (self.step_in_plan >= self.k).any():
            self.hold.listen()
            return True
        return not self.hold.waiting()

    # ------------------------------------------------------------------ weights
    @property
    def holds_weights(self) -> bool:
        return self.held is not None

    def offer_weights(self, weights: Weights) -> bool:
        if weights.sha256 == self.sha and weights.version == self.version:
            return False
        self.held, self.held_steps = (weights, checked_state(weights, self.model)), 0
        return self.poll()

    def poll(self) -> bool:
        if self.held is None:
            return False
        boundary = self.step_in_plan >= self.k
        if not (boundary.all() or (boundary.any() and self.held_steps >= 2 * self.k)):
            return False
        weights, state = self.held
        self.held = None
        self._load(weights, state)
        self.planner.set_model(self.model)
        # h under the new model: each env's episode so far run through it again.
        self.recurrent = self._rerun(range(len(self.history))) if self.recurrent is not None else None
        return True

    @torch.no_grad()
    def _rerun(self, rows, context: int = 0):
        """(h, c) of the envs ``rows`` re-run through the current model from the initial state
        over their real history (observations and the latents they executed): the whole
        episode so far, or its last ``context`` steps."""
        out = []
        for i in rows:
            steps = self.history[i][-(context + 1):] if context else self.history[i]
            recurrent = self.model.start(steps[0][0][None])
            for obs, z in steps[1:]:
                recurrent = self.model.observe(recurrent, obs[None], z[None])
            out.append(recurrent)
        return torch.cat([r[0] for r in out]), torch.cat([r[1] for r in out])

    # ------------------------------------------------------------------ acting
    def _facts(self, rows: np.ndarray, obs: np.ndarray) -> dict:
        """What the reward needs of the real envs ``rows`` (planner/rewards.py: env_facts)."""
        from zforce.planner import env_facts

        return env_facts([self.pool.envs[i].unwrapped for i in rows], obs[rows])

    def _plan(self, rows: np.ndarray, obs: np.ndarray) -> None:
        index = torch.as_tensor(rows, device=self.device)
        if self.config.planner.context:
            # The state a model trained on windows of that length from the initial state knows.
            self.recurrent[0][index], self.recurrent[1][index] = self._rerun(rows, self.config.planner.context)
        recurrent = (self.recurrent[0][index], self.recurrent[1][index])
        # The task's own state that the reward carries along each candidate (the wheeled task's
        # goal index), read from the real envs.
        facts = self._facts(rows, obs)
        reward_state = self.reward.initial_state(len(rows), **facts)
        if self.reward.shaped:
            self.phi_start[rows] = self.reward.potential(**facts)
        start = time.perf_counter()
        plan = self.planner.plan(recurrent, reward_state=reward_state, generator=self.generator,
                                 obs=_own(obs[rows], self.device))
        self.plan_latency_ms.append((time.perf_counter() - start) * 1e3)
        self.plans += 1
        if self.latents is None:
            n = self.pool.num_envs
            self.actions = torch.zeros(n, self.k, plan.actions.shape[-1], device=self.device)
            self.latents = torch.zeros(n, self.k, plan.latents.shape[-1], device=self.device)
            if plan.action_noise is not None:
                self.action_noise = torch.zeros(n, self.k, plan.action_noise.shape[-1], device=self.device)
        self.latents[index] = plan.latents[:, : self.k]
        if plan.action_noise is not None:
            self.action_noise[index] = plan.action_noise[:, : self.k]
        self.actions[index] = plan.actions[:, : self.k]
        self.predicted[rows] = plan.predicted_return.cpu().numpy()
        self.real[rows] = 0.0
        self.step_in_plan[rows] = 0

    def act(self, obs: np.ndarray):
        obs_t = _own(obs, self.device)
        if self.recurrent is None:
            self.recurrent = self.model.start(obs_t)
            self.history = [[(obs_t[i], None)] for i in range(len(obs_t))]
        rows = np.flatnonzero(self.step_in_plan >= self.k)
        if len(rows):
            self._plan(rows, np.asarray(obs))
        step = torch.as_tensor(self.step_in_plan, device=self.device)
        arange = torch.arange(len(step), device=self.device)
        # The plan's z_t in both spaces: in action space the z its best candidate was scored
        # under (drawn from the prior in the rollout), so that h follows what was planned.
        self.z = self.latents[arange, step]
        if self.space == "latent":
            noise = None if self.action_noise is None else self.action_noise[arange, step]
            action = self.model.imagine(self.recurrent, z=self.z, last_obs=obs_t, action_noise=noise).action
            if noise is not None:
                # A drawn action, clipped to the env's box as the plan's rollout clipped it, so the
                # recorded action is the executed one (planner/rollout.py, action_sample).
                action = torch.clamp(action, *self.planner.bounds)
        else:
            action = self.actions[arange, step]
        return action.cpu().numpy().astype(np.float32), None

    def observe(self, next_obs: np.ndarray, done: np.ndarray, rewards: np.ndarray) -> None:
        """h_t from the REAL o_t; a fresh state (and a new plan) where an episode restarted."""
        obs_t = _own(next_obs, self.device)
        self.recurrent = self.model.observe(self.recurrent, obs_t, self.z)
        self.real += rewards
        self.step_in_plan += 1
        ending = np.flatnonzero(self.step_in_plan == self.k)
        scores = self.real[ending]
        if self.reward.shaped and len(ending):
            scores = scores + self.reward.potential(**self._facts(ending, np.asarray(next_obs))) - self.phi_start[ending]
        for i, score in zip(ending, scores):
            # Where the episode ended on this step the pool has reset the env, so its last state's
            # Phi is gone: a shaped segment's real score is then unknown (None), not guessed.
            known = not (self.reward.shaped and done[i])
            self.segments.append((float(self.predicted[i]), float(self.real[i]), float(score) if known else None))
        for i in range(len(done)):
            self.history[i].append((obs_t[i], self.z[i]))
        if done.any():
            index = torch.as_tensor(np.flatnonzero(done), device=self.device)
            h0, c0 = self.model.start(obs_t[index])
            h, c = self.recurrent[0].clone(), self.recurrent[1].clone()
            h[index], c[index] = h0, c0
            self.recurrent = (h, c)
            for i in np.flatnonzero(done):
                self.history[i] = [(obs_t[i], None)]
            self.step_in_plan[done] = self.k  # plan afresh from the new episode's first observation
        if self.held is not None:
            self.held_steps += 1

    def metrics(self) -> dict:
        latency = sorted(self.plan_latency_ms)
        predicted = [p for p, _, _ in self.segments]
        real = [r for _, r, _ in self.segments]
        # real + a shaped reward's terms (= real unshaped), where known
        checked = [(p, s) for p, _, s in self.segments if s is not None]
        scored = [s for _, s in checked]
        return {
            "mpc/plans": self.plans,
            "mpc/plan_ms_p50": latency[len(latency) // 2] if latency else None,
            # The planner's compiled loops (planner/kernels.py) in use, or its torch ops (slower).
            "mpc/native": self.planner is not None and self.planner.rollout.native is not None,
            # The rollout in bf16 (planner.precision; "auto": where this device has native bf16).
            "mpc/bf16": self.planner is not None and self.planner.rollout.dtype == torch.bfloat16,
            "mpc/segment_predicted_return": float(np.mean(predicted)) if predicted else None,
            "mpc/segment_real_return": float(np.mean(real)) if real else None,
            # The model's honesty: how far the plan's predicted return of the k executed steps
            # is from what the environment paid for them (mean absolute gap); with a shaped
            # reward, from what the environment paid plus the shaping terms of the real states.
            "mpc/segment_return_gap": float(np.mean([abs(p - s) for p, s in checked])) if checked else None,
            **({"mpc/segment_real_score": float(np.mean(scored)) if scored else None}
               if self.reward is not None and self.reward.shaped else {}),
            **(self.hold.metrics("mpc") if self.hold is not None else {}),
        }


def _own(obs: np.ndarray, device) -> torch.Tensor:
    """The observations as a tensor of their own: the env pool hands out one array that its next
    step overwrites (common/envs.py), and ``torch.as_tensor`` would share it on CPU, so the
    history that adoption and ``planner.context`` re-run would hold only the latest step."""
    return torch.tensor(obs, dtype=torch.float32, device=device)


@register("mpc")
def mpc_behaviour(config, spec, seed: int, fetch) -> MPCBehaviour:
    behaviour = MPCBehaviour(fetch("model"), config, spec, seed)
    trained_on = tuple(behaviour.model.config.obs_shape)
    if trained_on != tuple(spec.obs_shape):
        raise SystemExit(f"the learner's model takes observations of shape {trained_on}, but this "
                         f"actor's env gives {tuple(spec.obs_shape)} (env.obs / env.image_size)")
    return behaviour
