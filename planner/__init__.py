"""Model-predictive control with the latent model (paper, Algorithm 1) and its baselines.

It imports ``zforce.common`` only; the ``mpc`` actor behaviour (actors/behaviours/mpc.py) calls it.

API::

    from zforce.planner import Planner, Plan, task_reward, learned_reward
    reward = task_reward(env_id, goals=None)   # None when the task defines none (planner/rewards.py)
    planner = Planner(model, config.planner, reward=reward, device="cpu", action_bounds=None)
    planner.set_model(model)                   # new weights loaded: rebuild the fused (bf16) weights
    plan = planner.plan(recurrent, reward_state=None, generator=None)
    eps = planner.noise(shape, generator=None)  # the N(0, 1) draws plan() samples candidates from

- ``model``: a ``NormalisedModel`` (common/imitation.py) of a ``LatentModel`` on state
  observations; everything in and out is in real units.
- ``recurrent`` (h, c), each (N, H): the real state after the real observations so far.
- ``reward_state`` (N, ...): ``reward.initial_state(N, **env_facts)`` (the wheeled task's
  ``goal_index=array``; its shaped reward, ``shaped_reward(env_id, goals)``, also ``obs=``
  the current observations); the planner repeats each env's row over its candidates.
- ``reward=None`` with ``config.reward = "learned"``: the model's reward head
  (``learned_reward()``); ``action_bounds`` (low, high): the env's action box (space = action).
- ``Plan`` (float32 tensors on the planner's device): ``latents`` (N, k, Z) the best candidate's
  z_1..z_k (None in action space); ``actions`` (N, k, A) real units, the actions to execute
  (action space) or the imagined rollout's decoded ones (latent space, for reporting);
  ``rewards`` (N, T) the best candidate's predicted rewards; ``predicted_return`` (N,) =
  rewards[:, :k].sum(1); ``rollouts``: one-step model evaluations per env (rounds x
  candidates per round x horizon; m x T for every method at the same config).

Modules: planner.py (the search: shooting, CEM, MPPI; latent or action space), rollout.py (the
fused batched rollout, fp32 or bf16), kernels.py (its LSTM cell step, prior sample and
noise as compiled C loops, kernels.c, built on first use), rewards.py (the tasks' rewards and the learned
one).
"""

from zforce.planner.planner import Plan, Planner
from zforce.planner.rewards import (Reward, env_facts, learned_reward, planner_reward, require_task_reward,
                                    shaped_reward, task_reward)
from zforce.planner import kernels
from zforce.planner.rollout import FusedRollout, macs_per_plan, macs_per_step

__all__ = ["Plan", "Planner", "Reward", "env_facts", "task_reward", "require_task_reward", "learned_reward", "shaped_reward",
           "planner_reward", "FusedRollout", "macs_per_plan", "macs_per_step", "kernels"]
