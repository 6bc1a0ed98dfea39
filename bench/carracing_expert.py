"""The pursuit expert's score on zforce/CarRacing-v0 (actors/behaviours/pursuit.py), beside a
uniform random policy, over ``--episodes`` tracks (seeds 0..N-1), in one process.

Two scores per episode, both CarRacing's own reward (+1000/N per new tile, -0.1 per step):
- ``return``: over the whole 1000-step episode zforce records (the lap does not end it), at
  most about 900 for a car that visits every tile;
- ``lap_score``: what CarRacing-v3 itself would count, its episode ending with the lap (equal
  to ``return`` when the lap is not finished within the 1000 steps).

    python bench/carracing_expert.py --episodes 10 --out bench/results/carracing_expert.json
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "bench"))

from _common import command, emit, machine, now_iso, progress  # noqa: E402
from zforce.actors.behaviours.pursuit import pursuit_actions  # noqa: E402
from zforce.common.carracing import ENV_ID  # noqa: E402
from zforce.common.config import EnvConfig  # noqa: E402
from zforce.common.envs import make_env  # noqa: E402


def play(policy: str, seed: int) -> dict:
    env = make_env(EnvConfig(id=ENV_ID))
    state, _ = env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    total, steps = 0.0, 0
    while True:
        action = pursuit_actions(state[None])[0] if policy == "pursuit" else \
            rng.uniform(env.action_space.low, env.action_space.high).astype(np.float32)
        state, reward, terminated, truncated, info = env.step(action)
        total += reward
        steps += 1
        if terminated or truncated:
            break
    env.close()
    return {"seed": seed, "return": round(total, 2), "lap_score": round(info.get("lap_return", total), 2),
            "tiles": info["tiles"], "track_tiles": info["track_tiles"], "steps": steps}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--episodes", type=int, default=10)
    parser.add_argument("--random-episodes", type=int, default=3)
    parser.add_argument("--out", type=Path)
    args = parser.parse_args(argv)
    started = time.monotonic()
    runs = {}
    for policy, count in (("pursuit", args.episodes), ("random", args.random_episodes)):
        runs[policy] = []
        for seed in range(count):
            runs[policy].append(play(policy, seed))
            progress(f"{policy} seed {seed}: {runs[policy][-1]}")
    summary = {policy: {"mean_return": float(np.mean([r["return"] for r in episodes])),
                        "std_return": float(np.std([r["return"] for r in episodes])),
                        "mean_lap_score": float(np.mean([r["lap_score"] for r in episodes])),
                        "laps_finished": sum(r["tiles"] == r["track_tiles"] for r in episodes),
                        "episodes": len(episodes)} for policy, episodes in runs.items()}
    emit({"bench": "carracing_expert", "date": now_iso(), "command": command(), "machine": machine(), "env": ENV_ID,
          "summary": summary, "episodes": runs, "world_models_expert": "about 900 (the paper's data)",
          "wall_s": round(time.monotonic() - started, 1)}, args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
