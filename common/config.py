"""Configuration: one dataclass per component, one TOML file per run, ``--set a.b=value`` overrides.

A run's config is resolved once (preset or file, then overrides), checked as a whole, printed at
start, stored in the run folder, in MCAP metadata and in every checkpoint. A wrong key or value
is refused before anything starts, with a message naming the key and what is allowed.
"""

from __future__ import annotations

import dataclasses
import json
import math
import re
import tomllib
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from zforce.common.protocol import MAX_TRAJ_BYTES

# The matmul precisions a component may ask for (common/precision.py resolves "auto").
PRECISIONS = ("float32", "bfloat16", "auto")


class ConfigError(ValueError):
    """A config a user wrote wrong; the message says which key and what is allowed."""


def choice(default: str, *allowed: str, doc: str = ""):
    return field(default=default, metadata={"choices": (default, *allowed), "doc": doc})


@dataclass
class BusConfig:
    """How this process joins the Zenoh bus."""

    mode: str = choice("peer", "client", "router", doc="Zenoh session mode")
    listen: list[str] = field(default_factory=list)    # endpoints to listen on, e.g. tcp/127.0.0.1:7447
    connect: list[str] = field(default_factory=list)   # endpoints to connect to
    multicast_scouting: bool = False                   # off: explicit endpoints only
    shared_memory: bool = True                         # Zenoh SHM between local processes
    # How long reliable publishers keep what they sent, for receivers that come back (a
    # recorder or learner paused, restarted or slow): what they miss within this is recovered,
    # beyond it detected and counted (Bus section of docs/architecture.md).
    recovery_s: float = 30.0
    # Zenoh caches count samples, not seconds: a reliable publisher's history holds
    # ceil(recovery_s * history_rate_hz) samples (history_rate_hz: an upper bound on its rate),
    # but never more than history_mib of memory (counted in samples of its first put's size).
    history_rate_hz: float = 250.0
    history_mib: int = 256
    # Security (docs/architecture.md, "Security"): a folder from `zforce certs` ("" = plain TCP).
    # With it every link is mutual TLS (tls/<host>:<port> endpoints only) and the process shows
    # the router the certificate tls_role names (DIR/<tls_role>.pem + .key); each CLI role sets
    # it (router, learner, recorder, actor, or actor-<name>).
    tls_dir: str = ""
    tls_role: str = ""
    # The lighter alternative: Zenoh user/password. For the router, a file of user:password
    # lines (who may connect); for any other role, a file whose one line is its own user:password.
    usrpwd_file: str = ""

    def __post_init__(self):
        if not (self.recovery_s > 0 and self.history_rate_hz > 0 and self.history_mib >= 1):
            raise ConfigError("bus.recovery_s: recovery_s and history_rate_hz must be > 0, history_mib >= 1")
        secured = "bus.tls_dir" if self.tls_dir else "bus.usrpwd_file" if self.usrpwd_file else ""
        if secured and self.mode == "peer":
            # Peers mesh directly with each other, around the router and its access control.
            raise ConfigError(f"bus.mode: with {secured} a process is the router or one of its clients "
                              f"(--mode client, which --tls sets), not a peer")
        if self.tls_dir:
            for key, endpoints in (("bus.listen", self.listen), ("bus.connect", self.connect)):
                plain = [e for e in endpoints if not e.startswith("tls/")]
                if plain:
                    raise ConfigError(f"{key}: {plain[0]!r} is not a TLS endpoint but bus.tls_dir is set: "
                                      f"use tls/<host>:<port> (plain TCP is refused, never a silent downgrade)")


@dataclass
class EnvConfig:
    """The environments every actor runs."""

    id: str = "Reacher-v5"         # any gymnasium id with Box observation and action spaces
    num_envs: int = 8              # environments per actor process, stepped with one batched policy call
    max_episode_steps: int = 0     # 0: the environment's own limit
    # What the chunks record as obs: the state vector, or RGB frames rendered offscreen
    # (image_size x image_size x 3 uint8; the paper's 64x64; MuJoCo needs MUJOCO_GL=egl
    # or osmesa without a display). Experts, PPO and random actors act on the state either way.
    obs: str = choice("state", "pixels", doc="recorded observation")
    image_size: int = 64


@dataclass
class ActorConfig:
    """An actor process: environments, a behaviour, publishing."""

    behaviour: str = choice("ppo", "random", "expert", "imitate", "mpc", "explore", "pursuit",
                            doc="how actions are chosen (pursuit: the CarRacing controller)")
    expert: str = ""                # behaviour "expert": a PPO checkpoint (its .json, or a checkpoints folder)
    # behaviours "expert" and "imitate": act with the policy's mean (its mode; the argmax for
    # Discrete actions), or false: draw from the policy (BabyAI: an argmax policy can loop)
    deterministic: bool = True
    chunk_length: int = 64          # steps per trajectory chunk (a chunk never spans an episode end)
    record_state: bool = False      # also send MuJoCo qpos/qvel per step
    device: str = "cpu"
    torch_threads: int = 1
    stats_interval_s: float = 1.0
    weights_timeout_s: float = 60.0  # how long to wait for the learner's first weights
    max_env_steps: int = 0          # stop after this many steps (0: until told to stop)
    max_episodes: int = 0           # stop after this many finished episodes (0: until told to stop)
    # On-policy pacing: after this many env steps under one policy version, publish the open
    # chunks and wait for newer weights (0: never wait). PPO presets set batch_steps / actors,
    # so no env step is wasted on data the learner would drop as stale.
    steps_per_version: int = 0
    max_wait_s: float = 30.0        # longest wait for new weights before going on regardless
    # On stop, stay (serving the history of what it published) until the run's recorder says it
    # has recorded every chunk of this actor, at most this long: a recorder that was paused or
    # restarted just before the end would otherwise find the history gone with the actor. As
    # long as bus.recovery_s by default, the window a receiver has to come back in.
    flush_timeout_s: float = 30.0


@dataclass
class PPOConfig:
    """PPO on environment reward (CleanRL's continuous-action settings by default)."""

    hidden: list[int] = field(default_factory=lambda: [64, 64])
    lr: float = 3e-4
    anneal_lr: bool = True
    gamma: float = 0.99
    gae_lambda: float = 0.95
    clip: float = 0.2
    epochs: int = 10
    minibatch_size: int = 64
    batch_steps: int = 2048         # env steps per update
    ent_coef: float = 0.0
    vf_coef: float = 0.5
    max_grad_norm: float = 0.5
    init_log_std: float = 0.0
    norm_obs: bool = True
    norm_reward: bool = True
    obs_clip: float = 10.0
    reward_clip: float = 10.0


@dataclass
class CurriculumConfig:
    """PPO's curriculum (learner/curriculum.py): a reset option stepped through ``levels`` once
    the policy solves each (the paper's BabyAI expert: room size 6, +2 per level, up to 15)."""

    option: str = "room_size"       # the env's reset option the levels set
    levels: list[int] = field(default_factory=list)  # empty: no curriculum
    success_rate: float = 0.9       # solved: this share of the window's episodes end in success
    window_episodes: int = 200      # episodes of the current level the rate is taken over

    def __post_init__(self):
        if not 0 < self.success_rate <= 1 or self.window_episodes < 1 or not self.option:
            raise ConfigError("curriculum.success_rate: in (0, 1], window_episodes >= 1, option not empty")


@dataclass
class ElboConfig:
    """The latent model's objective and its optimisation (learner/elbo.py); paper appendix."""

    kl_start: float = 0.2           # paper: tuned in [0.15, 0.2, 0.25]
    kl_step: float = 0.0005         # KL weight increase per iteration, up to 1 (HalfCheetah README: 1e-6)
    aux_weight: float = 0.0005      # beta (HalfCheetah README: 1e-4)
    lr: float = 1e-3                # paper: tuned in [1e-3, 5e-4, 1e-4, 5e-5]
    grad_clip: float = 100.0        # gradient-norm clipping (authors: 100 for HalfCheetah)
    chunk_length: int = 250         # training chunk: 1000-step episodes train as 4 x 250


@dataclass
class ModelSizes:
    """The latent model's sizes (common/model.py), also the baselines'; the authors' HalfCheetah
    sizes are embed/hidden/latent/mlp 512/512/256/256."""

    embed: int = 256                # observation embedding (input of both LSTMs)
    hidden: int = 256               # forward and backward LSTM size (authors: 512)
    latent: int = 64                # z size (authors: 256)
    mlp: int = 256                  # hidden width of every MLP head (prior, posterior, decoders, aux)
    # Pixel observations: the conv encoder's channels (kernel 4, stride 2, batch norm, leaky ReLU;
    # the authors' 32-64-128-256 at 64x64); the decoder mirrors them with transposed convs.
    conv_channels: list[int] = field(default_factory=lambda: [32, 64, 128, 256])
    # Grid observations (BabyAI's 7x7 symbolic view): the small encoder's channels (kernel 2,
    # stride 1, leaky ReLU), flattened into a linear layer to ``embed``.
    grid_channels: list[int] = field(default_factory=lambda: [16, 32, 64])
    # A learned reward head p(r_t | h_{t-1}, z_t), trained with the model (its -log p added to
    # the ELBO); the planner scores candidates with its mean when planner.reward = "learned".
    reward_head: bool = False
    # Beyond the paper: the observation decoder predicts o_t - o_{t-1} (its mean added to the
    # previous observation, in normalised units), as PETS and mbrl-lib predict state deltas. The
    # paper's decoder predicts o_t itself, which on the wheeled task left the car's position
    # to within 3 cm when it moves at most 6 cm a step (README, "The position the model could
    # not hold"). State observations only.
    obs_residual: bool = False


@dataclass
class PlannerConfig:
    """Model-predictive control (planner/; paper, Algorithm 1). Defaults: the paper's wheeled
    setting (m = 2048 candidates, replan every k = 19 steps) with T_MPC = 20 (SeCTAR's mpc_plan)."""

    # shooting: the best of m candidates (the paper); cem / mppi: `iterations` rounds of
    # refinement over the sequence, m // iterations candidates each (the same rollout budget).
    method: str = choice("shooting", "cem", "mppi", doc="how the candidate sequences are chosen")
    # latent: plan over z_{1:T} (the paper); action: plan over a_{1:T} with z from the prior
    # (the baseline the paper's claim is tested against), at the same budget.
    space: str = choice("latent", "action", doc="what the planner searches over")
    # sequential: z_t ~ p(z_t | h_{t-1}) (the paper); fixed: z_t ~ N(0, I) (SeCTAR).
    prior: str = choice("sequential", "fixed", doc="where latent candidates are drawn from")
    candidates: int = 2048          # m: model rollouts per plan (per environment)
    horizon: int = 20               # T_MPC
    execute: int = 19               # k: real steps executed from each plan
    iterations: int = 1             # cem / mppi refinement rounds (shooting: 1)
    elites: int = 64                # cem: the best candidates refitted each round
    temperature: float = 0.5        # mppi: softmax temperature over returns (in units of their std)
    min_std: float = 0.05           # cem / mppi: the sampling std never shrinks below this
    # The real history a plan starts from: 0, the whole episode so far (the paper: h after every
    # real observation); L > 0, h re-run from the initial state over the last L real steps only,
    # as the model is trained on windows (mbrl.seq_len) that start from the initial state.
    context: int = 0
    # task: the environment's reward written as a function of predicted observations
    # (planner/rewards.py); learned: the model's reward head (model.reward_head = true);
    # shaped: the wheeled tasks' reward plus potential-based shaping toward the current goal
    # (beyond the paper: its sparse reward lies beyond a plan's horizon).
    reward: str = choice("task", "learned", "shaped", doc="what scores a candidate")
    # auto: bf16 where the device multiplies in bf16 natively (AMX, AVX512-BF16, CUDA), else
    # fp32 (common/precision.py: elsewhere a bf16 matmul runs 100x slower than fp32).
    precision: str = choice(*PRECISIONS, doc="the rollout's matmul precision")
    # On CPU the LSTM cell step, the prior's sample and the candidates' noise as compiled C loops
    # (planner/kernels.py), built on first use with the machine's C compiler; false, or no
    # compiler: torch ops (and torch.randn).
    native: bool = True
    # Beyond the paper: the search's standard-normal draws AR(1) over the plan's steps,
    # eps_t = rho eps_{t-1} + sqrt(1 - rho^2) xi_t, each still N(0, 1) (colored-noise sampling,
    # as iCEM's): in latent space the noise of z_t, in action space round one's uniform draws
    # through the normal CDF (so each stays uniform). 0: iid draws (the paper's). A wheeled
    # car needs a command held for about 19 steps to reach speed.
    noise_correlation: float = 0.0
    # Beyond the paper: in latent space each candidate's actions are the action decoder's draws,
    # mean + std x eps^a with eps^a searched beside z's noise (and executed as planned), not its
    # mean. Where z carries little of the action, the decoder's mean is nearly the same for
    # every candidate (the wheeled runs: 1 rad/s apart on a +-20 box), so there is nothing to choose.
    action_sample: bool = False

    def __post_init__(self):
        if self.action_sample and self.space != "latent":
            raise ConfigError("planner.action_sample draws the decoded action: for space = 'latent' only")
        if not 0.0 <= self.noise_correlation < 1.0:
            raise ConfigError(f"planner.noise_correlation: {self.noise_correlation} is not in [0, 1)")
        if not (self.candidates >= 1 and self.horizon >= 1 and 1 <= self.execute <= self.horizon):
            raise ConfigError("planner.execute: need candidates >= 1, horizon >= 1 and 1 <= execute <= horizon")
        if not (self.iterations >= 1 and self.candidates // self.iterations >= max(2, min(self.elites, 2))):
            raise ConfigError("planner.iterations: >= 1, with at least 2 candidates per round")
        if self.method != "shooting" and self.candidates % self.iterations:
            # m // iterations a round would spend less than shooting's m x T (the remainder dropped)
            raise ConfigError(f"planner.iterations: {self.method} splits the {self.candidates} candidates into "
                              f"{self.iterations} equal rounds, so iterations must divide candidates "
                              f"(the same rollout budget as shooting)")
        if self.context < 0:
            raise ConfigError("planner.context: >= 0 (0: the whole episode)")
        if not (self.elites >= 1 and self.temperature > 0 and self.min_std >= 0):
            raise ConfigError("planner.elites: elites >= 1, temperature > 0, min_std >= 0")


@dataclass
class MbrlConfig:
    """The model-based loop (learner.method = "mbrl"; paper, Algorithm 2, distributed)."""

    explore_len: int = 19           # mpc_explore_len: exploration steps from each start state
    # Beyond the paper: pi_omega's exploration noise as AR(1) per action dimension,
    # eps_t = rho eps_{t-1} + sqrt(1 - rho^2) xi_t (marginally N(0, 1), so log pi is the
    # Gaussian's as before); fresh at each start state and episode. 0: the paper's iid draws.
    # A wheeled car needs a command held for about 19 steps to reach speed; iid draws jitter it.
    explore_noise_correlation: float = 0.0
    # Algorithm 2's first line: data from the random initial pi_omega before the model trains.
    seed_steps: int = 5_000
    replay_steps: int = 200_000     # the replay buffer's bound, in env steps (oldest out first)
    batch_size: int = 16            # sequences per model update
    seq_len: int = 50               # steps per training sequence (a window of an episode)
    fresh_fraction: float = 0.5     # share of each batch from chunks not trained on yet
    # The replayed share's windows: steps, uniform over the buffer's env steps (a run weighs
    # max(1, steps / seq_len)); windows, uniform over windows (a run weighs its start
    # positions: long MPC runs dominate, a short exploration run's steps are drawn about
    # seq_len times less often; less padding per batch). learner/replay.py.
    replay_weighting: str = choice("steps", "windows", doc="what the replayed windows are uniform over")
    model_updates_per_chunk: float = 0.5  # model updates per arriving chunk (the replay ratio)
    # The model updates the learner may owe (arrived chunks x model_updates_per_chunk, not yet
    # made) before it holds its exploration actors and the next starts message (until half is
    # left): exploration then waits for the model, so the replay ratio holds even where the
    # learner is slower than its actors (a large value: exploration paced by starts_every alone).
    max_updates_owed: int = 32
    # The MPC actors wait only past this many times max_updates_owed (until half of
    # max_updates_owed is left, as exploration): the exploration actors are held first, so the
    # planners keep their share of the data unless they alone outrun the learner. 1: both
    # behaviours held from max_updates_owed.
    mpc_hold_factor: float = 2.0
    # At the budget's end (learner.env_steps reached) the learner makes the updates still owed,
    # for up to this many seconds, before its final weights and checkpoint: the ratio then holds
    # to the end. 0: none. A stop before the budget (Ctrl-C) does not wait; --resume pays them.
    finish_updates_s: float = 15.0
    publish_every: int = 10         # model updates between weights/model broadcasts
    starts_every: int = 10          # model updates between start-state broadcasts
    starts_per_message: int = 64    # states per starts message
    starts_from_last: int = 64      # pick start states from the newest this-many MPC chunks
    # The exploration reward: the negative regularised ELBO per step (the learner's own per-step
    # loss terms, learner/elbo.py) times this (-1 rewards what the model explains: the sign the
    # code had before 2026-12-23, kept as an ablation).
    reward_scale: float = 1.0
    # auto: bf16 autocast where the learner's device multiplies in bf16 natively, else fp32.
    precision: str = choice(*PRECISIONS, doc="the model update's autocast precision")
    # The actions the model trains on and the exploration reward scores: executed, each chunk's
    # recorded actions clipped to the env's box, as the env applied them (common/envs.py clips
    # before it steps); sampled, the actions as recorded, pi_omega's Gaussian draws, which PPO
    # still trains on either way. Until 2026-12-24 the model had the sampled ones: 54 % of a
    # wheeled run's exploration steps lay outside the box at its start and 84 % at its end
    # (|a| up to 132 on +-20), an action beyond the box paying the ELBO reward for what the env
    # never did (learner/mbrl.py, ``executed``).
    model_actions: str = choice("executed", "sampled", doc="what the model sees of each step's action")

    def __post_init__(self):
        if not (self.explore_len >= 1 and self.batch_size >= 1 and self.seq_len >= 2
                and 0 <= self.fresh_fraction <= 1 and self.replay_steps >= self.seq_len):
            raise ConfigError("mbrl.explore_len: explore_len >= 1, batch_size >= 1, seq_len >= 2, "
                              "fresh_fraction in [0, 1], replay_steps >= seq_len")
        if not (self.publish_every >= 1 and self.starts_every >= 1 and self.starts_per_message >= 1
                and self.starts_from_last >= 1 and self.model_updates_per_chunk > 0):
            raise ConfigError("mbrl.publish_every: publish_every, starts_every, starts_per_message and "
                              "starts_from_last >= 1, model_updates_per_chunk > 0")
        if not 0 <= self.explore_noise_correlation < 1:
            raise ConfigError(f"mbrl.explore_noise_correlation: in [0, 1) (0: iid exploration noise), "
                              f"got {self.explore_noise_correlation}")
        if self.max_updates_owed < 1:
            raise ConfigError(f"mbrl.max_updates_owed: >= 1 (the model updates the learner may owe before "
                              f"exploration waits for it), got {self.max_updates_owed}")
        if not (math.isfinite(self.reward_scale) and self.reward_scale != 0):
            raise ConfigError(f"mbrl.reward_scale: a finite, non-zero factor of the exploration reward, "
                              f"got {self.reward_scale}")
        if not (math.isfinite(self.mpc_hold_factor) and self.mpc_hold_factor >= 1):
            raise ConfigError(f"mbrl.mpc_hold_factor: >= 1 (the MPC actors wait past this many times max_updates_owed, "
                              f"the exploration actors at it), got {self.mpc_hold_factor}")
        if not (math.isfinite(self.finish_updates_s) and 0 <= self.finish_updates_s <= 30):
            raise ConfigError(f"mbrl.finish_updates_s: in [0, 30] seconds (the launcher gives a stopping learner "
                              f"60 s, its drain 10 s of them), got {self.finish_updates_s}")


@dataclass
class ImitationConfig:
    """Imitation learning from a dataset (learner.method = latent | recurrent-*); paper appendix."""

    dataset: str = ""               # an .mcap file from `zforce collect`, a folder, or several joined by ','
    max_episodes: int = 0           # use at most this many episodes (0: all)
    test_fraction: float = 0.1      # held-out episodes for the test NLL
    batch_size: int = 16            # episodes per iteration
    iterations: int = 2000          # the training budget
    publish_every: int = 20         # iterations between weight broadcasts (evaluation actors adopt them)
    test_every: int = 100           # iterations between test-set evaluations
    prediction_prefix: int = 20     # open-loop prediction test: steps read before rolling out
    # Training starts when the recorder and an evaluation actor are up (or after this long),
    # so the whole curve is recorded; the run ends once final_episodes evaluation episodes of
    # the final weights came back (or after eval_timeout_s). Every earlier version is played
    # for one episode per evaluation env (actor.steps_per_version).
    final_episodes: int = 20
    wait_for_eval_s: float = 120.0
    eval_timeout_s: float = 300.0


@dataclass
class LearnerConfig:
    """The learner process: intake, training, weights, checkpoints."""

    method: str = choice("ppo", "latent", "recurrent-policy", "recurrent-decoder", "mbrl",
                         doc="ppo: RL on env reward; mbrl: the model-based loop (paper, Algorithm 2); "
                             "the others: imitation from imitate.dataset")
    # The learner's stop condition: a method that learns from actors' data (ppo) says
    # learner/done once it has received this many env steps; imitation ends after
    # imitate.iterations. The launcher stops the run when the learner is done.
    env_steps: int = 100_000
    device: str = "cpu"
    torch_threads: int = 1
    max_policy_lag: int = 2          # chunks more than this many versions old are dropped and counted
    queue_chunks: int = 8192         # bounded intake queue (Zenoh FIFO), in chunks
    checkpoint_every: int = 10       # updates between checkpoints (and one at shutdown)
    keep_checkpoints: int = 3
    stats_interval_s: float = 1.0
    # Update on a partial batch when no chunk arrived for this long (every live actor is
    # waiting for weights, e.g. because one actor died and its share will not come).
    idle_update_s: float = 2.0


@dataclass
class RecorderConfig:
    """The recorder process: every key under the run's prefix to MCAP."""

    chunk_kib: int = 256
    flush_interval_s: float = 1.0
    max_file_mib: int = 1024
    queue_samples: int = 65536       # per data key (traj, episodes, weights, starts): FIFO, never dropped
    other_queue_samples: int = 16384  # stats and unknown keys: overflow is dropped and counted

    def __post_init__(self):
        if not (self.queue_samples >= 1 and self.other_queue_samples >= 1):
            raise ConfigError("recorder.queue_samples: queue_samples and other_queue_samples must be >= 1")


@dataclass
class LaunchConfig:
    """What ``zforce launch`` starts and when it stops."""

    actors: int = 2
    max_restarts: int = 3            # per actor slot, and for the learner and the recorder
    progress_interval_s: float = 2.0
    port: int = 0                    # the launcher's listen port on 127.0.0.1 (0: pick a free one)
    max_wall_s: float = 0.0          # stop after this long regardless (0: no limit)
    # Per actor slot, its behaviour (slot i runs behaviours[i % len]); empty: actor.behaviour
    # for every slot. The model-based presets run MPC and exploration actors side by side.
    behaviours: list[str] = field(default_factory=list)


@dataclass
class RunConfig:
    """A whole run."""

    name: str = "run"
    seed: int = 0
    run_dir: str = ""                # "" -> runs/<name>-<timestamp>
    bus: BusConfig = field(default_factory=BusConfig)
    env: EnvConfig = field(default_factory=EnvConfig)
    actor: ActorConfig = field(default_factory=ActorConfig)
    ppo: PPOConfig = field(default_factory=PPOConfig)
    curriculum: CurriculumConfig = field(default_factory=CurriculumConfig)
    learner: LearnerConfig = field(default_factory=LearnerConfig)
    imitate: ImitationConfig = field(default_factory=ImitationConfig)
    model: ModelSizes = field(default_factory=ModelSizes)
    elbo: ElboConfig = field(default_factory=ElboConfig)
    planner: PlannerConfig = field(default_factory=PlannerConfig)
    mbrl: MbrlConfig = field(default_factory=MbrlConfig)
    recorder: RecorderConfig = field(default_factory=RecorderConfig)
    launch: LaunchConfig = field(default_factory=LaunchConfig)

    def __post_init__(self):
        behaviours = ActorConfig.__dataclass_fields__["behaviour"].metadata["choices"]
        checks = [
            (self.env.num_envs >= 1, "env.num_envs", "must be >= 1"),
            (self.actor.chunk_length >= 1, "actor.chunk_length", "must be >= 1"),
            (self.actor.torch_threads >= 1, "actor.torch_threads", "must be >= 1"),
            (self.learner.torch_threads >= 1, "learner.torch_threads", "must be >= 1"),
            (self.ppo.batch_steps >= self.ppo.minibatch_size >= 1, "ppo.minibatch_size",
             "must be between 1 and ppo.batch_steps"),
            (self.ppo.epochs >= 1, "ppo.epochs", "must be >= 1"),
            (0 < self.ppo.gamma <= 1 and 0 <= self.ppo.gae_lambda <= 1, "ppo.gamma",
             "gamma in (0, 1], gae_lambda in [0, 1]"),
            (self.ppo.lr > 0, "ppo.lr", "must be > 0"),
            (len(self.ppo.hidden) >= 1 and all(h >= 1 for h in self.ppo.hidden), "ppo.hidden",
             "a non-empty list of positive layer sizes"),
            (self.actor.behaviour != "expert" or bool(self.actor.expert), "actor.expert",
             "behaviour 'expert' needs actor.expert = a checkpoint path"),
            (all(b in behaviours for b in self.launch.behaviours), "launch.behaviours",
             f"each one of {', '.join(behaviours)}"),
            (self.planner.reward != "learned" or self.model.reward_head, "planner.reward",
             "'learned' scores with the model's reward head: set model.reward_head = true"),
            (self.planner.reward != "shaped" or self.env.id.startswith("zforce/WheeledGoals"), "planner.reward",
             f"'shaped' is defined for the wheeled tasks (zforce/WheeledGoals*), not env.id {self.env.id!r}"),
            (self.learner.method in ("ppo", "mbrl") or bool(self.imitate.dataset), "imitate.dataset",
             f"learner.method {self.learner.method!r} trains from a dataset: set imitate.dataset"),
            (self.imitate.batch_size >= 1 and self.imitate.iterations >= 1 and self.imitate.publish_every >= 1,
             "imitate.batch_size", "batch_size, iterations and publish_every must be >= 1"),
            (0 <= self.imitate.test_fraction < 1, "imitate.test_fraction", "in [0, 1)"),
            (self.imitate.final_episodes >= 1, "imitate.final_episodes", "must be >= 1"),
            (self.env.image_size >= 8, "env.image_size", "must be >= 8"),
            (self.env.obs == "state" or (self.actor.chunk_length + 1) * 3 * self.env.image_size ** 2 <= MAX_TRAJ_BYTES // 2,
             "actor.chunk_length", f"a chunk of frames must stay under {MAX_TRAJ_BYTES // 2 // 2**20} MiB "
             "(the wire protocol's trajectory cap, with room for the rest): lower actor.chunk_length"),
            (self.env.obs == "state" or self.learner.method != "ppo" or self.actor.behaviour != "ppo",
             "env.obs", "the PPO learner trains on state vectors: pixels need learner.method = latent | "
             "recurrent-policy | recurrent-decoder"),
            (bool(self.model.conv_channels) and all(c >= 1 for c in self.model.conv_channels),
             "model.conv_channels", "one or more positive channel counts"),
            (min(self.model.embed, self.model.hidden, self.model.latent, self.model.mlp) >= 1,
             "model.embed", "embed, hidden, latent and mlp must be >= 1"),
            (self.learner.max_policy_lag >= 0, "learner.max_policy_lag", "must be >= 0"),
            (self.learner.queue_chunks >= 1, "learner.queue_chunks", "must be >= 1"),
            (self.launch.actors >= 1, "launch.actors", "must be >= 1"),
            (self.learner.env_steps >= 1, "learner.env_steps", "must be >= 1"),
            (0 <= self.launch.port < 65536, "launch.port", "0..65535"),
            (self.recorder.chunk_kib >= 1 and self.recorder.max_file_mib >= 1, "recorder.chunk_kib",
             "chunk_kib and max_file_mib must be >= 1"),
            (self.name.replace("-", "").replace("_", "").isalnum(), "name",
             "letters, digits, '-' and '_' only (it is a key-expression segment)"),
        ]
        for ok, key, message in checks:
            if not ok:
                raise ConfigError(f"{key}: {message}")
        for key, device in (("actor.device", self.actor.device), ("learner.device", self.learner.device)):
            if not (device == "cpu" or re.fullmatch(r"cuda(:\d+)?", device) or device == "mps"):
                raise ConfigError(f"{key}: {device!r} is not a device (allowed: cpu, cuda, cuda:N, mps)")


# ------------------------------------------------------------------------------- building
def _is_dataclass_type(tp) -> bool:
    return isinstance(tp, type) and dataclasses.is_dataclass(tp)


def _coerce(value: Any, tp: Any, key: str) -> Any:
    origin = typing.get_origin(tp)
    if origin is list:
        (item_type,) = typing.get_args(tp)
        if not isinstance(value, list):
            raise ConfigError(f"{key}: expected a list, got {value!r}")
        return [_coerce(v, item_type, f"{key}[]") for v in value]
    if origin in (typing.Union, types.UnionType):
        raise ConfigError(f"{key}: union types are not supported in config")
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{key}: expected true or false, got {value!r}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{key}: expected an integer, got {value!r}")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{key}: expected a number, got {value!r}")
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{key}: expected a string, got {value!r}")
        return value
    raise ConfigError(f"{key}: unsupported type {tp}")


def from_dict(cls, data: dict, prefix: str = ""):
    """Build dataclass ``cls`` from a nested dict, refusing unknown keys and wrong types."""
    if not isinstance(data, dict):
        raise ConfigError(f"{prefix.rstrip('.') or 'config'}: expected a table, got {data!r}")
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        where = prefix.rstrip(".") or "top level"
        raise ConfigError(f"unknown key {prefix}{unknown[0]!s} ({where} allows: {', '.join(fields)})")
    kwargs = {}
    for name, value in data.items():
        key, tp = f"{prefix}{name}", hints[name]
        if _is_dataclass_type(tp):
            kwargs[name] = from_dict(tp, value, prefix=f"{key}.")
            continue
        kwargs[name] = _coerce(value, tp, key)
        choices = fields[name].metadata.get("choices")
        if choices and kwargs[name] not in choices:
            raise ConfigError(f"{key}: {kwargs[name]!r} is not allowed (allowed: {', '.join(choices)})")
    return cls(**kwargs)


def to_dict(config) -> dict:
    return dataclasses.asdict(config)


def _parse_value(text: str) -> Any:
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text  # a bare word is a string


def _field_type(parts: list[str]) -> Any:
    """The declared type of ``RunConfig`` field ``a.b.c`` (None for a path that is not one)."""
    tp: Any = RunConfig
    for part in parts:
        if not _is_dataclass_type(tp):
            return None
        tp = typing.get_type_hints(tp).get(part)
    return tp


def apply_override(data: dict, assignment: str) -> None:
    if "=" not in assignment:
        raise ConfigError(f"--set {assignment!r}: expected key=value, e.g. ppo.lr=1e-4")
    key, text = assignment.split("=", 1)
    parts = key.strip().split(".")
    node = data
    for part in parts[:-1]:
        node = node.setdefault(part, {})
        if not isinstance(node, dict):
            raise ConfigError(f"--set {key}: {part} is not a table")
    value = _parse_value(text.strip())
    if _field_type(parts) is str and not isinstance(value, (str, list, dict)):
        # A string field given an unquoted number, bool or date (name=2024, run_dir=2024-01-01):
        # the user meant the text.
        value = text.strip()
    node[parts[-1]] = value


def load_file(path: str | Path) -> dict:
    """A TOML config file as a dict (not yet checked; :func:`resolve` checks it)."""
    path = Path(path)
    try:
        return tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise ConfigError(f"no such config file {str(path)!r}") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML: {exc}") from None


def resolve(data: dict, overrides: list[str] | tuple = ()) -> RunConfig:
    """A checked RunConfig from a config dict and ``--set`` overrides. Presets are found by
    ``zforce.deploy.configs.load``, which ends here."""
    data = json.loads(json.dumps(data))  # overrides must not change the caller's dict
    for assignment in overrides:
        apply_override(data, assignment)
    return from_dict(RunConfig, data)


def dumps_toml(config) -> str:
    """Render a config as TOML (scalars and lists of scalars suffice for ours)."""

    def render(value):
        if isinstance(value, bool):
            return "true" if value else "false"
        if isinstance(value, (int, float)):
            return repr(value)
        if isinstance(value, str):
            return json.dumps(value)
        if isinstance(value, list):
            return "[" + ", ".join(render(v) for v in value) + "]"
        raise TypeError(value)

    data = to_dict(config)
    lines = [f"{k} = {render(v)}" for k, v in data.items() if not isinstance(v, dict)]
    for table, values in data.items():
        if isinstance(values, dict):
            lines += ["", f"[{table}]"] + [f"{k} = {render(v)}" for k, v in values.items()]
    return "\n".join(lines) + "\n"


def loads_toml(text: str) -> RunConfig:
    return from_dict(RunConfig, tomllib.loads(text))
