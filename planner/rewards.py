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

import torch

from zforce.common.wheeled import goal_step


class Reward:
    """A task's reward as a function of predicted observations (see the module docstring)."""

    learned = False  # True: the planner reads the model's reward head instead of calling step()

    def initial_state(self, n: int, **env_facts) -> torch.Tensor | None:
        return None

    def step(self, obs: torch.Tensor, action: torch.Tensor, state):
        raise NotImplementedError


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
