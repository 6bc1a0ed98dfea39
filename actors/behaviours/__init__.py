"""Actor behaviours: how an actor chooses actions, behind one interface and a registry.

The actor loop (``actors/actor.py``) is the only caller, and calls a behaviour like this::

    behaviour = make_behaviour(config, spec, seed, fetch)  # fetch(stream) -> the learner's newest Weights
    pool = EnvPool(..., record_state=config.actor.record_state or behaviour.record_state)
    behaviour.attach(pool, bus)                   # e.g. read the task's goals, subscribe to starts
    subscribe to weights/<behaviour.weights_stream> unless it is None
    loop:
        for env i, qpos, qvel in behaviour.restores():   # exploration: start over from a state
            env i's open chunk ends truncated, its episode is summarised, pool.restore(i, ...)
        if not behaviour.ready(): poll weights, wait a moment, go on (no env step)
        behaviour.poll()                          # held weights may be loaded now -> True
        pool.reset_options = behaviour.env_options  # the learner's curriculum, at each env's next reset
        for each weights message on the stream:
            behaviour.offer_weights(message)      # True: loaded now; False: already held, or
                                                  # held until poll(); raises WeightsRejected
        obs = pool.obs if behaviour.acts_on == "obs" else pool.state_obs
        actions, logp = behaviour.act(obs)        # (N, *act), (N,) or None
        versions = behaviour.env_versions(N)      # the version that chose each env's action
        next_obs, rewards, terminated, truncated, ... = pool.step(actions)
        behaviour.observe(next_obs, terminated | truncated, rewards)
        chunks are stamped with behaviour.name and the oldest of their steps' versions, an
        episode summary with the version of its last step
        behaviour.metrics() joins the actor's stats
        on-policy pacing (actor.steps_per_version) waits for a newer version only while
        behaviour.paced, and stops waiting once behaviour.holds_weights

:class:`BaseBehaviour` gives every hook a no-op default, so a behaviour implements only what
it needs. A factory in :data:`REGISTRY` builds each behaviour from
``(config: RunConfig, spec: EnvSpec, seed: int, fetch)``; ``actor.behaviour`` names it.
"""

from __future__ import annotations

from typing import Callable, Protocol

import numpy as np

from zforce.common.protocol import Weights


class Behaviour(Protocol):
    """What the actor loop reads and calls (see the module docstring for when)."""

    name: str                   # stamped on chunks and episode summaries
    version: int                # the newest weights' version it holds (env_versions: per env)
    acts_on: str                # "obs": what chunks record (frames or states); "state_obs": state vectors
    weights_stream: str | None  # "policy", "model": the weights/<stream> it adopts; None: fixed
    record_state: bool          # it needs the MuJoCo state (qpos, qvel) of every step recorded
    env_options: dict | None    # the learner's reset options for the envs (a curriculum's level)

    @property
    def paced(self) -> bool:
        """Whether on-policy pacing applies now (False: play on without waiting)."""

    @property
    def holds_weights(self) -> bool:
        """Whether it holds checked weights that ``poll`` will load later."""

    def act(self, obs: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        """Actions (N, *act) float32 for the N envs' observations, and their log-probabilities
        (N,) float32 where the behaviour has them (PPO needs them), else None."""

    def env_versions(self, n: int) -> np.ndarray:
        """(n,) int64: the weights' version that chose each env's last action (``version`` for
        all, unless envs adopt new weights at their own episode starts)."""

    def attach(self, pool, bus) -> None:
        """Once, after the actor built its environments (common/envs.EnvPool) and joined the bus."""

    def observe(self, next_obs: np.ndarray, done: np.ndarray, rewards: np.ndarray) -> None:
        """After every env step: the observations (N, ...) the envs answered with, the first of
        a new episode where ``done`` (N,) bool, and the step's rewards (N,)."""

    def restores(self) -> list[tuple[int, np.ndarray, np.ndarray]]:
        """Before each step: the envs to start over from a MuJoCo state, as (index, qpos, qvel)."""

    def ready(self) -> bool:
        """Whether to step now; False: the actor waits (an explore actor that played its seed
        share waits for the learner's first start states)."""

    def metrics(self) -> dict:
        """Its own metrics for the actor's stats message (names with a ``<behaviour>/`` prefix)."""

    def offer_weights(self, weights: Weights) -> bool:
        """New weights from the learner. Checks them before anything is loaded (raising
        ``actors.adoption.WeightsRejected``, the held weights stay), and returns whether they
        were loaded now."""

    def poll(self) -> bool:
        """Called before every step: load held weights if the behaviour can now; True if it did."""


class BaseBehaviour:
    """No-op defaults for every hook of :class:`Behaviour`."""

    name = "base"
    version = 0
    acts_on = "state_obs"
    weights_stream: str | None = None
    record_state = False
    env_options: dict | None = None

    @property
    def paced(self) -> bool:
        return True

    @property
    def holds_weights(self) -> bool:
        return False

    def act(self, obs: np.ndarray):
        raise NotImplementedError

    def env_versions(self, n: int) -> np.ndarray:
        return np.full(n, self.version, np.int64)

    def attach(self, pool, bus) -> None:
        pass

    def observe(self, next_obs: np.ndarray, done: np.ndarray, rewards: np.ndarray) -> None:
        pass

    def restores(self) -> list[tuple[int, np.ndarray, np.ndarray]]:
        return []

    def ready(self) -> bool:
        return True

    def metrics(self) -> dict:
        return {}

    def offer_weights(self, weights: Weights) -> bool:
        return False

    def poll(self) -> bool:
        return False


Fetch = Callable[[str], Weights]  # stream name -> the learner's newest weights on it
Factory = Callable[..., Behaviour]  # (config: RunConfig, spec: EnvSpec, seed: int, fetch: Fetch)
REGISTRY: dict[str, Factory] = {}


def register(name: str) -> Callable[[Factory], Factory]:
    """Decorator: make ``factory`` the behaviour ``actor.behaviour = name`` builds."""

    def add(factory: Factory) -> Factory:
        REGISTRY[name] = factory
        return factory

    return add


def make_behaviour(config, spec, seed: int, fetch: Fetch) -> Behaviour:
    """The behaviour ``config.actor.behaviour`` names (the config loader checks the name)."""
    try:
        factory = REGISTRY[config.actor.behaviour]
    except KeyError:
        raise SystemExit(f"actor.behaviour {config.actor.behaviour!r}: no such behaviour "
                         f"(registered: {', '.join(sorted(REGISTRY))})") from None
    return factory(config, spec, seed, fetch)


# Each module registers its behaviours on import (after the definitions above, which they use).
from zforce.actors.behaviours import explore, imitate, mpc, policy, pursuit, random  # noqa: E402,F401
