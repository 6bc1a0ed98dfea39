"""Model-based RL at a fixed env-step budget: latent MPC and its variants against action-space
MPC and model-free PPO, on HalfCheetah-v5 and zforce/WheeledGoals-v0 (paper, section 4.4).

Each run is a real ``zforce launch`` of the task's mbrl preset (learner, recorder, one MPC and
two exploration actors over Zenoh) or of the PPO preset with the same env-step budget; what is
reported is read back from the run's MCAP log and summary.json:

- ``reward_per_step``: the real reward per env step the planner earned over its last 100
  executed k-step segments (``mpc/segment_real_return`` / k in the MPC actor's final stats):
  how well it plans with the models of the run's end. At these budgets an MPC actor finishes
  few 1000-step episodes (a plan for 4 envs takes about a second on this CPU), so segments,
  not episodes, are what is scored; for PPO, the return per step of its last ``--last``
  episodes. Beside it, ``return_last``: the mean return of the last finished episodes (MPC or PPO);
- ``gap``: the planner's mean |predicted - real| return of its executed k-step segments
  (``mpc/segment_return_gap``): the model's honesty where it plans;
- wall-clock seconds, and the env steps each behaviour contributed.

Variants (planner settings on the same preset): ``latent`` (random shooting over z from the
sequential prior, the paper), ``latent-cem`` (4 rounds of CEM, same rollout budget),
``latent-fixed-prior`` (z ~ N(0, I), SeCTAR), ``latent-context`` (each plan from h re-run over
the last 50 real steps only, the windows the model trains on; ``planner.context``), ``action`` (shooting over actions, z from the
prior), ``ppo`` (the runtime's PPO on the task's reward); two ablations of the latent planner's loop:
``latent-replay-windows`` (replay uniform over windows, ``mbrl.replay_weighting``) and
``latent-reward-plus-elbo`` (the exploration reward's sign flipped, ``mbrl.reward_scale = -1``);
and ``latent-h5`` (plans of T = 5 steps executed whole, k = 5: the same model compute per env
step; its reward per step reads the last 100 segments, 500 steps against 1,900, and its gap is
over 5-step segments); ``latent-h10`` (the same with T = k = 10); ``latent-k5`` (T = 20 as the
paper, replanned every 5 steps: 4x the model compute per env step); ``latent-kl1`` (the KL weight at 1 from the first update,
``elbo.kl_start = 1``, where the default's warm-up reaches 1 only after 1,600 updates, about
a run's whole budget: a prior held closer to the posterior); ``latent-kl-fast`` (the warm-up 4x as
fast, ``elbo.kl_step = 0.002``: 1 at update 400); ``action-kl-fast`` (action-space MPC on that
warm-up); ``latent-shaped`` (the wheeled task only: the planner scores the sparse reward plus
potential-based shaping toward the current goal, ``planner.reward = "shaped"``; the run is
scored on the env's sparse reward as every other); ``latent-shaped-ar`` (the same, with the
exploration policy's noise AR(1) over time, ``mbrl.explore_noise_correlation = 0.95``, so that
exploration holds its wheel commands long enough for the car to drive); ``latent-fp32`` (the paper's
planner with the rollout and the model update in fp32, where the presets' ``precision = "auto"``
takes bf16 on a device with native bf16); ``latent-residual`` (the observation decoder predicting
o_t - o_{t-1}, ``model.obs_residual``) and ``latent-shaped-ar-residual`` (that with the shaped
planner and held exploration, wheeled only); ``latent-shaped-ar-residual-drawn`` (that with each
candidate's actions drawn from the action decoder, ``planner.action_sample``) and
``latent-shaped-ar-residual-drawn-held`` (that with the search noise held over the plan,
``planner.noise_correlation = 0.95``); ``latent-shaped-ar-drawn-held`` (that without the
observation deltas); ``latent-residual-drawn-held`` (the deltas and the drawn, held candidates on
the task's own reward, for HalfCheetah). These seventeen run only when named.

    python bench/mbrl.py                                # both tasks, 5 variants, seeds 0 1 2, 20k steps
    python bench/mbrl.py --tasks HalfCheetah-v5 --env-steps 30000 --seeds 0
    python bench/mbrl.py --quick                        # debug-mbrl sizes on Reacher-v5, seed 0
    python bench/mbrl.py --set mbrl.model_actions='"sampled"' ...   # a config value for every model-based run
    python bench/mbrl.py --table a.json b.json          # the README's table of saved lines, merged
    python bench/mbrl.py --replay-share RUN_DIR         # real steps per replay window, both weightings
    python bench/mbrl.py --last-steps RUN_DIR...        # reward per step of the MPC actors' last N steps
    python bench/mbrl.py --last-steps-table JSON...     # the README table of those result files
    python bench/mbrl.py --last-steps RUN_DIR... --curve 2000   # and each run's learning curve
    python bench/mbrl.py --curve-table JSON...          # the README table of those curves
    python bench/mbrl.py --motion RUN_DIR...            # wheeled: |action| and the car's speed per behaviour
    python bench/mbrl.py --motion-table JSON...         # the README table of those files
    python bench/mbrl.py --episode-returns RUN_DIR...   # each run's MPC episode returns in order
    python bench/mbrl.py --episode-returns-table JSON... # the README table of those files

Beside the model updates, the ratio as run (updates per chunk taken, ``updates_per_chunk``) and
what the learner still owed at the end (``updates_owed``): the learner holds the preset's
``mbrl.model_updates_per_chunk`` by making its exploration actors wait while it owes more than
``mbrl.max_updates_owed``, and its MPC actors past ``mbrl.mpc_hold_factor`` times that
(``learner/hold/<behaviour>``; ``updates_owed_max``, the most it owed once caught up, and
``hold_waited_s``, the seconds each behaviour's actors waited).
"""

from __future__ import annotations

import argparse
import json
import re
import shutil
import statistics
import subprocess
import sys
import time
from pathlib import Path

import msgpack
import numpy as np

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "bench"))

from _common import command, emit, machine, now_iso, portable  # noqa: E402
from zforce.common.recording import read_log  # noqa: E402

TASKS = {"HalfCheetah-v5": ("halfcheetah-mbrl", "halfcheetah-ppo"),
         "zforce/WheeledGoals-v0": ("wheeled-mbrl", "halfcheetah-ppo")}
VARIANTS = {
    "latent": [],
    "latent-cem": ["planner.method=\"cem\"", "planner.iterations=4"],
    "latent-fixed-prior": ["planner.prior=\"fixed\""],
    # plans from h re-run over the last mbrl.seq_len real steps only (planner.context)
    "latent-context": ["planner.context=50"],
    "action": ["planner.space=\"action\""],
    # ablations of two of the audit's mends (2026-12-23): the replay weighting before them
    # (uniform over windows), and the exploration reward's sign before them (+L)
    "latent-replay-windows": ["mbrl.replay_weighting=\"windows\""],
    "latent-reward-plus-elbo": ["mbrl.reward_scale=-1"],
    # plans of 5 steps, each executed whole: the horizon over which bench/plan_ranking.py found
    # the model still ranking candidates; the same model compute per env step (m T / k)
    "latent-h5": ["planner.horizon=5", "planner.execute=5"],
    # between the two: plans of 10 steps executed whole (the same compute per env step again)
    "latent-h10": ["planner.horizon=10", "planner.execute=10"],
    # the paper's horizon, replanned as often as latent-h5: which of the two buys what h5 earns
    # (4x the model compute per env step)
    "latent-k5": ["planner.execute=5"],
    # the KL weight at 1 from update 0 (the default warm-up, 0.2 + 0.0005 i, reaches 1 at
    # i = 1,600, about all a 20k-step run makes): does a tighter prior shrink the spread z puts
    # on one action sequence's predicted return (bench/plan_ranking.py), and rank better
    "latent-kl1": ["elbo.kl_start=1.0"],
    # the warm-up 4x as fast (0.2 + 0.002 i: 1 at update 400): is latent-kl1's collapse of the
    # posterior the weight at the start, before z is used, or the weight at 1 itself
    "latent-kl-fast": ["elbo.kl_step=0.002"],
    # the action-space baseline on the same faster warm-up: does the paper's ordering (latent
    # above action space) hold once the latent planner is above random
    "action-kl-fast": ["planner.space=\"action\"", "elbo.kl_step=0.002"],
    # the wheeled task only: the planner scores the sparse reward plus potential-based shaping
    # toward the current goal (planner/rewards.py: WheeledShapedReward), since every candidate
    # of the sparse reward alone scores 0 within a 20-step plan; still scored on the env's reward
    "latent-shaped": ["planner.reward=\"shaped\""],
    # the same with pi_omega's exploration noise AR(1), rho = 0.95 (mbrl.explore_noise_correlation):
    # the car needs a wheel command held for about 19 steps to reach speed, iid draws jitter it in
    # place, so the model never sees it drive and the prior's plans do not either
    "latent-shaped-ar": ["planner.reward=\"shaped\"", "mbrl.explore_noise_correlation=0.95"],
    # the paper's planner with every matmul in fp32 (planner.precision, mbrl.precision), where
    # "auto" takes bf16 on a device with native bf16: does bf16 planning and training change
    # what the loop earns (the same machine and seeds as a "latent" run there)
    "latent-fp32": ["planner.precision=\"float32\"", "mbrl.precision=\"float32\""],
    # the observation decoder predicting o_t - o_{t-1} (model.obs_residual, beyond the paper),
    # where the paper's decoder of o_t itself placed the car to within 3 cm; with the shaped
    # planner and held exploration on the wheeled task, and alone on either task
    "latent-shaped-ar-residual": ["planner.reward=\"shaped\"", "mbrl.explore_noise_correlation=0.95",
                                  "model.obs_residual=true"],
    "latent-residual": ["model.obs_residual=true"],
    # ... and the planner's candidates drawn as the action decoder draws (planner.action_sample:
    # its mean is nearly the same for every z there), then also held over the plan
    # (planner.noise_correlation = 0.95)
    "latent-shaped-ar-residual-drawn": ["planner.reward=\"shaped\"", "mbrl.explore_noise_correlation=0.95",
                                        "model.obs_residual=true", "planner.action_sample=true"],
    # HalfCheetah (or any task) with the deltas and the drawn, held candidates, on its task reward
    "latent-residual-drawn-held": ["model.obs_residual=true", "planner.action_sample=true",
                                   "planner.noise_correlation=0.95"],
    # the same without the observation deltas: what the candidates alone buy
    "latent-shaped-ar-drawn-held": ["planner.reward=\"shaped\"", "mbrl.explore_noise_correlation=0.95",
                                    "planner.action_sample=true", "planner.noise_correlation=0.95"],
    "latent-shaped-ar-residual-drawn-held": ["planner.reward=\"shaped\"", "mbrl.explore_noise_correlation=0.95",
                                             "model.obs_residual=true", "planner.action_sample=true",
                                             "planner.noise_correlation=0.95"],
    # leave-one-out of the five values above (the 2026-12-24 ablation): without the held
    # exploration noise, and without the shaped planner reward (the env's sparse reward alone)
    "latent-shaped-residual-drawn-held": ["planner.reward=\"shaped\"", "model.obs_residual=true",
                                          "planner.action_sample=true", "planner.noise_correlation=0.95"],
    "latent-ar-residual-drawn-held": ["mbrl.explore_noise_correlation=0.95", "model.obs_residual=true",
                                      "planner.action_sample=true", "planner.noise_correlation=0.95"],
    # the winning set's action-space counterpart (planner.action_sample is latent space's): the
    # paper's claim, latent above action space, on the task and options where a planner earns
    "action-shaped-ar-residual-held": ["planner.space=\"action\"", "planner.reward=\"shaped\"",
                                       "mbrl.explore_noise_correlation=0.95", "model.obs_residual=true",
                                       "planner.noise_correlation=0.95"],
    "ppo": None,
}
ABLATIONS = ("latent-replay-windows", "latent-reward-plus-elbo", "latent-h5", "latent-k5",
             "latent-h10", "latent-kl1", "latent-kl-fast", "action-kl-fast",
             "latent-shaped", "latent-shaped-ar", "latent-fp32", "latent-shaped-ar-residual",
             "latent-residual", "latent-shaped-ar-residual-drawn",
             "latent-shaped-ar-residual-drawn-held", "latent-shaped-ar-drawn-held",
             "latent-residual-drawn-held", "latent-shaped-residual-drawn-held",
             "latent-ar-residual-drawn-held", "action-shaped-ar-residual-held")   # run only when named
# The shaped planner reward is the wheeled task's (planner/rewards.py), so are the variants with it.
WHEELED_ONLY = tuple(v for v, sets in VARIANTS.items() if sets and 'planner.reward="shaped"' in sets)


def episodes(run_dir: Path) -> list[dict]:
    out = []
    for message in read_log(sorted(run_dir.glob("log-*.mcap")), topics=["zforce/*/episodes/*"]):
        body = msgpack.unpackb(message.payload, raw=False)
        out.append({"t": message.log_time_ns, "behaviour": body["behaviour"], "return": float(body["episode_return"]),
                    "length": int(body["length"])})
    return sorted(out, key=lambda e: e["t"])


def episode_returns(run_dirs: list[Path]) -> dict:
    """Each run's finished MPC episodes' returns, in the order they ended (from its log): on a
    sparse reward the per-step figures round to 0, and a learning curve is the episodes'."""
    return {portable(str(run_dir)): [e["return"] for e in episodes(run_dir) if e["behaviour"] == "mpc"]
            for run_dir in run_dirs}


def episode_returns_table(paths: list[str]) -> str:
    """The README table of saved ``--episode-returns`` files: per variant, the mean return of
    the first and the second half of each run's finished MPC episodes (mean ± std over runs),
    the per-seed returns in order beside it."""
    out = ["| variant | MPC episodes a run | first half of the episodes: return | second half of the episodes: "
           "return | returns per seed, in order |", "|---|---|---|---|---|"]
    for (_, variant), rows in runs_by_variant(paths).items():
        halves = [[float(np.mean(np.array_split(np.array(r), 2)[i])) for r in rows if len(r) >= 2] for i in (0, 1)]
        cells = [f"**{np.mean(h):.2f} ± {np.std(h):.2f}**" if h else "–" for h in halves]
        counts = sorted(len(r) for r in rows)
        per_seed = " / ".join("".join(str(int(round(x))) for x in r) for r in rows)
        out.append(f"| {variant} | {counts[0]}–{counts[-1]} | " + " | ".join(cells) + f" | {per_seed} |")
    return "\n".join(out)


def goals_reached(run_dir: Path) -> dict | None:
    """The wheeled task, from the marker position in the MPC chunks' recorded qpos (common/wheeled.py
    keeps the task state there): the highest goal index any MPC episode reached
    (``goal_index_reached``), and how many goals the MPC actors reached in all
    (``goals_reached_mpc``: the steps on which the index rose; a chunk's qpos holds its T + 1
    states, and a chunk never spans two episodes)."""
    from zforce.common.protocol import decode
    from zforce.common.wheeled import MARKER, make_goals

    config = json.loads((run_dir / "config.json").read_text())
    if not config["env"]["id"].startswith("zforce/WheeledGoals"):
        return None
    goals = make_goals(0, 10)  # the env's defaults (goal_seed 0, 10 goals)

    def index(markers: np.ndarray) -> np.ndarray:
        distance = ((markers[:, None, :] - goals[None]) ** 2).sum(-1)
        return np.where(distance.min(1) < 1e-6, distance.argmin(1), len(goals))

    best = reached = 0
    seen = False
    for message in read_log(sorted(run_dir.glob("log-*.mcap")), topics=["zforce/*/traj/*"]):
        chunk = decode(message.payload)
        if chunk.behaviour == "mpc" and chunk.qpos is not None:
            indices = index(np.asarray(chunk.qpos)[:, MARKER])
            best = max(best, int(indices.max()))
            reached += int((np.diff(indices) > 0).sum())
            seen = True
    if not seen:   # no MPC actor (a ppo run): nothing to count, not zero goals
        return {"goal_index_reached": None, "goals_reached_mpc": None}
    return {"goal_index_reached": best, "goals_reached_mpc": reached}


def motion_stats(pieces: list[tuple[np.ndarray, np.ndarray]], span: int = 19) -> dict:
    """The wheeled car's motion over ``pieces`` of (x, y) (T + 1, 2) with their actions (T, A):
    the mean |action| (wheel speeds, rad/s in [-20, 20]), the mean distance a step in mm, the net
    displacement over ``span`` steps per step in mm (their ratio says how straight the car
    drives: 1 straight, about 1/sqrt(span) for a random walk), and the correlation of each
    wheel's action with its next one (0 for iid actions; None where every wheel's command is
    constant); for two wheels also the share of steps whose commands differ by more than 20
    rad/s, half their range (``turn_share``: the car turning hard or spinning in place rather
    than driving)."""
    steps = [np.linalg.norm(np.diff(xy, axis=0), axis=1) for xy, _ in pieces]
    net = [np.linalg.norm(xy[span:] - xy[:-span], axis=1) / span for xy, _ in pieces if len(xy) > span]
    both = np.concatenate([np.stack([a[:-1], a[1:]], 0) for _, a in pieces], 1)   # (2, pairs, A)
    actions = np.concatenate([a for _, a in pieces])
    lag1 = [np.corrcoef(both[0, :, i], both[1, :, i])[0, 1] for i in range(both.shape[-1])
            if both[0, :, i].std() > 0 and both[1, :, i].std() > 0]   # undefined for a held command
    return {"mean_abs_action": float(np.concatenate([np.abs(a).mean(-1) for _, a in pieces]).mean()),
            "mm_per_step": float(1e3 * np.concatenate(steps).mean()),
            f"net_mm_per_step_over_{span}": float(1e3 * np.concatenate(net).mean()) if net else None,
            "action_lag1_correlation": float(np.mean(lag1)) if lag1 else None,
            **({"turn_share": float(np.mean(np.abs(actions[:, 0] - actions[:, 1]) > 20.0))}
               if actions.shape[-1] == 2 else {})}


def motion(run_dir: Path) -> dict:
    """:func:`motion_stats` per behaviour over the run's logged chunks (the wheeled task)."""
    from zforce.common.protocol import decode

    pieces: dict = {}
    for message in read_log(sorted(run_dir.glob("log-*.mcap")), topics=["zforce/*/traj/*"]):
        chunk = decode(message.payload)
        pieces.setdefault(chunk.behaviour, []).append((np.asarray(chunk.obs)[:, 0:2], np.asarray(chunk.actions)))
    return {b: motion_stats(p) for b, p in pieces.items()}


def random_motion(env_id: str = "zforce/WheeledGoals-v0", episodes: int = 2, seed: int = 0,
                  rho: float | None = None) -> dict:
    """:func:`motion_stats` of random actions on the wheeled task (the reference rows): uniform
    over the box (``rho`` None), or the initial exploration policy's draws, mid + half eps clipped
    to the box with eps N(0, 1) per wheel, iid (``rho`` 0) or AR(1) over time,
    eps_t = rho eps_{t-1} + sqrt(1 - rho^2) xi_t, as the explore behaviour draws them with
    ``mbrl.explore_noise_correlation`` = rho."""
    import gymnasium as gym

    import zforce.common.envs  # noqa: F401  (registers the wheeled task)

    env = gym.make(env_id)
    env.action_space.seed(seed)
    rng = np.random.default_rng(seed)
    low, high = env.action_space.low, env.action_space.high
    mid, half = (high + low) / 2, (high - low) / 2
    pieces = []
    for episode in range(episodes):
        obs, _ = env.reset(seed=seed + episode)
        xy, actions, done = [obs[0:2]], [], False
        eps = rng.standard_normal(low.shape)
        while not done:
            if rho is None:
                action = env.action_space.sample()
            else:
                action = np.clip(mid + half * eps, low, high).astype(low.dtype)
                eps = rho * eps + np.sqrt(1 - rho ** 2) * rng.standard_normal(low.shape)
            obs, _, terminated, truncated, _ = env.step(action)
            xy.append(obs[0:2])
            actions.append(action)
            done = terminated or truncated
        pieces.append((np.asarray(xy), np.asarray(actions)))
    return motion_stats(pieces)


def random_motions() -> dict:
    """The reference rows of ``--motion``: uniform-random actions, and the Gaussian draws of an
    untrained exploration policy, iid and AR(1) at rho 0.8, 0.9, 0.95."""
    rows = {"uniform-random": random_motion()}
    for rho in (0.0, 0.8, 0.9, 0.95):
        rows[f"gaussian-random-rho{rho:g}"] = random_motion(rho=rho)
    return rows


def run_one(env_id: str, variant: str, env_steps: int, seed: int, out_dir: Path, last: int,
            quick: bool, extra: tuple[str, ...] = ()) -> dict:
    mbrl_preset, ppo_preset = ("debug-mbrl", "debug") if quick else TASKS[env_id]
    name = f"{env_id.replace('/', '_')}-{variant}-s{seed}"
    run_dir = out_dir / name
    shutil.rmtree(run_dir, ignore_errors=True)
    sets = ["seed=" + str(seed), "launch.max_wall_s=0"]
    if variant == "ppo":
        preset = ppo_preset
        sets += [f'env.id="{env_id}"']
    else:
        preset = mbrl_preset
        sets += VARIANTS[variant] + list(extra)
    argv = [sys.executable, "-m", "zforce.deploy.cli", "launch", preset, "--run-dir", str(run_dir),
            "--env-steps", str(env_steps)] + [a for s in sets for a in ("--set", s)]
    print(f"[mbrl] {' '.join(argv[3:])}", file=sys.stderr, flush=True)
    start = time.monotonic()
    with open(out_dir / f"{name}.out", "w") as log:
        result = subprocess.run(argv, cwd=REPO, stdout=log, stderr=subprocess.STDOUT, timeout=6 * 3600)
    wall = time.monotonic() - start
    summary = json.loads((run_dir / "summary.json").read_text()) if (run_dir / "summary.json").exists() else {}
    if result.returncode != 0:
        raise SystemExit(f"{name} failed (exit {result.returncode}); see {out_dir / (name + '.out')}")
    played = [e for e in episodes(run_dir) if e["behaviour"] == ("ppo" if variant == "ppo" else "mpc")]
    planners = [s for s in summary.get("actors", {}).values() if isinstance(s.get("mpc/segment_real_return"), (int, float))]
    gaps = [s["mpc/segment_return_gap"] for s in planners]
    config = json.loads((run_dir / "config.json").read_text())
    if variant == "ppo":
        per_step = float(np.mean([e["return"] / max(e["length"], 1) for e in played[-last:]])) if played else None
    else:
        per_step = float(np.mean([s["mpc/segment_real_return"] for s in planners])) / config["planner"]["execute"] if planners else None
    steps = summary.get("learner", {})
    row = {"seed": seed, "reward_per_step": per_step,
           "return_last": float(np.mean([e["return"] for e in played[-last:]])) if played else None,
           "episodes_finished": len(played), "gap": float(np.mean(gaps)) if gaps else None,
           **(goals_reached(run_dir) or {"goal_index_reached": None}),
           "wall_s": round(wall, 1), "env_steps_mpc": steps.get("mbrl/steps/mpc"),
           "env_steps_explore": steps.get("mbrl/steps/explore"), "model_updates": steps.get("learner/updates"),
           "updates_per_chunk": steps.get("mbrl/updates_per_chunk"), "updates_owed": steps.get("mbrl/updates_owed"),
           # the most owed since the learner first caught up, and how long the MPC and the
           # exploration actors waited for it (learner/hold/<behaviour>; absent in runs before 2026-12-23)
           "updates_owed_max": steps.get("mbrl/updates_owed_max"),
           "hold_waited_s": {b: round(sum(s.get(f"{b}/hold_waited_s") or 0 for s in summary.get("actors", {}).values()), 1)
                             for b in ("mpc", "explore")},
           # steps whose recorded action lay outside the env's box, which the env clipped (learner
           # stats since 2026-12-24; mbrl.model_actions says whether the model saw them clipped)
           "outside_box_steps": {b: steps.get(f"mbrl/outside_box_steps/{b}") for b in ("mpc", "explore")},
           "lost": summary.get("lost"), "run_dir": portable(str(run_dir))}
    print(f"[mbrl] {name}: reward/step {row['reward_per_step']}, return {row['return_last']} over "
          f"{len(played)} episodes, gap {row['gap']}, "
          f"{wall:.0f} s", file=sys.stderr, flush=True)
    return row


def random_reward_per_step(env_id: str, episodes: int = 5, seed: int = 0) -> float:
    """The uniform-random policy's reward per step on ``env_id`` (the baseline row)."""
    import gymnasium as gym

    import zforce.common.envs  # noqa: F401  (registers the wheeled task)

    env = gym.make(env_id)
    env.action_space.seed(seed)
    total, steps = 0.0, 0
    for episode in range(episodes):
        env.reset(seed=seed + episode)
        done = False
        while not done:
            _, reward, terminated, truncated, _ = env.step(env.action_space.sample())
            total, steps, done = total + reward, steps + 1, terminated or truncated
    env.close()
    return total / steps


def table(paths: list[str]) -> str:
    """The README's table from saved result lines, one or several (their tasks and variants in
    order; the random baseline is measured here if no line has it: seeded, 5 episodes)."""
    lines = [json.loads(Path(path).read_text()) for path in paths]
    merged: dict = {}
    for line in lines:
        for env_id, variants in line["results"].items():
            merged.setdefault(env_id, {}).update(variants)
    baselines = {k: v for line in lines for k, v in line.get("baseline_random_reward_per_step", {}).items()}
    # Runs since the learner holds its actors (2026-12-23) say how far: one more column.
    held = any("updates_owed_max" in r for variants in merged.values() for v in variants.values() for r in v["runs"])
    # The wheeled runs since 2026-12-24 count the goals their MPC actors reached: one more column.
    goals = any("goals_reached_mpc" in r for variants in merged.values() for v in variants.values() for r in v["runs"])
    out = ["| task | variant | real reward per step (mean ± std over seeds) | per seed | |predicted - real| per 19-step segment | MPC / explore env steps | model updates (a chunk) | wall per run |"
           + (" most owed; MPC waited |" if held else "") + (" goals the MPC actor reached (per seed; highest index) |" if goals else ""),
           "|---|---|---|---|---|---|---|---|" + ("---|" if held else "") + ("---|" if goals else "")]
    for env_id, variants in merged.items():
        for variant, result in variants.items():
            runs = result["runs"]
            per_seed = " / ".join("–" if r["reward_per_step"] is None else f"{r['reward_per_step']:.3f}" for r in runs)
            mean = result["reward_per_step_mean"]
            gap = result["gap_mean"]
            steps = "–" if variant == "ppo" else " / ".join(
                f"{statistics.mean(r[k] or 0 for r in runs):,.0f}" for k in ("env_steps_mpc", "env_steps_explore"))
            updates = "–" if variant == "ppo" else f"{statistics.mean(r['model_updates'] or 0 for r in runs):.0f}"
            ratios = [r.get("updates_per_chunk") for r in runs]
            if variant != "ppo" and all(isinstance(x, (int, float)) for x in ratios):
                updates += f" ({statistics.mean(ratios):.2f})"
            walls = [r["wall_s"] for r in runs]
            score = "–" if mean is None else f"**{mean:.3f} ± {result['reward_per_step_std']:.3f}**"
            gap_text = "–" if gap is None else f"{gap:.2f}"
            hold = ""
            if held:
                most = [r.get("updates_owed_max") for r in runs]
                waited = [(r.get("hold_waited_s") or {}).get("mpc") for r in runs]
                hold = (" – |" if variant == "ppo" or None in most or None in waited else
                        f" {max(most)}; {min(waited):.0f}–{max(waited):.0f} s |")
            reached = ""
            if goals:
                counts = [r.get("goals_reached_mpc") for r in runs]
                reached = (" – |" if variant == "ppo" or None in counts else
                           " " + " / ".join(str(c) for c in counts) + f"; {max(r['goal_index_reached'] for r in runs)} |")
            out.append(f"| {env_id} | {variant} | {score} | {per_seed} | {gap_text} | {steps} | {updates} | "
                       f"{min(walls):.0f}–{max(walls):.0f} s |" + hold + reached)
        baseline = baselines.get(env_id)
        baseline = random_reward_per_step(env_id) if baseline is None else baseline
        out.append(f"| {env_id} | uniform-random policy | {baseline:.3f} | | | | | |" + (" |" if held else "")
                   + (" |" if goals else ""))
    return "\n".join(out)


def replay_share(run_dir: Path, seq_len: int = 50, windows: int = 4000) -> dict:
    """A run's logged chunks into one ReplayBuffer, then ``windows`` replayed windows of
    ``seq_len`` under each ``mbrl.replay_weighting``: the real (unpadded) steps a window holds."""
    from zforce.common.protocol import decode
    from zforce.common.topics import Topics
    from zforce.learner.replay import ReplayBuffer

    name = json.loads((run_dir / "config.json").read_text())["name"]
    buffer = ReplayBuffer(10**9)
    for message in read_log(sorted(run_dir.glob("log-*.mcap")), topics=[Topics(name).traj()]):
        buffer.add(decode(message.payload), trained=True)
    out = {"run": str(run_dir), "buffer_steps": buffer.steps, "seq_len": seq_len, "windows": windows}
    for weighting in ("steps", "windows"):
        window = buffer.sample(windows, seq_len, np.random.default_rng(0), weighting=weighting)
        out[f"real_steps_per_window_{weighting}"] = float(window.mask.sum(1).mean())
    return out


def last_steps_score(run_dirs: list[Path], windows: list[int], curve: int = 0) -> dict:
    """Per run, the real reward per env step of the MPC actors' last N steps, for each N of
    ``windows``, from the chunks in the run's log (in the order the recorder logged them): one
    window for runs whose scores (``mpc/segment_real_return``, the last 100 segments) cover
    different numbers of steps, as plans of other lengths k do. Also the run's finished MPC
    episodes' return per step. With ``curve`` > 0, the run's learning curve as well: the reward
    per step of each consecutive ``curve`` MPC steps from the first, with the model version the
    window's last chunk was planned with (a chunk's ``policy_version`` is the oldest model
    version it was planned with; the learner broadcasts a version every ``mbrl.publish_every``
    updates)."""
    from zforce.common.protocol import decode
    from zforce.planner.rewards import HalfCheetahReward

    out = {}
    for run_dir in run_dirs:
        chunks = []
        for message in read_log(sorted(run_dir.glob("log-*.mcap")), topics=["zforce/*/traj/*"]):
            chunk = decode(message.payload)
            if chunk.behaviour == "mpc":
                chunks.append((message.log_time_ns, chunk.rewards, chunk.actions, chunk.env_id, chunk.policy_version))
        chunks.sort(key=lambda c: c[0])
        rewards = np.concatenate([c[1] for c in chunks]) if chunks else np.zeros(0)
        split, cost = {}, None
        if chunks and all(c[3].startswith("HalfCheetah") for c in chunks):
            # HalfCheetah's reward is forward velocity - 0.1 |a|^2 with a as the env clips it: so
            # the control cost is read off the recorded actions, and forward = reward + cost
            # (a planner that stands still earns about 0, above a random policy's -0.235).
            actions = np.clip(np.concatenate([c[2] for c in chunks]), -1.0, 1.0)
            cost = HalfCheetahReward.CTRL_COST * (actions.astype(np.float64) ** 2).sum(-1)
            for n in windows:
                if len(rewards) >= n:
                    split[f"last_{n}_ctrl_cost"] = float(cost[-n:].mean())
                    split[f"last_{n}_forward"] = float((rewards[-n:] + cost[-n:]).mean())
        if curve > 0 and chunks:
            versions = np.concatenate([np.full(len(c[1]), c[4]) for c in chunks])
            points = []
            for start in range(0, len(rewards) - curve + 1, curve):
                point = {"steps": start + curve, "model_version": int(versions[start + curve - 1]),
                         "reward_per_step": float(rewards[start:start + curve].mean())}
                if cost is not None:
                    point["forward"] = float((rewards[start:start + curve] + cost[start:start + curve]).mean())
                points.append(point)
            split["curve"] = points
            split["curve_window"] = curve
        played = [e for e in episodes(run_dir) if e["behaviour"] == "mpc"]
        out[str(run_dir)] = {
            "mpc_steps": len(rewards),
            **{f"last_{n}": float(rewards[-n:].mean()) if len(rewards) >= n else None for n in windows},
            **split,
            "episodes_reward_per_step": float(sum(e["return"] for e in played) / sum(e["length"] for e in played))
            if played else None}
    return out


def runs_by_variant(paths: list[str]) -> dict:
    """Saved ``--last-steps`` (or ``--episode-returns``) result files (one or several, merged in
    order) as {(task, variant): [row per run]}, read off each run directory's name."""
    runs: dict = {}
    for path in paths:
        runs.update(json.loads(Path(path).read_text()))
    variants: dict = {}
    for run_dir, row in runs.items():
        # run_one's name: f"{task}-{variant}-s{seed}", the task ending in its version (-v5)
        task, variant = re.fullmatch(r"(.+?-v\d+)-(.+)-s\d+", Path(run_dir).name).groups()
        task = {env_id.replace("/", "_"): env_id for env_id in TASKS}.get(task, task)   # the name's "_" for "/"
        variants.setdefault((task, variant), []).append(row)
    return variants


def curve_table(paths: list[str]) -> str:
    """The README table of the learning curves in saved ``--last-steps --curve N`` files: a row
    per window of N MPC steps, for each variant the reward per step's mean ± std over the seeds
    whose run reached that window (how many, if not all) and the range of model versions the
    windows ended on; the random policy's reward per step below."""
    variants = {key: rows for key, rows in runs_by_variant(paths).items() if all("curve" in r for r in rows)}
    if not variants:
        raise SystemExit("no run in these files has a curve (made by --last-steps RUN_DIR... --curve N)")
    windows = {r["curve_window"] for rows in variants.values() for r in rows}
    if len(windows) != 1:
        raise SystemExit(f"the curves were made with different windows {sorted(windows)}: one --curve N for all")
    window = windows.pop()
    longest = max(len(r["curve"]) for rows in variants.values() for r in rows)
    out = ["| MPC steps | " + " | ".join(f"{variant}: reward per step (model versions)" for _, variant in variants) + " |",
           "|---|" + "---|" * len(variants)]
    for i in range(longest):
        cells = []
        for rows in variants.values():
            points = [r["curve"][i] for r in rows if len(r["curve"]) > i]
            if not points:
                cells.append("–")
                continue
            values = [p["reward_per_step"] for p in points]
            spread = f" ± {statistics.stdev(values):.3f}" if len(values) > 1 else ""
            seeds = "" if len(points) == len(rows) else f", {len(points)} of {len(rows)} runs"
            versions = [p["model_version"] for p in points]
            cells.append(f"{statistics.mean(values):+.3f}{spread} (v{min(versions)}–{max(versions)}{seeds})")
        out.append(f"| {i * window:,}–{(i + 1) * window:,} | " + " | ".join(cells) + " |")
    for task in dict.fromkeys(task for task, _ in variants):
        out.append(f"| uniform-random policy ({task}) | {random_reward_per_step(task):+.3f} |" + " |" * (len(variants) - 1))
    return "\n".join(out)


def last_steps_table(paths: list[str]) -> str:
    """The README's table of ``--last-steps`` result files (one or several): a row per variant
    (read off each run directory's name, ``<task>-<variant>-s<seed>``, in the files' order), each
    window's mean ± std over the seeds that cover it and the per-seed figures ("–" where no
    run has that many MPC steps or finished an episode), and the random policy's per step."""
    variants = runs_by_variant(paths)

    def cell(rows: list[dict], key: str) -> str:
        values = [r[key] for r in rows if r[key] is not None]
        if not values:
            return "–"
        spread = f" ± {statistics.stdev(values):.3f}" if len(values) > 1 else ""
        return f"**{statistics.mean(values):+.3f}{spread}** (" + " / ".join(f"{v:+.3f}" for v in values) + ")"

    keys = [("last_500", "last 500 MPC steps"), ("last_1900", "last 1,900"), ("last_3800", "last 3,800"),
            ("episodes_reward_per_step", "finished episodes")]

    def split(rows: list[dict]) -> str:
        """The last 500 steps' reward as forward reward / control cost (HalfCheetah), per seed."""
        pairs = [(r["last_500_forward"], r["last_500_ctrl_cost"]) for r in rows if r.get("last_500_forward") is not None]
        return " / ".join(f"{f:+.3f}, {c:.3f}" for f, c in pairs) if pairs else "–"

    out = ["| variant | MPC steps a run | " + " | ".join(name for _, name in keys)
           + " | last 500: forward reward, control cost (per seed) |",
           "|---|---|" + "---|" * (len(keys) + 1)]
    for (_, variant), rows in variants.items():
        steps = [r["mpc_steps"] for r in rows]
        out.append(f"| {variant} | {min(steps):,}–{max(steps):,} | " + " | ".join(cell(rows, k) for k, _ in keys)
                   + f" | {split(rows)} |")
    for task in dict.fromkeys(task for task, _ in variants):
        out.append(f"| uniform-random policy ({task}) | |" + " |" * (len(keys) - 1) + f" {random_reward_per_step(task):+.3f} | |")
    return "\n".join(out)


def motion_table(paths: list[str]) -> str:
    """The README table of saved ``--motion`` files: a row per variant (its runs' seeds merged:
    the range over seeds of each figure; per output folder where the runs lie in several) with each behaviour's mean |action|, mm a step, net mm a
    step over 19, lag-1 correlation and turn share, then the random reference rows."""
    merged: dict = {}
    for path in paths:
        record = json.loads(Path(path).read_text().strip().splitlines()[-1])
        for key, behaviours in record.items():
            if not isinstance(behaviours, dict) or not behaviours:
                continue
            name = Path(key).name
            variant = re.sub(r"-s\d+$", "", name.split("-v0-", 1)[-1]) if "/" in key else key
            merged.setdefault((Path(key).parent.name if "/" in key else "", variant), []).append(
                behaviours if "/" in key else {"random": behaviours})
    folders = {folder for folder, _ in merged if folder}
    fields = ("mean_abs_action", "mm_per_step", "net_mm_per_step_over_19", "action_lag1_correlation", "turn_share")
    formats = ("{:.1f}", "{:.1f}", "{:.1f}", "{:.2f}", "{:.2f}")

    def cell(rows: list[dict], field: str, form: str) -> str:
        values = [r[field] for r in rows if r.get(field) is not None]
        if not values:
            return "–"
        low, high = form.format(min(values)), form.format(max(values))
        return low if low == high else f"{low} to {high}" if min(values) < 0 else f"{low}–{high}"

    names = ("mean abs action", "mm a step", "net mm a step over 19", "lag-1 correlation", "turn share")
    out = ["| variant (seeds) | " + " | ".join(f"{b}: {n}" for b in ("exploration", "MPC") for n in names) + " |",
           "|---|" + "---|" * 2 * len(names)]
    for (folder, variant), runs in merged.items():
        cells = []
        for behaviour in (("explore", "random"), ("mpc",)):
            rows = [r[b] for r in runs for b in behaviour if b in r]
            cells += [cell(rows, f, form) if rows else "" for f, form in zip(fields, formats)]
        label = variant if len(runs) == 1 and "random" in runs[0] else (
            f"{variant} ({len(runs)}" + (f", {folder})" if len(folders) > 1 else ")"))
        out.append(f"| {label} | " + " | ".join(cells) + " |")
    return "\n".join(out)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true", help="debug-mbrl sizes on Reacher-v5, 6k steps, seed 0")
    parser.add_argument("--tasks", nargs="+", default=list(TASKS), choices=list(TASKS))
    parser.add_argument("--variants", nargs="+", default=[v for v in VARIANTS if v not in ABLATIONS],
                        choices=list(VARIANTS))
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--env-steps", type=int, default=20_000)
    parser.add_argument("--last", type=int, default=5, help="score the last N episodes of each run")
    parser.add_argument("--set", dest="sets", action="append", default=[], metavar="KEY=VALUE",
                        help="a config value for every model-based run, after its variant's (e.g. "
                             "mbrl.model_actions='\"sampled\"', the behaviour of the runs before 2026-12-24)")
    parser.add_argument("--out", default=str(REPO / "bench" / "out" / "mbrl"))
    parser.add_argument("--json", default="", help="also write the result line here")
    parser.add_argument("--table", nargs="+", default=[], help="print the README table of saved result lines "
                                                             "(one or several files) and exit")
    parser.add_argument("--replay-share", type=Path, metavar="RUN_DIR",
                        help="print the real steps per replay window of a run's logged chunks under both "
                             "replay weightings, and exit")
    parser.add_argument("--last-steps", type=Path, nargs="+", metavar="RUN_DIR",
                        help="print each run's real reward per step over its MPC actors' last 500, 1,900 "
                             "and 3,800 env steps (from its log), and exit")
    parser.add_argument("--motion", type=Path, nargs="+", metavar="RUN_DIR",
                        help="the wheeled task: print each run's mean |action| and the car's mean distance a "
                             "step per behaviour (from its log), and exit")
    parser.add_argument("--motion-table", nargs="+", default=[], metavar="JSON",
                        help="print the README table of saved --motion files and exit")
    parser.add_argument("--episode-returns", type=Path, nargs="+", metavar="RUN_DIR",
                        help="print each run's finished MPC episodes' returns in order (from its log), and exit")
    parser.add_argument("--episode-returns-table", nargs="+", default=[], metavar="JSON",
                        help="print the README table of saved --episode-returns files and exit")
    parser.add_argument("--curve", type=int, default=0, metavar="N",
                        help="with --last-steps: each run's learning curve too, the reward per step of "
                             "each consecutive N MPC steps")
    parser.add_argument("--last-steps-table", nargs="+", default=[], metavar="JSON",
                        help="print the README table of saved --last-steps result files and exit")
    parser.add_argument("--curve-table", nargs="+", default=[], metavar="JSON",
                        help="print the README table of the learning curves in saved --last-steps --curve "
                             "files and exit")
    args = parser.parse_args()
    if args.curve < 0:
        parser.error(f"--curve: a window of N >= 1 MPC steps (0: none), got {args.curve}")
    # The reading modes, each exclusive: a README table of saved files printed, or a record of
    # finished runs emitted as the last stdout line.
    printed = {"last_steps_table": last_steps_table, "curve_table": curve_table, "motion_table": motion_table,
               "episode_returns_table": episode_returns_table, "table": table}
    emitted = {"episode_returns": episode_returns,
               "last_steps": lambda runs: last_steps_score(runs, [500, 1900, 3800], curve=args.curve),
               "motion": lambda runs: {**{str(run_dir): motion(run_dir) for run_dir in runs}, **random_motions()},
               "replay_share": replay_share}
    for name, reader in printed.items():
        if getattr(args, name):
            print(reader(getattr(args, name)))
            return
    for name, reader in emitted.items():
        if getattr(args, name):
            emit(reader(getattr(args, name)))
            return
    out_dir = Path(args.out)
    out_dir.mkdir(parents=True, exist_ok=True)
    tasks = ["Reacher-v5"] if args.quick else args.tasks
    seeds = [0] if args.quick else args.seeds
    budget = 6000 if args.quick else args.env_steps
    results: dict = {}
    wrong = [v for v in args.variants if v in WHEELED_ONLY and any(not t.startswith("zforce/Wheeled") for t in tasks)]
    if wrong:
        parser.error(f"--variants {' '.join(wrong)}: the wheeled task only (--tasks zforce/WheeledGoals-v0)")
    for env_id in tasks:
        for variant in args.variants:
            runs = [run_one(env_id, variant, budget, seed, out_dir, args.last, args.quick, tuple(args.sets))
                    for seed in seeds]
            finals = [r["reward_per_step"] for r in runs if r["reward_per_step"] is not None]
            gaps = [r["gap"] for r in runs if r["gap"] is not None]
            results.setdefault(env_id, {})[variant] = {
                "runs": runs,
                "reward_per_step_mean": statistics.mean(finals) if finals else None,
                "reward_per_step_std": statistics.stdev(finals) if len(finals) > 1 else 0.0,
                "gap_mean": statistics.mean(gaps) if gaps else None,
                "wall_s_mean": statistics.mean(r["wall_s"] for r in runs),
            }
    line = {"bench": "mbrl", "quick": args.quick, "env_steps": budget, "seeds": seeds, "last": args.last,
            "sets": args.sets, "results": results,
            "baseline_random_reward_per_step": {env_id: random_reward_per_step(env_id) for env_id in tasks}, "command": command(), "machine": machine(), "date": now_iso()}
    if args.json:
        Path(args.json).write_text(json.dumps(line, indent=1))
    emit(line)


if __name__ == "__main__":
    main()
