"""BabyAI PickupUnlock (the paper's section 4.2): ``zforce/BabyAI-UnlockPickup-v0``.

Two rooms of ``room_size`` cells side by side, a locked door between them, a key of the
door's colour in the left room where the agent starts, and a box in the right room. The agent
must find the key, unlock the door, go through and pick up the box: reward
``1 - 0.9 * steps / max_steps`` on success (minigrid's), 0 at the time limit
(``max_steps = 8 * room_size**2``, minigrid's). The mission string is dropped, as in the paper
("we remove the language instructions"): the observation is the agent's 7x7 egocentric symbolic
view, (7, 7, 3) uint8 cells of (object, colour, state), what the carried object is included
(minigrid draws it on the agent's own cell). Actions: minigrid's seven, Discrete(7).

minigrid's own ``UnlockPickupEnv`` fixes the room size at 6; the paper trains at 15 after a
curriculum from 6 in steps of 2, so this env builds the same layout at any size, and takes the
size as ``room_size`` or as a reset option (``reset(options={"room_size": 8})``: the learner's
curriculum sends it, common/envs.EnvPool passes it on at each env's next reset).

:func:`subgoals` reads the subgoals of section 4.3 from the environment's own state (not from
the observation): the key in view, the key picked up, the door open, the box in view.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np

ENV_ID = "zforce/BabyAI-UnlockPickup-v0"
VIEW = 7                  # minigrid's default agent view
ACTIONS = 7               # left, right, forward, pickup, drop, toggle, done
SUBGOALS = ("key_in_view", "key_picked", "door_open", "target_in_view")
MIN_ROOM, MAX_ROOM = 4, 25


def _check_size(room_size) -> int:
    if type(room_size) is not int or not MIN_ROOM <= room_size <= MAX_ROOM:
        raise ValueError(f"room_size {room_size!r}: expected an integer in [{MIN_ROOM}, {MAX_ROOM}]")
    return room_size


def _room_grid_env(room_size: int, max_steps: int | None):
    """minigrid's two-room unlock-and-pickup layout at ``room_size`` (built with its RoomGrid)."""
    from minigrid.core.mission import MissionSpace
    from minigrid.core.roomgrid import RoomGrid

    class UnlockPickupAnySize(RoomGrid):
        def __init__(self):
            super().__init__(mission_space=MissionSpace(mission_func=lambda: "pick up the box"),
                             num_rows=1, num_cols=2, room_size=room_size,
                             max_steps=max_steps or 8 * room_size ** 2, agent_view_size=VIEW)

        def _gen_grid(self, width, height):
            super()._gen_grid(width, height)
            self.target, _ = self.add_object(1, 0, kind="box")
            self.door, _ = self.add_door(0, 0, 0, locked=True)   # the wall between the rooms
            self.key, _ = self.add_object(0, 0, "key", self.door.color)
            self.place_agent(0, 0)
            self.mission = "pick up the box"

        def step(self, action):
            obs, reward, terminated, truncated, info = super().step(action)
            if action == self.actions.pickup and self.carrying is not None and self.carrying is self.target:
                reward, terminated = self._reward(), True
            return obs, reward, terminated, truncated, info

    return UnlockPickupAnySize()


class UnlockPickup(gym.Env):
    """The task as a gymnasium env with a Box observation (the symbolic view) and Discrete(7)."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(self, room_size: int = 15, max_steps: int | None = None, render_mode: str | None = None):
        self.room_size = _check_size(room_size)
        self.fixed_max_steps = max_steps
        self.render_mode = render_mode
        self.observation_space = gym.spaces.Box(0, 255, (VIEW, VIEW, 3), np.uint8)
        self.action_space = gym.spaces.Discrete(ACTIONS)
        self.inner = _room_grid_env(self.room_size, max_steps)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        size = (options or {}).get("room_size", self.room_size)
        if _check_size(size) != self.room_size:
            self.room_size = size
            self.inner = _room_grid_env(size, self.fixed_max_steps)
        # The inner env draws its layouts from gymnasium's seeded generator, this env's own.
        obs, _ = self.inner.reset(seed=int(self.np_random.integers(2 ** 31)))
        return obs["image"], {"room_size": self.room_size}

    def step(self, action):
        if not self.action_space.contains(action):
            raise ValueError(f"action {action!r} is not in {self.action_space}")
        obs, reward, terminated, truncated, info = self.inner.step(int(action))
        return obs["image"], float(reward), terminated, truncated, info

    @property
    def max_steps(self) -> int:
        return self.inner.max_steps

    def render(self):
        return self.inner.get_frame(highlight=True) if self.render_mode == "rgb_array" else None


def _visible(env, position) -> bool:
    """Whether the cell at ``position`` is in the agent's view and not hidden behind a wall."""
    if position is None:
        return False
    coords = env.relative_coords(*position)
    if coords is None:
        return False
    _, mask = env.gen_obs_grid()
    return bool(mask[coords[0], coords[1]])


def subgoals(env: gym.Env) -> dict[str, bool]:
    """The section 4.3 subgoals, now, from the env's state: key in view (lying in a visible
    cell), key picked up, door open, target box in view."""
    inner = env.unwrapped.inner
    carrying_key = inner.carrying is not None and inner.carrying is inner.key
    key_position = None if carrying_key or inner.key.cur_pos is None else tuple(inner.key.cur_pos)
    return {"key_in_view": _visible(inner, key_position), "key_picked": carrying_key,
            "door_open": bool(inner.door.is_open),
            "target_in_view": _visible(inner, tuple(inner.target.cur_pos))}


gym.register(ENV_ID, entry_point=UnlockPickup)
