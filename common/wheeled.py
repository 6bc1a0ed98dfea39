"""The wheeled sparse-reward task (SeCTAR's, paper section 4.4): its goal logic and environment.

A goal counts as reached when the car's (x, y) is within ``REACH`` of the current goal; the
goal index then advances. The reward is 1 when the goal reached has index 2, 5, 8, ... (every
third goal), 0 otherwise and after the last goal. One function serves the environment
(numpy, one car) and the planner (torch, every candidate at once, the index carried along
each candidate as SeCTAR's MPC does).

The environment, ``WheeledGoalsEnv``, registered as ``zforce/WheeledGoals-v0`` on import
(``zforce.common.envs`` imports this module): a differential-drive car (``assets/wheeled.xml``)
in a 4 x 4 m pen, a fixed goal list per ``goal_seed``, and a (qpos, qvel) that holds the whole
task state, the goal index included, so a recorded state can be restored exactly.
"""

from __future__ import annotations

from pathlib import Path

import gymnasium as gym
import mujoco
import numpy as np
from gymnasium import utils as _gym_utils
from gymnasium.envs.mujoco import MujocoEnv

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


GOAL_VALUE = 6.0  # metres of potential a reached goal is worth: more than the pen's diagonal (4 sqrt 2)


def goal_potential(xy, index, goals):
    """A shaping potential of the goal logic's state, batched like :func:`goal_step`:
    ``GOAL_VALUE`` x goals reached - the distance to the current goal (0 once every goal is
    reached). Reaching a goal raises it (by at least GOAL_VALUE - the pen's diagonal), and
    between goals it rises as the car nears the current one: planner/rewards.py's shaped reward
    adds its steps, Phi(after) - Phi(before), to the task's."""
    count = goals.shape[0]
    safe = index.clip(0, count - 1) if hasattr(index, "clip") else min(max(index, 0), count - 1)
    distance = (((xy - goals[safe]) ** 2).sum(-1)) ** 0.5
    return GOAL_VALUE * index - distance * (index < count)


# ------------------------------------------------------------------------------ the environment
ENV_ID = "zforce/WheeledGoals-v0"
MAX_EPISODE_STEPS = 950        # SeCTAR's MPC episode: 50 segments of 19 steps
MODEL_PATH = Path(__file__).with_name("assets") / "wheeled.xml"

PEN = 2.0                      # the walls' inner faces at x, y = +-PEN (assets/wheeled.xml)
GOAL_LIMIT = 1.6               # goals lie in [-GOAL_LIMIT, GOAL_LIMIT]^2: reachable by the car inside the walls
GOAL_SPACING = 1.2             # from the previous goal (2 x REACH: a goal is never reached in passing with the last)
GOAL_DISTINCT = 0.3            # between any two goals, so the marker's position names one goal
FIRST_GOAL_CLEARANCE = 1.0     # the first goal from the start point (the origin)
PARKED = np.array([5.0, 5.0])  # the marker's spot once every goal is reached: outside the pen and the view
MATCH_TOLERANCE = 1e-6         # how close the marker must be to a goal (or PARKED) on a restore
PARKED.setflags(write=False)

# qpos / qvel layout (see assets/wheeled.xml): the car's x, y, z, heading, the two wheels, the marker's x, y.
CAR = slice(0, 4)
MARKER = slice(6, 8)
STATE_OBS_DIM = 9

# The default free camera looks straight down at the whole pen.
DEFAULT_CAMERA_CONFIG = {"lookat": np.array([0.0, 0.0, 0.0]), "distance": 5.3, "elevation": -90.0, "azimuth": 90.0}


def make_goals(goal_seed: int = 0, n_goals: int = 10) -> np.ndarray:
    """The fixed goal list of ``goal_seed``: (n_goals, 2) float64 positions inside the pen, each
    at least GOAL_SPACING from the previous one, GOAL_DISTINCT from every other one, and the
    first FIRST_GOAL_CLEARANCE from the start point. Rejection sampling with a bounded number of
    tries per goal (a rejection rate far below the bound in this geometry)."""
    if n_goals < 1:
        raise ValueError(f"n_goals must be at least 1, got {n_goals}")
    rng = np.random.default_rng(goal_seed)
    goals: list[np.ndarray] = []
    previous = np.zeros(2)
    for index in range(n_goals):
        for _ in range(10_000):
            candidate = rng.uniform(-GOAL_LIMIT, GOAL_LIMIT, size=2)
            spacing = FIRST_GOAL_CLEARANCE if index == 0 else GOAL_SPACING
            if np.linalg.norm(candidate - previous) < spacing:
                continue
            if any(np.linalg.norm(candidate - goal) < GOAL_DISTINCT for goal in goals):
                continue
            break
        else:  # pragma: no cover - needs a geometry far tighter than this one
            raise RuntimeError(f"no goal {index} found for goal_seed {goal_seed}")
        goals.append(candidate)
        previous = candidate
    return np.stack(goals)


class WheeledGoalsEnv(MujocoEnv, _gym_utils.EzPickle):
    """SeCTAR's wheeled sparse-reward task: drive a differential-drive car to a fixed sequence of
    goals; reward 1 for every third goal reached (``goal_step``), nothing else.

    Action: the two wheels' target angular velocities (left, right), rad/s in [-20, 20].
    Observation (float64): car x, y, z, sin(heading), cos(heading), then the velocities of x, y,
    z and heading (9); with ``goal_in_obs`` the one-hot of the goal index follows (n_goals + 1
    entries, the last one: every goal reached). The control cost is reported in ``info`` only.

    (qpos, qvel) is the whole task state: the goal marker sits on two slide joints at the
    current goal (at PARKED once all are reached), so :meth:`set_state` / :meth:`restore_state`
    recover the goal index from qpos, and the model runs without warm starting so the physics
    carries nothing else across steps.
    """

    metadata = {"render_modes": ["human", "rgb_array", "depth_array", "rgbd_tuple"], "render_fps": 33}

    def __init__(self, goal_seed: int = 0, n_goals: int = 10, goal_in_obs: bool = False,
                 frame_skip: int = 3, ctrl_cost_weight: float = 1e-3, reset_noise_scale: float = 0.05,
                 default_camera_config: dict | None = None, **kwargs):
        _gym_utils.EzPickle.__init__(self, goal_seed, n_goals, goal_in_obs, frame_skip, ctrl_cost_weight,
                                     reset_noise_scale, default_camera_config, **kwargs)
        self.goals = make_goals(goal_seed, n_goals)
        self.n_goals = int(n_goals)
        self.goal_in_obs = bool(goal_in_obs)
        self.goal_index = 0
        self._ctrl_cost_weight = ctrl_cost_weight
        self._reset_noise_scale = reset_noise_scale
        obs_dim = STATE_OBS_DIM + (self.n_goals + 1 if self.goal_in_obs else 0)
        observation_space = gym.spaces.Box(-np.inf, np.inf, shape=(obs_dim,), dtype=np.float64)
        MujocoEnv.__init__(self, str(MODEL_PATH), frame_skip, observation_space=observation_space,
                           default_camera_config=default_camera_config or DEFAULT_CAMERA_CONFIG, **kwargs)

    # ---------------------------------------------------------------------- task state
    def marker_spot(self, index: int) -> np.ndarray:
        """Where the marker stands for goal index ``index`` (PARKED for n_goals)."""
        return PARKED if index >= self.n_goals else self.goals[index]

    def index_of_marker(self, marker_xy) -> int:
        """The goal index a marker position stands for; ValueError if it stands for none."""
        marker_xy = np.asarray(marker_xy, dtype=np.float64)
        distances = np.linalg.norm(self.goals - marker_xy, axis=1)
        nearest = int(np.argmin(distances))
        if distances[nearest] <= MATCH_TOLERANCE:
            return nearest
        if np.linalg.norm(marker_xy - PARKED) <= MATCH_TOLERANCE:
            return self.n_goals
        raise ValueError(f"goal marker at {marker_xy.tolist()} is at no goal of goal_seed's list "
                         f"(nearest {distances[nearest]:.3g} m away) nor parked")

    def _place_marker(self) -> None:
        self.data.qpos[MARKER] = self.marker_spot(self.goal_index)
        self.data.qvel[MARKER] = 0.0

    def set_state(self, qpos, qvel) -> None:
        """Set (qpos, qvel) and the goal index the marker's position in qpos stands for. Raises
        ValueError (changing nothing) on a wrong shape, a non-finite value, or a marker at no
        goal. The marker's velocity is taken as zero: it moves only when the env moves it."""
        qpos = np.array(qpos, dtype=np.float64).reshape(-1)
        qvel = np.array(qvel, dtype=np.float64).reshape(-1)
        if qpos.shape != (self.model.nq,) or qvel.shape != (self.model.nv,):
            raise ValueError(f"qpos/qvel shapes {qpos.shape}/{qvel.shape}, expected ({self.model.nq},)/({self.model.nv},)")
        if not (np.isfinite(qpos).all() and np.isfinite(qvel).all()):
            raise ValueError("qpos/qvel hold non-finite values")
        index = self.index_of_marker(qpos[MARKER])
        qvel[MARKER] = 0.0
        super().set_state(qpos, qvel)
        self.goal_index = index

    def restore_state(self, qpos, qvel) -> np.ndarray:
        """Restore a recorded (qpos, qvel), goal index included; returns the observation."""
        self.set_state(qpos, qvel)
        return self._get_obs()

    # ---------------------------------------------------------------------- gymnasium
    def _get_obs(self) -> np.ndarray:
        x, y, z, heading = self.data.qpos[CAR]
        parts = [np.array([x, y, z, np.sin(heading), np.cos(heading)]), self.data.qvel[CAR]]
        if self.goal_in_obs:
            one_hot = np.zeros(self.n_goals + 1)
            one_hot[self.goal_index] = 1.0
            parts.append(one_hot)
        return np.concatenate(parts)

    def step(self, action):
        self.do_simulation(action, self.frame_skip)
        reward, next_index = goal_step(self.data.qpos[0:2], self.goal_index, self.goals)
        reached = int(next_index) != self.goal_index
        if reached:
            self.goal_index = int(next_index)
            self._place_marker()
            mujoco.mj_kinematics(self.model, self.data)  # the marker's pose for rendering
        ctrl_cost = self._ctrl_cost_weight * float(np.sum(np.square(self.data.ctrl)))
        info = {"goal_index": self.goal_index, "reached": reached, "ctrl_cost": ctrl_cost,
                "x": float(self.data.qpos[0]), "y": float(self.data.qpos[1])}
        if self.render_mode == "human":
            self.render()
        return self._get_obs(), float(reward), False, False, info

    def reset_model(self) -> np.ndarray:
        noise = self._reset_noise_scale
        qpos = self.init_qpos.copy()
        qpos[[0, 1, 3]] += self.np_random.uniform(-noise, noise, size=3)  # x, y, heading
        qpos[MARKER] = self.goals[0]
        self.set_state(qpos, self.init_qvel.copy())
        return self._get_obs()

    def _get_reset_info(self) -> dict:
        return {"goal_index": self.goal_index}


# The same task with the goal index in the observation (a one-hot appended), as an id of its
# own: a run's config names an env by id only (env.id).
ENV_ID_GOAL_IN_OBS = "zforce/WheeledGoalsIndexed-v0"


def _register() -> None:
    """Register both ids once (this module may be imported again, e.g. under another name)."""
    for env_id, kwargs in ((ENV_ID, {}), (ENV_ID_GOAL_IN_OBS, {"goal_in_obs": True})):
        if env_id not in gym.registry:
            gym.register(id=env_id, entry_point="zforce.common.wheeled:WheeledGoalsEnv",
                         max_episode_steps=MAX_EPISODE_STEPS, kwargs=kwargs)


_register()
