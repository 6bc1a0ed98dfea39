"""Environments: any gymnasium id with Box observation and action spaces (MuJoCo by default).

:class:`EnvPool` steps several environments in one process and hands back batched arrays, so an
actor makes one policy call per step for all of them. It resets an environment itself when its
episode ends and reports the true final observation, which a chunk needs as its ``obs[T]``.
"""

from __future__ import annotations

import dataclasses
import functools

import logging

import gymnasium as gym
import numpy as np

from common.config import EnvConfig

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
    """An environment the project cannot run (unknown id, non-Box spaces)."""


@dataclasses.dataclass(frozen=True)
class EnvSpec:
    env_id: str
    obs_shape: tuple
    act_shape: tuple
    act_low: np.ndarray
    act_high: np.ndarray
    max_episode_steps: int | None


def make_env(config: EnvConfig) -> gym.Env:
    try:
        kwargs = {"max_episode_steps": config.max_episode_steps} if config.max_episode_steps else {}
        env = gym.make(config.id, **kwargs)
    except gym.error.Error as exc:
        raise EnvError(f"env.id {config.id!r}: {exc}") from None
    if not isinstance(env.observation_space, gym.spaces.Box) or not isinstance(env.action_space, gym.spaces.Box):
        env.close()
        raise EnvError(f"env.id {config.id!r}: observation and action spaces must be Box "
                       f"(got {env.observation_space} and {env.action_space})")
    return env


@functools.lru_cache(maxsize=32)
def _spec_for(env_id: str, max_episode_steps: int) -> EnvSpec:
    env = make_env(EnvConfig(id=env_id, num_envs=1, max_episode_steps=max_episode_steps))
    try:
        limit = env.spec.max_episode_steps if env.spec is not None else None
        return EnvSpec(env_id, tuple(env.observation_space.shape), tuple(env.action_space.shape),
                       env.action_space.low.astype(np.float32), env.action_space.high.astype(np.float32),
                       limit)
    finally:
        env.close()


def env_spec(config: EnvConfig) -> EnvSpec:
    return _spec_for(config.id, config.max_episode_steps)


def mujoco_state(env: gym.Env) -> tuple[np.ndarray, np.ndarray] | None:
    data = getattr(env.unwrapped, "data", None)
    if data is None or not hasattr(data, "qpos"):
        return None
    return np.array(data.qpos, dtype=np.float64), np.array(data.qvel, dtype=np.float64)


class EnvPool:
    """N environments stepped in turn; observations and rewards come back as (N, ...) arrays."""

    def __init__(self, config: EnvConfig, seed: int, record_state: bool = False):
        self.config = config
        self.record_state = record_state
        self.envs = [make_env(config) for _ in range(config.num_envs)]
        self.spec = env_spec(config)
        self.num_envs = len(self.envs)
        self._seed = seed
        self.obs = np.stack([env.reset(seed=seed + i)[0] for i, env in enumerate(self.envs)]).astype(np.float32)
        # MuJoCo (qpos, qvel) matching self.obs, and matching final_obs after a step.
        self.states = [mujoco_state(env) for env in self.envs] if record_state else None
        self.final_states = list(self.states) if record_state else None

    def step(self, actions: np.ndarray):
        """Step every env. Returns (next_obs, rewards, terminated, truncated, final_obs).

        ``next_obs[i]`` is the first observation of a new episode where env i ended, and
        ``final_obs[i]`` its true last observation (equal to ``next_obs[i]`` otherwise).
        """
        n = self.num_envs
        rewards = np.zeros(n, np.float32)
        terminated = np.zeros(n, bool)
        truncated = np.zeros(n, bool)
        final_obs = np.empty_like(self.obs)
        clipped = np.clip(actions, self.spec.act_low, self.spec.act_high)
        for i, env in enumerate(self.envs):
            obs, reward, term, trunc, _ = env.step(clipped[i])
            final_obs[i] = obs
            rewards[i], terminated[i], truncated[i] = reward, term, trunc
            if self.record_state:
                self.final_states[i] = mujoco_state(env)
            if term or trunc:
                obs, _ = env.reset()
                if self.record_state:
                    self.states[i] = mujoco_state(env)
            elif self.record_state:
                self.states[i] = self.final_states[i]
            self.obs[i] = obs
        return self.obs, rewards, terminated, truncated, final_obs

    def close(self) -> None:
        for env in self.envs:
            env.close()
