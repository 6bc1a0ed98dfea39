"""The exploration policy pi_omega as a behaviour (paper, Algorithm 2, step 2).

pi_omega is the PPO Gaussian policy of the ``ppo`` behaviour, adopted from ``weights/policy`` as
the learner trains it on the negative ELBO of its own trajectories under the current model. It
plays from start states the learner picks from recent MPC trajectories (``starts``, protocol
``Starts``): each env restores a random state of the newest starts message, plays
``mbrl.explore_len`` steps, and starts over from another. Until the first starts message comes
it plays ordinary episodes from the env's own resets (Algorithm 2's first line: data from the
randomly initialised pi_omega), for at most ``mbrl.seed_steps`` env steps; then it waits for
them. Each state of a starts message is used once (in a random order); an env whose segment is
over when every state has been used waits for the next message. So exploration is what
Algorithm 2 makes it, a fixed amount from each batch of MPC states (``mbrl.starts_per_message``
x ``mbrl.explore_len`` steps per message per actor), paced by the learner's model updates
(a message every ``mbrl.starts_every``), and not a flood of episodes that outruns the planner
and the learner (on two cores it did: 30k of a 30k-step budget in 12 s, the planner's share
under 1k). Every chunk records qpos/qvel, so that a restored state and
the steps after it can be checked against the log.

Starts messages are checked where they arrive: kind, environment, state sizes; a bad one is
counted under ``rejected/starts_<reason>`` and the newest good one stays in use.

With ``mbrl.explore_noise_correlation`` = rho > 0 (beyond the paper) pi_omega's noise is AR(1)
per env and action dimension, eps_t = rho eps_{t-1} + sqrt(1 - rho^2) xi_t, drawn fresh at each
restore and episode start; each eps_t is N(0, 1), so the recorded log pi is the policy's
Gaussian one (for PPO an approximation: given the past noise the action is not drawn from pi).
"""

from __future__ import annotations

import logging
import math

import numpy as np
import torch

from zforce.actors.behaviours import register
from zforce.actors.behaviours.policy import PolicyBehaviour, _check_obs
from zforce.actors.hold import LearnerHold, hold_times
from zforce.common.policy import GaussianPolicy
from zforce.common.protocol import ProtocolError, Starts, decode

log = logging.getLogger(__name__)

MAX_STATE = 1e4   # |qpos|, |qvel| of a start state: far beyond what the MuJoCo tasks reach


class ExploreBehaviour(PolicyBehaviour):
    record_state = True

    def __init__(self, policy_behaviour: PolicyBehaviour, explore_len: int, seed: int, seed_steps: int = 0,
                 hold: tuple[float, float] | None = None, noise_correlation: float = 0.0):
        super().__init__("explore", policy_behaviour.policy, seed, deterministic=False, weights_stream="policy")
        if noise_correlation and not isinstance(self.policy, GaussianPolicy):
            raise SystemExit("mbrl.explore_noise_correlation needs a Box action space (a Gaussian pi_omega)")
        self.rho = float(noise_correlation)
        self.noise = None                        # (N, A) the AR(1) noise; None: draw fresh next step
        self.fresh: np.ndarray | None = None     # per env: its noise starts over (restore, episode end)
        self.version, self.sha = policy_behaviour.version, policy_behaviour.sha
        self.explore_len = explore_len
        self.seed_steps = seed_steps    # plain env steps before the first starts (0: no limit)
        self.plain_steps = 0
        self.rng = np.random.default_rng(seed)
        self.starts: Starts | None = None
        self.subscription = None
        self.segment_steps: np.ndarray | None = None
        self.unused: list[int] = []              # states of the newest message not played from yet
        self.waiting: np.ndarray | None = None   # per env: its segment is over, no state left
        self.sizes: tuple[int, int] | None = None
        self.env_id = ""
        self.counts = {"restores": 0, "starts_messages": 0}
        self.rejected: dict[str, int] = {}
        self.hold_times = hold          # (ttl_s, max_wait_s) of the learner's hold; None: never waits for it
        self.hold: LearnerHold | None = None

    def attach(self, pool, bus) -> None:
        self.segment_steps = np.zeros(pool.num_envs, np.int64)
        self.fresh = np.ones(pool.num_envs, bool)
        self.waiting = np.zeros(pool.num_envs, bool)
        self.env_id = pool.spec.env_id
        model = getattr(pool.envs[0].unwrapped, "model", None)
        if model is None:
            raise SystemExit(f"behaviour 'explore' restores MuJoCo states; {pool.spec.env_id} has none")
        self.sizes = (model.nq, model.nv)
        self.subscription = bus.subscribe(bus.topics.starts(), capacity=4, ring=True)
        if self.hold_times is not None:
            self.hold = LearnerHold(bus, "explore", *self.hold_times)

    def _take_starts(self) -> None:
        for received in self.subscription.drain():
            try:
                if received.attachment_error:
                    raise ProtocolError(received.attachment_error)
                message = decode(received.payload)
                if not isinstance(message, Starts):
                    raise ProtocolError("wrong_kind")
                if message.env_id != self.env_id:
                    raise ProtocolError("wrong_env", f"{message.env_id} != {self.env_id}")
                if (message.qpos.shape[1], message.qvel.shape[1]) != self.sizes:
                    raise ProtocolError("bad_shape", f"states of sizes {message.qpos.shape[1]}/"
                                                     f"{message.qvel.shape[1]}, the env has {self.sizes}")
                # Finite is not enough: a state no simulation visits (a velocity of 1e30) makes
                # MuJoCo unstable, and every chunk after it would be refused by the learner.
                if max(np.abs(message.qpos).max(), np.abs(message.qvel).max()) > MAX_STATE:
                    raise ProtocolError("out_of_range", f"a state value beyond {MAX_STATE:g}")
            except ProtocolError as exc:
                name = f"starts_{exc.reason}"
                self.rejected[name] = self.rejected.get(name, 0) + 1
                log.warning("refused a starts message: %s", exc)
                continue
            self.starts = message
            self.unused = list(self.rng.permutation(len(message.sources)))
            self.counts["starts_messages"] += 1

    def ready(self) -> bool:
        """Called after ``restores`` (which took in any new starts message): False while an env
        waits for a start state, or (before the first starts) once the seed share is played, or
        while the learner holds exploration (it owes more model updates than mbrl.max_updates_owed)."""
        if self.starts is None:
            ready = not self.seed_steps or self.plain_steps < self.seed_steps
        else:
            ready = not self.waiting.any()
        return ready and (self.hold is None or not self.hold.waiting())

    def act(self, obs: np.ndarray):
        if not self.rho:
            return super().act(obs)
        xi = torch.randn((len(obs), *self.policy.log_std.shape), generator=self.generator, device=self.device)
        if self.noise is None:
            self.noise = xi
        else:
            fresh = torch.as_tensor(self.fresh, device=self.device)[:, None]
            self.noise = torch.where(fresh, xi, self.rho * self.noise + math.sqrt(1 - self.rho ** 2) * xi)
        self.fresh[:] = False
        actions, logp = self.policy.act(obs, noise=self.noise)
        return actions.astype(np.float32), logp.astype(np.float32)

    def observe(self, next_obs: np.ndarray, done: np.ndarray, rewards: np.ndarray) -> None:
        self.fresh |= done
        if self.starts is None:
            self.plain_steps += len(done)
        self.segment_steps += 1
        self.segment_steps[done] = 0  # a natural episode end also begins a new segment

    def restores(self) -> list[tuple[int, np.ndarray, np.ndarray]]:
        """Before each step: envs whose segment is over (``explore_len`` steps since their last
        restore or episode start) take the next unused state of the newest starts message;
        with none left they wait (``ready`` is False) for the next message. An env whose
        episode ended naturally (mid-segment, or its seed episode just after the first starts
        arrived) plays that new episode's first ``explore_len`` steps from the env's reset."""
        if self.subscription is not None:
            self._take_starts()
        if self.starts is None:
            return []
        out = []
        for index in np.flatnonzero((self.segment_steps >= self.explore_len) | self.waiting):
            if not self.unused:
                self.waiting[index] = True
                continue
            pick = int(self.unused.pop())
            out.append((int(index), self.starts.qpos[pick], self.starts.qvel[pick]))
            self.segment_steps[index] = 0
            self.fresh[index] = True
            self.waiting[index] = False
            self.counts["restores"] += 1
        return out

    def metrics(self) -> dict:
        return {"explore/restores": self.counts["restores"],
                "explore/starts_messages": self.counts["starts_messages"],
                "explore/starts_id": self.starts.id if self.starts else None,
                **(self.hold.metrics("explore") if self.hold is not None else {}),
                **{f"rejected/{k}": v for k, v in self.rejected.items()}}


@register("explore")
def explore_behaviour(config, spec, seed: int, fetch) -> ExploreBehaviour:
    policy = _check_obs(PolicyBehaviour.from_learner(fetch("policy"), config.actor.device, seed), spec)
    return ExploreBehaviour(policy, config.mbrl.explore_len, seed, seed_steps=config.mbrl.seed_steps,
                            hold=hold_times(config), noise_correlation=config.mbrl.explore_noise_correlation)
