"""The wheeled sparse-reward task (SeCTAR's, paper section 4.4): its goal logic.

A goal counts as reached when the car's (x, y) is within ``REACH`` of the current goal; the
goal index then advances. The reward is 1 when the goal reached has index 2, 5, 8, ... (every
third goal), 0 otherwise and after the last goal. One function serves the environment
(numpy, one car) and the planner (torch, every candidate at once, the index carried along
each candidate as SeCTAR's MPC does).
"""

from __future__ import annotations

REACH = 0.6       # metres from the goal's centre
REWARD_EVERY = 3  # the reward comes for every third goal reached


def goal_step(xy, index, goals):
    """One step of the goal logic, batched over the leading dims.

    ``xy`` (..., 2) the car's position after the step, ``index`` (...) int the current goal's
    index (``len(goals)``: every goal reached), ``goals`` (G, 2). Works on numpy arrays and on
    torch tensors alike. Returns (reward (...) float, next index (...) int)."""
    count = goals.shape[0]
    active = index < count
    safe = index.clip(0, count - 1) if hasattr(index, "clip") else min(max(index, 0), count - 1)
    target = goals[safe]
    distance_sq = ((xy - target) ** 2).sum(-1)
    reached = active & (distance_sq <= REACH * REACH)
    reward = reached & (index % REWARD_EVERY == REWARD_EVERY - 1)
    return reward * 1.0, index + reached * 1
