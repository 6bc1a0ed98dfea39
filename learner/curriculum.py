"""A curriculum for the PPO learner: env options that step up once the policy solves the task.

The paper's BabyAI expert (appendix): PPO on PickupUnlock "with a room size of 6", the size
"increased by 2 at each level" up to 15. Here a curriculum is a list of values of one reset
option (``curriculum.option = "room_size"``, ``curriculum.levels = [6, 8, 10, 12, 14, 15]``). The
current level travels in every policy weights message as ``env_options`` (so the log holds
which policy version trained on which level); actors pass it to each env's next reset
(common/envs.EnvPool.reset_options), never to an episode under way.

An episode counts as solved when it terminates with a positive last reward (minigrid's
success: the reward is only given for completing the task). The level goes up once the last
``window_episodes`` episodes that *started* under a policy version of the current level (so
were played at it: the option applies at a reset) solve at least ``success_rate`` of the time. Episodes are read off the chunks the learner trains on, so the
curriculum sees exactly the data PPO sees.
"""

from __future__ import annotations

import collections
import logging

from zforce.common.config import CurriculumConfig
from zforce.common.protocol import TrajectoryChunk

log = logging.getLogger(__name__)

MAX_OPEN_EPISODES = 100_000


class Curriculum:
    def __init__(self, config: CurriculumConfig):
        self.config = config
        self.level = 0
        self.since_version = 0   # the first policy version that played the current level
        self.window: collections.deque[bool] = collections.deque(maxlen=config.window_episodes)
        self.episodes_at_level = 0
        # (actor, env_index, episode) -> the policy version of the episode's first chunk
        self.started: dict[tuple[str, int, int], int] = {}

    @property
    def active(self) -> bool:
        return bool(self.config.levels)

    def env_options(self) -> dict | None:
        if not self.active:
            return None
        return {self.config.option: self.config.levels[self.level]}

    def observe(self, chunks: list[TrajectoryChunk], next_version: int) -> bool:
        """Count the episodes that end in ``chunks``; step up a level when the window is solved
        (the policy version after this update, ``next_version``, is the first of the new level).
        True when the level changed."""
        if not self.active:
            return False
        for chunk in chunks:
            key = (chunk.actor, chunk.env_index, chunk.episode)
            if chunk.t0 == 0:
                self.started[key] = chunk.policy_version
            if not (chunk.terminated[-1] or chunk.truncated[-1]):
                continue
            started = self.started.pop(key, -1)
            if started < self.since_version:
                continue   # begun before the level's first version (or its start was not seen)
            self.window.append(bool(chunk.terminated[-1] and chunk.rewards[-1] > 0))
            self.episodes_at_level += 1
        while len(self.started) > MAX_OPEN_EPISODES:  # starts of episodes whose end never came
            self.started.pop(min(self.started, key=self.started.get))
        full = len(self.window) == self.window.maxlen
        if full and self.success_rate() >= self.config.success_rate and self.level < len(self.config.levels) - 1:
            log.info("curriculum: %s = %s solved (%.2f over %d episodes): now %s", self.config.option,
                     self.config.levels[self.level], self.success_rate(), len(self.window),
                     self.config.levels[self.level + 1])
            self.level += 1
            self.since_version = next_version
            self.window.clear()
            self.episodes_at_level = 0
            return True
        return False

    def success_rate(self) -> float:
        return sum(self.window) / len(self.window) if self.window else 0.0

    def metrics(self) -> dict:
        if not self.active:
            return {}
        return {"curriculum/level": self.level, f"curriculum/{self.config.option}": self.config.levels[self.level],
                "curriculum/success_rate": self.success_rate(), "curriculum/episodes_at_level": self.episodes_at_level}

    def state(self) -> dict:
        return {"level": self.level, "since_version": self.since_version, "window": list(self.window),
                "episodes_at_level": self.episodes_at_level}

    def load(self, state: dict | None, version: int) -> None:
        """A checkpoint's curriculum; its level's first version is the resumed one at the latest."""
        if not state or not self.active:
            return
        self.level = min(int(state["level"]), len(self.config.levels) - 1)
        self.since_version = min(int(state["since_version"]), version)
        self.window.extend(bool(v) for v in state.get("window", []))
        self.episodes_at_level = int(state.get("episodes_at_level", 0))
