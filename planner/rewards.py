"""Reward functions of the model's predictions, one per task that defines one, and the learned one.

A :class:`Reward` scores one imagined step of B rows at once (B = N envs x m candidates):
``step(obs, action, state) -> (reward (B,), state)`` on the predicted observation o_t and the
action a_{t-1} that led to it, both in real units, as the environment computes its own reward
from (next observation, action). ``state`` carries what a reward needs beyond one step (the
wheeled task's goal index); ``initial_state(n, **env_facts)`` builds it for n envs, and the
planner repeats each env's row over its m candidates.

The formulas follow gymnasium's own (``half_cheetah_v5.py``, ``reacher_v5.py``): HalfCheetah's
forward reward is (x_after - x_before) / dt, which the observation does not hold; obs[8] is the
root's x velocity qvel[0] at the end of the step, its closest stand-in (the test measures how close).
"""

from __future__ import annotations

import numpy as np
import torch

from zforce.common.wheeled import goal_potential, goal_step


class Reward:
    """A task's reward as a function of predicted observations (see the module docstring)."""

    learned = False  # True: the planner reads the model's reward head instead of calling step()
    shaped = False   # True: step() adds potential-based shaping, and potential() gives Phi

    def initial_state(self, n: int, **env_facts) -> torch.Tensor | None:
        return None

    def step(self, obs: torch.Tensor, action: torch.Tensor, state):
        raise NotImplementedError

    def potential(self, obs: np.ndarray, **env_facts) -> np.ndarray:
        """Phi of N real states (obs (N, D), the facts as for ``initial_state``) of a reward that
        adds potential-based shaping to the task's (``shaped``; a plan's score is then its task
        reward plus Phi(end) - Phi(start)). The MPC behaviour adds the same terms of the real
        states to each executed segment, so that a plan's predicted score is checked against the
        real one in the same units."""
        raise TypeError(f"{type(self).__name__} adds no shaping: it has no potential")


def env_facts(envs, obs: np.ndarray) -> dict:
    """What a reward needs of N real envs (unwrapped) beyond the model's state, as
    ``initial_state`` and ``potential`` take it: their observations ``obs`` (N, D) and, on the
    wheeled task, their goal index (read from the envs)."""
    facts = {"obs": obs}
    if hasattr(envs[0], "goal_index"):
        facts["goal_index"] = np.array([env.goal_index for env in envs])
    return facts


class HalfCheetahReward(Reward):
    """forward velocity - 0.1 * |a|^2 (HalfCheetah-v5's defaults)."""

    X_VELOCITY = 8      # obs = qpos[1:] (8 values), then qvel (9): obs[8] = qvel[0]
    CTRL_COST = 0.1

    def step(self, obs, action, state):
        return obs[:, self.X_VELOCITY] - self.CTRL_COST * action.square().sum(-1), state


class ReacherReward(Reward):
    """-|fingertip - target| - |a|^2: Reacher-v5's weights as its code sets them (distance 1,
    control 1; its docstring's "0.1" for the control weight is not what the constructor uses).
    obs = cos(q) (2), sin(q) (2), target (2), qvel (2), fingertip - target (x, y) at obs[8:10];
    both bodies sit at the same height, so the planar distance is the env's 3D one."""

    VECTOR = slice(8, 10)
    DIST_WEIGHT = 1.0
    CTRL_WEIGHT = 1.0

    def step(self, obs, action, state):
        distance = obs[:, self.VECTOR].square().sum(-1).sqrt()
        return -self.DIST_WEIGHT * distance - self.CTRL_WEIGHT * action.square().sum(-1), state


class WheeledReward(Reward):
    """The wheeled task's goal logic (common/wheeled.py: goal_step) on the predicted (x, y) =
    obs[..., 0:2], the goal index carried along each candidate as SeCTAR's MPC does."""

    def __init__(self, goals):
        if goals is None:
            raise ValueError("the wheeled task's reward needs its goals: task_reward(env_id, goals=(G, 2) array)")
        self.goals = torch.as_tensor(goals, dtype=torch.float32)
        if self.goals.dim() != 2 or self.goals.shape[1] != 2:
            raise ValueError(f"goals of shape {tuple(self.goals.shape)}: expected (G, 2)")

    def initial_state(self, n: int, goal_index=None, **env_facts) -> torch.Tensor:
        """The current goal index of each of the n envs (default: 0, a fresh episode)."""
        if goal_index is None:
            return torch.zeros(n, dtype=torch.long)
        index = torch.as_tensor(goal_index, dtype=torch.long).reshape(-1)
        if index.shape[0] != n:
            raise ValueError(f"goal_index holds {index.shape[0]} values for {n} envs")
        return index.clone()

    def step(self, obs, action, state):
        goals = self.goals if self.goals.device == obs.device else self.goals.to(obs.device)
        reward, index = goal_step(obs[:, 0:2], state, goals)
        return reward.to(obs.dtype), index


class WheeledShapedReward(WheeledReward):
    """The wheeled task's reward plus potential-based shaping toward the current goal (Ng, Harada
    and Russell, 1999): r_t + Phi(s_t) - Phi(s_{t-1}), with Phi = common/wheeled.py's
    goal_potential (6 m a reached goal, minus the distance to the current one). Over a plan the
    shaping sums to Phi(s_T) - Phi(s_0): the candidate that reaches the most goals and ends
    nearest the next scores highest. The sparse reward comes only for the third goal, metres
    beyond a 20-step plan, so every candidate of the task's own reward scores 0 and the planner
    has nothing to choose by (README, model-based RL). Beyond the paper (``planner.reward =
    "shaped"``); the environment's reward, which every score in bench/ counts, stays the sparse one.

    Its state (B, 2) float: the goal index (exact in float32 for any goal list) and Phi of the
    last state; ``initial_state`` needs the current observations (``obs``) for Phi(s_0)."""

    shaped = True

    def initial_state(self, n: int, goal_index=None, obs=None, **env_facts) -> torch.Tensor:
        if obs is None:
            raise ValueError("the shaped wheeled reward needs the current observations: "
                             "initial_state(n, goal_index=..., obs=(n, D))")
        index = super().initial_state(n, goal_index)
        xy = torch.as_tensor(np.asarray(obs, np.float32)[:, 0:2])
        if xy.shape[0] != n:
            raise ValueError(f"obs holds {xy.shape[0]} rows for {n} envs")
        phi = goal_potential(xy, index, self.goals)
        return torch.stack([index.float(), phi.float()], 1)

    def step(self, obs, action, state):
        goals = self.goals if self.goals.device == obs.device else self.goals.to(obs.device)
        index, before = state[:, 0].long(), state[:, 1]
        reward, index = goal_step(obs[:, 0:2], index, goals)
        after = goal_potential(obs[:, 0:2].float(), index, goals)
        return (reward + after - before).to(obs.dtype), torch.stack([index.to(state.dtype), after.to(state.dtype)], 1)

    def potential(self, obs, goal_index=None, **env_facts):
        index = np.zeros(len(obs), np.int64) if goal_index is None else np.asarray(goal_index, np.int64)
        return goal_potential(np.asarray(obs, np.float64)[:, 0:2], index, self.goals.double().numpy())


class LearnedReward(Reward):
    """The model's reward head p(r_t | h_{t-1}, z_t) (``model.model.reward_head``, a
    GaussianHead whose mean is the reward in real units): the planner evaluates it inside its
    fused rollout, since it reads (h_{t-1}, z_t) rather than the predicted observation."""

    learned = True

    def step(self, obs, action, state):
        raise TypeError("the learned reward reads the model's state: the planner evaluates it itself")


TASKS = {
    "HalfCheetah-v5": lambda goals: HalfCheetahReward(),
    "Reacher-v5": lambda goals: ReacherReward(),
    "zforce/WheeledGoals-v0": WheeledReward,
    "zforce/WheeledGoalsIndexed-v0": WheeledReward,   # the same task, goal one-hot in obs[9:]
}


SHAPED = {
    "zforce/WheeledGoals-v0": WheeledShapedReward,
    "zforce/WheeledGoalsIndexed-v0": WheeledShapedReward,
}


def shaped_reward(env_id: str, goals=None) -> Reward:
    """``planner.reward = "shaped"``: the task's reward with potential-based shaping, defined
    for the wheeled tasks (a ValueError for any other)."""
    make = SHAPED.get(env_id)
    if make is None:
        raise ValueError(f"planner.reward = 'shaped' is defined for {', '.join(sorted(SHAPED))}, not {env_id!r}")
    return make(goals)


def task_reward(env_id: str, goals=None) -> Reward | None:
    """The reward written for ``env_id``, or None when this project defines none for it
    (``learned_reward()`` then, with a model trained with ``model.reward_head = true``).
    ``goals`` (G, 2): the wheeled task's goal list, required for it."""
    make = TASKS.get(env_id)
    return None if make is None else make(goals)


def require_task_reward(env_id: str, goals=None) -> Reward:
    """``task_reward`` or a ValueError that lists the tasks that have one."""
    reward = task_reward(env_id, goals)
    if reward is None:
        raise ValueError(f"no task reward for env {env_id!r} (known: {', '.join(sorted(TASKS))}); "
                         f"use planner.reward = 'learned' with model.reward_head = true")
    return reward


def learned_reward() -> LearnedReward:
    return LearnedReward()


def planner_reward(name: str, env_id: str, goals=None) -> Reward:
    """The reward ``planner.reward = name`` plans with on ``env_id``: "task" (its reward of the
    predicted observations), "shaped" (that, with the wheeled tasks' shaping) or "learned" (the
    model's reward head). A ValueError, saying what to use instead, where the task has none."""
    if name == "task":
        reward = task_reward(env_id, goals)
        if reward is None:
            raise ValueError(f"planner.reward = 'task': {env_id} has no reward function of its observations "
                             f"in planner/rewards.py; use planner.reward = 'learned' with model.reward_head = true")
        return reward
    if name == "shaped":
        return shaped_reward(env_id, goals)
    if name == "learned":
        return learned_reward()
    raise ValueError(f"planner.reward = {name!r}: expected 'task', 'shaped' or 'learned'")
