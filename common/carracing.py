"""CarRacing as a zforce environment: ``zforce/CarRacing-v0`` (paper, section 4.4: long-horizon
likelihood from pixels).

gymnasium's CarRacing-v3 observes only its 96x96 frame. EnvPool's pixel mode wants two things
of an environment: a state vector that experts act on (``obs`` of ``step``/``reset``) and a
frame that chunks record (``render()``). This wrapper gives both, from one simulation:

- the state vector (:data:`STATE_DIM` floats, in the car's frame: forward and leftward axes):
  forward speed, leftward speed, yaw rate, front-wheel angle, then the centre line's next
  :data:`TRACK_POINTS` points (every :data:`POINT_STRIDE`-th track point from the one nearest
  the car) as (forward, left) pairs. Where the car is on the track is followed by searching a
  window of track points around the last nearest one, so a track that passes near itself does
  not make it jump.
- ``render()``: CarRacing's own 96x96 state image of the last step (the frame CarRacing-v3
  observes; it is drawn inside ``step`` anyway) area-averaged down to ``width`` x ``height``
  (64x64 in the presets): no second render.

Episodes are 1000 steps (the paper's): finishing the lap does not end the episode (the car
drives on and CarRacing's reward of -0.1 per step goes on), so every episode of a car that stays
on the playfield is exactly 1000 steps and tiles four chunks of 250. Leaving the playfield ends
it, as in CarRacing (-100). The reward is CarRacing's own: +1000/N per new tile, -0.1 per step,
so a car that visits every tile within the 1000 steps scores about 900 (CarRacing-v3's own
score, which stops at the lap, is in ``info["lap_return"]`` once the lap is done).

Box2D is the optional extra ``carracing`` (``pip install -e '.[carracing]'``); registering the
id needs nothing, making the env without it raises gymnasium's DependencyNotInstalled.
"""

from __future__ import annotations

import math
import os

import gymnasium as gym
import numpy as np

ENV_ID = "zforce/CarRacing-v0"
EPISODE_STEPS = 1000
TRACK_POINTS = 12       # centre-line points in the state vector
POINT_STRIDE = 2        # every 2nd track point (CarRacing's points are ~3.5 units apart)
STATE_DIM = 4 + 2 * TRACK_POINTS
SOURCE_SIZE = 96        # CarRacing's state image
SEARCH_BACK, SEARCH_AHEAD = 5, 25   # the window (track points) the nearest point is searched in


def _area_average(x: np.ndarray, target: int, axis: int) -> np.ndarray:
    """Area-average ``x`` along ``axis`` from its size S to ``target``: each source pixel
    repeated target/g times, then blocks of S/g averaged (g = gcd), which weighs every source
    pixel by its share of each output pixel exactly. Plain numpy, no BLAS (OpenBLAS threads
    contend badly on a busy machine)."""
    source = x.shape[axis]
    g = math.gcd(source, target)
    repeated = np.repeat(x, target // g, axis=axis)
    shape = repeated.shape[:axis] + (target, source // g) + repeated.shape[axis + 1:]
    return repeated.reshape(shape).mean(axis + 1)


def downsample(frame: np.ndarray, height: int, width: int) -> np.ndarray:
    """(S, S, 3) uint8 -> (height, width, 3) uint8 by area averaging."""
    out = _area_average(_area_average(frame.astype(np.float32), height, 0), width, 1)
    return np.clip(np.rint(out), 0, 255).astype(np.uint8)


class CarRacingTrack(gym.Env):
    """CarRacing-v3 observed as a state vector in the car's frame, rendered as its own frame
    downsampled (module docstring)."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 50}

    def __init__(self, render_mode: str | None = None, width: int = 64, height: int = 64):
        if render_mode not in (None, "rgb_array"):
            raise gym.error.Error(f"{ENV_ID}: render_mode {render_mode!r}: only 'rgb_array'")
        if not (1 <= width <= SOURCE_SIZE and 1 <= height <= SOURCE_SIZE):
            raise gym.error.Error(f"{ENV_ID}: frames of {width}x{height}: at most {SOURCE_SIZE}x{SOURCE_SIZE} "
                                  f"(CarRacing's own state image, downsampled)")
        os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")
        from gymnasium.envs.box2d.car_racing import CarRacing  # Box2D: the optional extra

        # render_mode None: CarRacing draws its 96x96 state image in every step regardless.
        self.race = CarRacing(render_mode=None, continuous=True)
        self.render_mode = render_mode
        self.width, self.height = width, height
        self.action_space = self.race.action_space
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (STATE_DIM,), np.float32)
        self._nearest = 0
        self._return = 0.0
        self._lap_return: float | None = None

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        # CarRacing draws its track from its own generator: seed it from ours, so that a reset
        # without a seed continues one stream per env (EnvPool seeds only the first reset).
        self.race.reset(seed=int(self.np_random.integers(2**31)))
        self._track = np.array([(x, y) for _, _, x, y in self.race.track], np.float64)   # (N, 2)
        self._nearest = 0
        self._return, self._lap_return = 0.0, None
        return self._observe(), {}

    def step(self, action):
        _, reward, terminated, truncated, info = self.race.step(np.asarray(action, np.float32))
        self._return += reward
        if info.get("lap_finished"):
            # The lap is done: CarRacing-v3 would end here. Keep driving to 1000 steps.
            self._lap_return = self._return if self._lap_return is None else self._lap_return
            terminated = False
        info = {"tiles": self.race.tile_visited_count, "track_tiles": len(self.race.track)}
        if self._lap_return is not None:
            info["lap_return"] = self._lap_return
        return self._observe(), float(reward), terminated, truncated, info

    def render(self):
        if self.render_mode is None:
            return None
        return downsample(self.race.state, self.height, self.width)

    def _observe(self) -> np.ndarray:
        hull = self.race.car.hull
        position = np.array(hull.position, np.float64)
        count = len(self._track)
        window = (self._nearest + np.arange(-SEARCH_BACK, SEARCH_AHEAD + 1)) % count
        self._nearest = int(window[np.argmin(((self._track[window] - position) ** 2).sum(1))])
        ahead = self._track[(self._nearest + POINT_STRIDE * np.arange(1, TRACK_POINTS + 1)) % count] - position
        # Box2D's body frame: +y is the car's nose, +x its right side.
        forward = np.array(hull.GetWorldVector((0, 1)), np.float64)
        left = np.array([-forward[1], forward[0]])
        velocity = np.array(hull.linearVelocity, np.float64)
        points = np.stack([ahead @ forward, ahead @ left], 1)                  # (TRACK_POINTS, 2)
        head = [velocity @ forward, velocity @ left, hull.angularVelocity, self.race.car.wheels[0].joint.angle]
        return np.concatenate([head, points.ravel()]).astype(np.float32)

    def close(self):
        self.race.close()


gym.register(id=ENV_ID, entry_point=CarRacingTrack, max_episode_steps=EPISODE_STEPS)
