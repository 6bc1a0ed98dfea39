"""PPO learning: mean return of the last 100 episodes at a fixed env-step budget, 3 seeds.

Each run is a real ``zforce launch`` (learner, recorder, 2 actor processes over Zenoh); the
returns are read back from the run's MCAP log (``episodes/*`` channels), so what is reported is
what went over the bus. Baseline, in the same script: the uniform-random policy's mean return
over 100 episodes of the same environment.

    python bench/ppo_learning.py            # Reacher-v5 500k and HalfCheetah-v5 1M, seeds 0 1 2
    python bench/ppo_learning.py --quick    # Reacher-v5 20k, seed 0 (under a minute)
"""

from __future__ import annotations

import argparse
import json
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

TASKS = {"Reacher-v5": ("reacher-ppo", 500_000), "HalfCheetah-v5": ("halfcheetah-ppo", 1_000_000)}


def random_return(env_id: str, episodes: int = 100, seed: int = 0) -> float:
    import gymnasium as gym

    env = gym.make(env_id)
    env.action_space.seed(seed)
    returns = []
    for episode in range(episodes):
        env.reset(seed=seed + episode)
        total, done = 0.0, False
        while not done:
            _, reward, terminated, truncated, _ = env.step(env.action_space.sample())
            total += reward
            done = terminated or truncated
        returns.append(total)
    env.close()
    return float(np.mean(returns))


def episode_returns(run_dir: Path) -> list[tuple[int, float]]:
    """(log time ns, return) of every episode summary in the run's log, in log order."""
    out = []
    for message in read_log(run_dir, topics=["zforce/*/episodes/*"]):
        body = msgpack.unpackb(message.payload, raw=False)
        out.append((message.log_time_ns, float(body["episode_return"])))
    out.sort()
    return out


def run_one(preset: str, env_steps: int, seed: int, out_dir: Path, extra: list[str]) -> dict:
    run_dir = out_dir / f"{preset}-s{seed}"
    shutil.rmtree(run_dir, ignore_errors=True)  # a fresh run (zforce launch refuses a used folder)
    argv = [sys.executable, "-m", "zforce.deploy.cli", "launch", preset, "--run-dir", str(run_dir),
            "--env-steps", str(env_steps), "--set", f"seed={seed}", *extra]
    print(f"[ppo_learning] {' '.join(argv[2:])}", file=sys.stderr, flush=True)
    start = time.monotonic()
    with open(out_dir / f"{preset}-s{seed}.out", "w") as log:
        result = subprocess.run(argv, cwd=REPO, stdout=log, stderr=subprocess.STDOUT, timeout=4 * 3600)
    wall = time.monotonic() - start
    if result.returncode != 0:
        raise SystemExit(f"{preset} seed {seed} failed ({result.returncode}); see {out_dir}")
    returns = [r for _, r in episode_returns(run_dir)]
    ledger = json.loads((run_dir / "learner-ledger.json").read_text())
    last100 = float(np.mean(returns[-100:]))
    print(f"[ppo_learning] {preset} seed {seed}: last-100 mean return {last100:.2f} "
          f"({len(returns)} episodes, {wall:.0f} s)", file=sys.stderr, flush=True)
    return {"seed": seed, "return_last100": last100, "episodes": len(returns), "wall_s": round(wall, 1),
            "env_steps_consumed": ledger["counts"].get("consumed_steps", 0), "updates": ledger["updates"],
            "dropped": {k: v for k, v in ledger["counts"].items() if k.startswith("dropped_")},
            "run_dir": portable(str(run_dir))}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--tasks", nargs="+", default=list(TASKS), choices=list(TASKS))
    parser.add_argument("--out", default=str(REPO / "bench" / "out" / "ppo_learning"))
    args = parser.parse_args()
    out_dir = Path(args.out)
    out_dir.mkdir(parents=True, exist_ok=True)
    tasks = {"Reacher-v5": ("reacher-ppo", 20_000)} if args.quick else {t: TASKS[t] for t in args.tasks}
    seeds = [0] if args.quick else args.seeds
    results = {}
    for env_id, (preset, budget) in tasks.items():
        runs = [run_one(preset, budget, seed, out_dir, []) for seed in seeds]
        finals = [r["return_last100"] for r in runs]
        baseline = random_return(env_id)
        results[env_id] = {
            "preset": preset, "env_steps": budget, "runs": runs,
            "return_mean": statistics.mean(finals),
            "return_std": statistics.stdev(finals) if len(finals) > 1 else 0.0,
            "baseline_random_return": baseline,
            "wall_s_mean": statistics.mean(r["wall_s"] for r in runs),
        }
    emit({
        "bench": "ppo_learning", "quick": args.quick, "seeds": seeds, "results": results,
        "baseline": "uniform-random policy, mean return over 100 episodes, same env",
        "command": command(), "machine": machine(), "date": now_iso(),
    })


if __name__ == "__main__":
    main()
