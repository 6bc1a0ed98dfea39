"""Environments: any gymnasium id with a Box observation space and a Box or Discrete action
space (MuJoCo by default; zforce's own BabyAI and CarRacing wrappers).

:class:`EnvPool` steps several environments in one process and hands back batched arrays, so an
actor makes one policy call per step for all of them. It resets an environment itself when its
episode ends and reports the true final observation, which a chunk needs as its ``obs[T]``.

With ``env.obs = "pixels"`` the pool also renders every observation offscreen as an
``image_size`` x ``image_size`` RGB frame (uint8): ``obs`` is then the frames (what chunks
record and the imitation model sees) and ``state_obs`` the state vectors (what experts, PPO
and random behaviours act on). With ``"state"`` the two are the same array.

Actions are what the action space says: float vectors for a Box (clipped to its bounds before
the step), integer indices for a Discrete(n) (``EnvSpec.act_n``; chunks carry them as int64 of
shape (T,), checked against ``n`` where they arrive).
"""

from __future__ import annotations

import dataclasses
import functools
import logging
import os

import gymnasium as gym
import numpy as np

from zforce.common import babyai as _babyai  # noqa: F401  registers zforce/BabyAI-UnlockPickup-v0
from zforce.common import carracing as _carracing  # noqa: F401  registers zforce/CarRacing-v0
from zforce.common import wheeled as _wheeled  # noqa: F401  registers zforce/WheeledGoals-v0
from zforce.common.config import EnvConfig

log = logging.getLogger(__name__)


def _route_mujoco_warnings() -> None:
    """MuJoCo writes its warnings to MUJOCO_LOG.TXT in the working directory (gymnasium's
    models trigger a deprecation warning on every load): send them to logging instead."""
    try:
        import mujoco
    except ImportError:
        return
    mujoco.set_mju_user_warning(lambda message: log.debug("mujoco: %s", message))


_route_mujoco_warnings()


class EnvError(ValueError):
    """An environment the project cannot run (unknown id, unsupported spaces)."""


@dataclasses.dataclass(frozen=True)
class EnvSpec:
    env_id: str
    obs_shape: tuple          # what chunks record: the state shape, or (size, size, 3) frames
    act_shape: tuple
    act_low: np.ndarray
    act_high: np.ndarray
    max_episode_steps: int | None
    state_shape: tuple = ()   # the environment's own observation (the state vector)
    pixels: bool = False
    act_n: int = 0            # Discrete(n) actions: n; 0 for a Box
    sim_sizes: tuple = ()     # a MuJoCo env's (nq, nv): the widths of recorded qpos / qvel; () otherwise

    @property
    def discrete(self) -> bool:
        return self.act_n > 0

    @property
    def act_dim(self) -> int:
        """The width of a policy's or a decoder's action output: n for Discrete(n) (a softmax),
        the vector's size for a Box."""
        return self.act_n if self.discrete else int(np.prod(self.act_shape))


def make_env(config: EnvConfig) -> gym.Env:
    try:
        kwargs = {"max_episode_steps": config.max_episode_steps} if config.max_episode_steps else {}
        if config.obs == "pixels":
            kwargs.update(render_mode="rgb_array", width=config.image_size, height=config.image_size)
            if "MUJOCO_GL" not in os.environ and not os.environ.get("DISPLAY"):
                # Without a display gymnasium finds no OpenGL context by itself: render headless.
                os.environ["MUJOCO_GL"] = "egl"
        env = gym.make(config.id, **kwargs)
    except (gym.error.Error, TypeError) as exc:  # TypeError: an env without width/height
        raise EnvError(f"env.id {config.id!r}{' with obs = pixels' if config.obs == 'pixels' else ''}: {exc}") from None
    except ModuleNotFoundError as exc:  # an optional extra's package (minigrid, box2d)
        raise EnvError(f"env.id {config.id!r} needs the Python package {exc.name!r}: "
                       f"pip install -e '.[babyai]' or '.[carracing]'") from None
    if (not isinstance(env.observation_space, gym.spaces.Box)
            or not isinstance(env.action_space, (gym.spaces.Box, gym.spaces.Discrete))
            or (isinstance(env.action_space, gym.spaces.Discrete) and env.action_space.start != 0)):
        env.close()
        raise EnvError(f"env.id {config.id!r}: the observation space must be a Box and the action "
                       f"space a Box or a Discrete(n) from 0 (got {env.observation_space} and {env.action_space})")
    if config.obs == "pixels":
        _place_camera(env)
    return env


def _place_camera(env: gym.Env) -> None:
    """gymnasium's MuJoCo renderer aims its free camera at the median of the geoms' positions
    in the first frame it renders, so envs whose first episodes start apart would film from
    different viewpoints: render a first frame from the model's reference pose instead, the
    same for every env (the next reset sets the real state)."""
    unwrapped = env.unwrapped
    if not hasattr(unwrapped, "mujoco_renderer"):
        return
    import mujoco

    mujoco.mj_resetData(unwrapped.model, unwrapped.data)
    mujoco.mj_forward(unwrapped.model, unwrapped.data)
    unwrapped.render()


@functools.lru_cache(maxsize=32)
def _spec_for(env_id: str, max_episode_steps: int, obs: str, image_size: int) -> EnvSpec:
    env = make_env(EnvConfig(id=env_id, num_envs=1, max_episode_steps=max_episode_steps))
    try:
        limit = env.spec.max_episode_steps if env.spec is not None else None
        state_shape = tuple(env.observation_space.shape)
        pixels = obs == "pixels"
        space = env.action_space
        if isinstance(space, gym.spaces.Discrete):
            low, high, act_n = np.zeros((), np.float32), np.full((), space.n - 1, np.float32), int(space.n)
        else:
            low, high, act_n = space.low.astype(np.float32), space.high.astype(np.float32), 0
        model = getattr(env.unwrapped, "model", None)
        sim_sizes = (int(model.nq), int(model.nv)) if hasattr(model, "nq") and hasattr(model, "nv") else ()
        return EnvSpec(env_id, (image_size, image_size, 3) if pixels else state_shape,
                       tuple(space.shape), low, high, limit, state_shape, pixels, act_n, sim_sizes)
    finally:
        env.close()


def env_spec(config: EnvConfig) -> EnvSpec:
    return _spec_for(config.id, config.max_episode_steps, config.obs, config.image_size)


def render(env: gym.Env, size: int) -> np.ndarray:
    """The current frame, (size, size, 3) uint8."""
    frame = env.render()
    if frame is None or frame.shape != (size, size, 3):
        raise EnvError(f"{env.spec.id if env.spec else env}: render gave "
                       f"{None if frame is None else frame.shape}, expected {(size, size, 3)}")
    return np.asarray(frame, np.uint8)


def mujoco_state(env: gym.Env) -> tuple[np.ndarray, np.ndarray] | None:
    data = getattr(env.unwrapped, "data", None)
    if data is None or not hasattr(data, "qpos"):
        return None
    return np.array(data.qpos, dtype=np.float64), np.array(data.qvel, dtype=np.float64)


class EnvPool:
    """N environments stepped in turn; observations and rewards come back as (N, ...) arrays."""

    def __init__(self, config: EnvConfig, seed: int, record_state: bool = False, reset_options: dict | None = None):
        self.config = config
        self.record_state = record_state
        # Passed to every env's reset (gymnasium's ``reset(options=...)``): the learner's
        # curriculum sets them (e.g. BabyAI's room size), so they apply to each env's next
        # episode, never to one under way.
        self.reset_options = reset_options
        self.envs = [make_env(config) for _ in range(config.num_envs)]
        self.spec = env_spec(config)
        self.num_envs = len(self.envs)
        self._seed = seed
        self.pixels = self.spec.pixels
        self.state_obs = np.stack([env.reset(seed=seed + i, options=reset_options)[0] for i, env in enumerate(self.envs)]).astype(np.float32)
        self.obs = self._frames() if self.pixels else self.state_obs
        # The MuJoCo state (qpos, qvel) matching self.obs, and matching final_obs after a step.
        self.sim_states = [mujoco_state(env) for env in self.envs] if record_state else None
        self.final_sim_states = list(self.sim_states) if record_state else None

    def _frames(self) -> np.ndarray:
        return np.stack([render(env, self.config.image_size) for env in self.envs])

    def step(self, actions: np.ndarray):
        """Step every env. Returns (next_obs, rewards, terminated, truncated, final_obs), the
        observations in the recorded form (``obs``; ``state_obs`` is updated alongside).

        ``next_obs[i]`` is the first observation of a new episode where env i ended, and
        ``final_obs[i]`` its true last observation (equal to ``next_obs[i]`` otherwise).
        """
        n = self.num_envs
        rewards = np.zeros(n, np.float32)
        terminated = np.zeros(n, bool)
        truncated = np.zeros(n, bool)
        final_obs = np.empty_like(self.obs)
        if self.spec.discrete:
            chosen = np.asarray(actions).astype(np.int64, copy=False)
            if chosen.shape != (n,) or chosen.min(initial=0) < 0 or chosen.max(initial=0) >= self.spec.act_n:
                raise ValueError(f"actions {chosen.shape} {chosen.tolist()[:8]} for {n} envs of "
                                 f"{self.spec.env_id}, which takes indices 0..{self.spec.act_n - 1}")
        else:
            chosen = np.clip(actions, self.spec.act_low, self.spec.act_high)
        for i, env in enumerate(self.envs):
            obs, reward, term, trunc, _ = env.step(int(chosen[i]) if self.spec.discrete else chosen[i])
            final_obs[i] = render(env, self.config.image_size) if self.pixels else obs
            rewards[i], terminated[i], truncated[i] = reward, term, trunc
            if self.record_state:
                self.final_sim_states[i] = mujoco_state(env)
            if term or trunc:
                obs, _ = env.reset(options=self.reset_options)
                if self.record_state:
                    self.sim_states[i] = mujoco_state(env)
            elif self.record_state:
                self.sim_states[i] = self.final_sim_states[i]
            self.state_obs[i] = obs
            if self.pixels:
                self.obs[i] = render(env, self.config.image_size) if term or trunc else final_obs[i]
        return self.obs, rewards, terminated, truncated, final_obs

    def restore(self, index: int, qpos: np.ndarray, qvel: np.ndarray) -> None:
        """Start env ``index`` over from a recorded MuJoCo state: a reset (the time limit counts
        from here), then the state set, so the next step continues as the recorded one did. An
        env whose own task state lives outside (qpos, qvel) restores it in ``restore_state``
        (the wheeled task's goal index). ValueError for a state of the wrong size."""
        env = self.envs[index]
        unwrapped = env.unwrapped
        model = getattr(unwrapped, "model", None)
        if model is None or not hasattr(unwrapped, "set_state"):
            raise ValueError(f"{self.spec.env_id} has no MuJoCo state to restore")
        qpos, qvel = np.asarray(qpos, np.float64), np.asarray(qvel, np.float64)
        if qpos.shape != (model.nq,) or qvel.shape != (model.nv,):
            raise ValueError(f"a state of sizes {qpos.shape}/{qvel.shape} for {self.spec.env_id}, "
                             f"which has nq = {model.nq}, nv = {model.nv}")
        env.reset()
        if hasattr(unwrapped, "restore_state"):
            obs = unwrapped.restore_state(qpos, qvel)
        else:
            unwrapped.set_state(qpos, qvel)
            obs = unwrapped._get_obs()
        self.state_obs[index] = obs
        if self.pixels:
            self.obs[index] = render(env, self.config.image_size)
        if self.record_state:
            self.sim_states[index] = mujoco_state(env)
            self.final_sim_states[index] = self.sim_states[index]

    def close(self) -> None:
        for env in self.envs:
            env.close()
