"""Real env steps/s under latent MPC for one actor: the ``mpc`` behaviour (actors/behaviours/mpc.py)
stepping N MuJoCo envs, planning every k = 19 steps with m = 2048 candidates of T = 20 steps,
with 1 and with N environments batched into one plan, fp32 and bf16, on one thread (an actor's
share: ``actor.torch_threads = 1``) and on all cores.

The model is the presets' size (ModelSizes defaults) with random weights: throughput does not
depend on what the weights are. Beside each figure, the same run's plan latency (p50) and the
share of wall time spent planning, so what a faster plan would buy is plain: with N envs
batched, one plan serves N envs for k steps, so steps/s ~ N k / (plan time + N k x env step time).

    python bench/mpc_throughput.py            # HalfCheetah-v5, N = 1, 4, 8
    python bench/mpc_throughput.py --quick

On a device without native bf16 (common/precision.py) the bf16 rows are skipped and the JSON's
``bf16`` says why (``--force-bf16`` times them anyway).
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import torch

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "bench"))

from _common import bf16_rows, command, emit, machine, now_iso  # noqa: E402
from zforce.actors.behaviours.mpc import MPCBehaviour  # noqa: E402
from zforce.common.config import resolve  # noqa: E402
from zforce.common.envs import EnvPool  # noqa: E402
from zforce.common.imitation import NormalisedModel  # noqa: E402
from zforce.common.model import ModelConfig  # noqa: E402
from zforce.common.weights import to_message  # noqa: E402


def measure(env_id: str, num_envs: int, precision: str, threads: int, plans: int, candidates: int) -> dict:
    torch.set_num_threads(threads)
    config = resolve({"env": {"id": env_id, "num_envs": num_envs}},
                     [f'planner.precision="{precision}"', f"planner.candidates={candidates}"])
    pool = EnvPool(config.env, 0, record_state=True)
    torch.manual_seed(0)
    model = NormalisedModel(ModelConfig.from_sizes(config.model, obs_dim=pool.spec.obs_shape[0],
                                                   act_dim=pool.spec.act_shape[0], kind="latent"))
    behaviour = MPCBehaviour(to_message("model", 0, model, model.model_config), config, pool.spec, seed=0)
    behaviour.attach(pool, None)
    k = config.planner.execute

    def step():
        actions, _ = behaviour.act(pool.obs)
        next_obs, rewards, terminated, truncated, _ = pool.step(actions)
        behaviour.observe(next_obs, terminated | truncated, rewards)

    for _ in range(k):  # one plan and its segment to warm up
        step()
    behaviour.plan_latency_ms.clear()
    start = time.perf_counter()
    for _ in range(plans * k):
        step()
    wall = time.perf_counter() - start
    latency = sorted(behaviour.plan_latency_ms)
    pool.close()
    return {"env_steps_per_s": plans * k * num_envs / wall, "plan_ms_p50": latency[len(latency) // 2],
            "planning_share": sum(latency) / 1e3 / wall, "plans": len(latency)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--env", default="HalfCheetah-v5")
    parser.add_argument("--envs", type=int, nargs="+", default=[1, 4, 8])
    parser.add_argument("--plans", type=int, default=5, help="plans measured per configuration")
    parser.add_argument("--force-bf16", action="store_true", help="bf16 rows on a CPU without native bf16 too")
    args = parser.parse_args()
    bf16 = bf16_rows("cpu", args.force_bf16)
    envs, plans, candidates = ([1, 2], 2, 256) if args.quick else (args.envs, args.plans, 2048)
    rows = {}
    for precision in ("float32", "bfloat16") if bf16["run"] else ("float32",):
        for threads in sorted({1, os.cpu_count() or 1}):
            for n in envs:
                name = f"{'bf16' if precision == 'bfloat16' else 'fp32'}-{threads}t-N{n}"
                rows[name] = measure(args.env, n, precision, threads, plans, candidates)
                print(f"[mpc_throughput] {name}: {rows[name]['env_steps_per_s']:.1f} env steps/s, plan "
                      f"{rows[name]['plan_ms_p50']:.0f} ms, planning {rows[name]['planning_share']:.0%}",
                      file=sys.stderr, flush=True)
    emit({"bench": "mpc_throughput", "env": args.env, "candidates": candidates, "horizon": 20, "execute": 19,
          "quick": args.quick, "results": rows, "bf16": bf16, "command": command(), "machine": machine(), "date": now_iso()})


if __name__ == "__main__":
    main()
