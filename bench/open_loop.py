"""How far off is a trained run's model when it predicts ahead on the wheeled task? A diagnostic.

From each mbrl run's final model (``RUN_DIR/checkpoints``) it plays ``--episodes`` episodes of
``zforce/WheeledGoals-v0`` under held random wheel commands (AR(1) Gaussian noise, rho 0.95,
the std at 0.6 of the box's half-width: the car drives, as under the runs' held exploration),
h driven by the real observations with z from the prior (as an MPC actor's h is driven by the
real observations and its plan's prior draws). Every ``--every`` steps it stops and predicts
the next 19 observations open loop from h, given the actions that were really taken (the
model's own question when it scores a candidate: where does this action sequence take the
car), once with z drawn from the prior and once with z at the prior's mean, and reports the
mean distance between the predicted and the real (x, y) j steps ahead. Beside them, two
predictors that know nothing: the car stays where it is (``still``), and it keeps its last
velocity (``constant velocity``). A model whose plans can rank candidates must at least beat
those.

    python bench/open_loop.py RUN_DIR... --json out.json
    python bench/open_loop.py --table out.json          # the README's table

Progress on stderr; the last stdout line is the JSON record.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import emit, machine, now_iso, portable, progress  # noqa: E402

HORIZONS = (1, 2, 5, 10, 19)
RHO = 0.95
SCALE = 0.6        # the noise's std as a share of the box's half-width
XY, VXY = slice(0, 2), slice(5, 7)   # the wheeled observation: x, y, z, sin, cos, then vx, vy, ...


def probe(run_dir: Path, episodes: int, every: int, seed: int) -> dict:
    import gymnasium as gym
    import torch

    import zforce.common.envs  # noqa: F401 (registers the wheeled task)
    from zforce.deploy.rollout import load_model

    model, _ = load_model(str(run_dir / "checkpoints"))
    env = gym.make("zforce/WheeledGoals-v0")
    dt = float(env.unwrapped.dt)
    low, high = env.action_space.low, env.action_space.high
    mid, half = (high + low) / 2, (high - low) / 2
    rng = np.random.default_rng(seed)
    generator = torch.Generator().manual_seed(seed)
    k = max(HORIZONS)
    errors = {name: np.zeros(k) for name in ("model", "model_prior_mean", "still", "constant_velocity")}
    probes = 0
    with torch.no_grad():
        for episode in range(episodes):
            obs, _ = env.reset(seed=seed + episode)
            noise = rng.standard_normal(len(low))
            observations, actions = [obs], []
            for _ in range(env.spec.max_episode_steps or 950):
                noise = RHO * noise + np.sqrt(1 - RHO ** 2) * rng.standard_normal(len(low))
                action = np.clip(mid + SCALE * half * noise, low, high)
                obs, _, terminated, truncated, _ = env.step(action)
                observations.append(obs)
                actions.append(action)
                if terminated or truncated:
                    break
            o = torch.tensor(np.array(observations), dtype=torch.float32)
            a = torch.tensor(np.array(actions), dtype=torch.float32)
            real_xy = o[:, XY].numpy()
            recurrent = model.start(o[:1])
            for t in range(1, len(a) - k + 1):
                # h_{t-1} has seen o_0..o_{t-1}; predict o_t..o_{t+k-1} from the actions a_{t-1}...
                if t % every == 0:
                    for name in ("model", "model_prior_mean"):
                        state, last = recurrent, o[t - 1:t]
                        for j in range(k):
                            z = model.model.prior(state[0])[0] if name == "model_prior_mean" else None
                            step = model.imagine(state, z=z, action=a[t - 1 + j][None], generator=generator,
                                                 last_obs=last)
                            errors[name][j] += np.linalg.norm(step.obs[0, XY].numpy() - real_xy[t + j])
                            state, last = step.recurrent, step.obs
                    j = np.arange(1, k + 1)
                    errors["still"] += np.linalg.norm(real_xy[t - 1] - real_xy[t: t + k], axis=1)
                    moving = real_xy[t - 1] + j[:, None] * dt * o[t - 1, VXY].numpy()
                    errors["constant_velocity"] += np.linalg.norm(moving - real_xy[t: t + k], axis=1)
                    probes += 1
                z = model.model.prior_sample(recurrent[0], generator)
                recurrent = model.observe(recurrent, o[t:t + 1], z)
            progress(f"{run_dir.name}: episode {episode}, {probes} probes")
    config = model.config
    return {"obs_residual": bool(getattr(config, "obs_residual", False)), "probes": probes,
            "xy_error_mm": {name: {str(h): round(1e3 * float(v[h - 1] / probes), 1) for h in HORIZONS}
                            for name, v in errors.items()}}


def table(paths: list[Path]) -> str:
    head = ("| run (final model) | decoder | " + " | ".join(f"model, {h} ahead" for h in HORIZONS)
            + " | still, 1 / 19 ahead | constant velocity, 1 / 19 ahead |")
    lines = [head, "|" + "---|" * (4 + len(HORIZONS))]
    for path in paths:
        record = json.loads(Path(path).read_text().strip().splitlines()[-1])
        for run, result in record["runs"].items():
            e = result["xy_error_mm"]
            lines.append(f"| {'/'.join(Path(run).parts[-2:])} | {'o_t - o_(t-1)' if result['obs_residual'] else 'o_t'} | "
                         + " | ".join(f"{e['model'][str(h)]:.1f}" for h in HORIZONS)
                         + f" | {e['still']['1']:.1f} / {e['still']['19']:.1f}"
                         + f" | {e['constant_velocity']['1']:.1f} / {e['constant_velocity']['19']:.1f} |")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run_dirs", nargs="*", type=Path, help="wheeled mbrl run directories (checkpoints/ inside)")
    parser.add_argument("--episodes", type=int, default=2)
    parser.add_argument("--every", type=int, default=50, help="steps between probes")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", type=Path, default=None)
    parser.add_argument("--table", type=Path, nargs="+", default=None, help="print the table of saved records")
    args = parser.parse_args()
    if args.table:
        print(table(args.table))
        return
    if not args.run_dirs:
        parser.error("give run directories, or --table JSON")
    import torch

    torch.set_num_threads(1)
    runs = {portable(str(run)): probe(run, args.episodes, args.every, args.seed) for run in args.run_dirs}
    emit({"bench": "open_loop", "date": now_iso(), "machine": machine(), "seed": args.seed, "rho": RHO,
          "scale": SCALE, "episodes": args.episodes, "every": args.every,
          "command": "python bench/open_loop.py " + " ".join(sys.argv[1:]), "runs": runs}, args.json)


if __name__ == "__main__":
    main()
