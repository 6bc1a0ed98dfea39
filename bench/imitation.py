"""Imitation learning results: the latent model against the paper's two baselines.

For each task: collect an expert dataset with ``zforce collect`` (the shipped experts), then for
each method (latent, recurrent-policy, recurrent-decoder) and seed, a real
``zforce launch <task>-imitate`` run (learner + recorder + evaluation actors over Zenoh) with
the same sizes, data and budget. Test return at the fixed budget = the mean return of the
evaluation episodes played by the final weights, read back from each run's MCAP log; the test
negative ELBO per step and the open-loop prediction errors come from the learner's final
stats. Baseline in the same script: the expert's own return on the same environment (from the
dataset's episode summaries).

    python bench/imitation.py                 # Reacher-v5 and HalfCheetah-v5, seeds 0 1 2
    python bench/imitation.py --tasks zforce/BabyAI-UnlockPickup-v0 --seeds 0 1 2 3 4   # BabyAI, 5 seeds

BabyAI's figures add the success rate (the share of evaluation episodes with a positive reward:
minigrid rewards only a completed task) beside the reward per episode.
    python bench/imitation.py --quick         # Reacher-v5, tiny budget, seed 0 (about a minute)
    python bench/imitation.py --table bench/results/imitation-*.json   # the README's table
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

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "bench"))

from _common import command, emit, machine, now_iso  # noqa: E402
from zforce.common.recording import read_log  # noqa: E402

METHODS = ["latent", "recurrent-policy", "recurrent-decoder"]
TASKS = {  # env id: (preset, expert, dataset episodes, imitation overrides)
    "Reacher-v5": ("reacher-imitate", "experts/reacher-v5", 1000, []),
    "HalfCheetah-v5": ("halfcheetah-imitate", "experts/halfcheetah-v5", 100, []),
    "zforce/BabyAI-UnlockPickup-v0": ("babyai-imitate", "experts/babyai-unlockpickup", 1000, []),
}
STOCHASTIC = {"zforce/BabyAI-UnlockPickup-v0"}  # experts sampled (BabyAI's argmax policy loops: 89 % vs 99.5 %)
QUICK = ["--set", "imitate.iterations=60", "--set", "imitate.publish_every=20", "--set", "imitate.test_every=60",
         "--set", "imitate.batch_size=8", "--set", "model.hidden=64", "--set", "model.embed=64",
         "--set", "model.mlp=64", "--set", "model.latent=16"]


def zforce(*args: str, log_path: Path) -> None:
    with open(log_path, "w") as log:
        result = subprocess.run([sys.executable, "-m", "zforce.deploy.cli", *args], cwd=REPO, stdout=log,
                                stderr=subprocess.STDOUT, timeout=6 * 3600)
    if result.returncode != 0:
        raise SystemExit(f"zforce {' '.join(args[:2])} failed ({result.returncode}); see {log_path}")


def final_figures(run_dir: Path) -> dict:
    weights = [msgpack.unpackb(m.payload) for m in read_log(run_dir, topics=["zforce/*/weights/model"])]
    iteration_of = {w["version"]: w["config"].get("iteration") for w in weights}
    final_version = max(iteration_of)
    returns = [msgpack.unpackb(m.payload) for m in read_log(run_dir, topics=["zforce/*/episodes/*"])]
    by_version: dict[int, list[float]] = {}
    for e in returns:
        by_version.setdefault(e["policy_version"], []).append(e["episode_return"])
    final_returns = by_version.get(final_version, [])
    success = {v: sum(r > 0 for r in rs) / len(rs) for v, rs in by_version.items()}
    stats = [msgpack.unpackb(m.payload)["metrics"] for m in read_log(run_dir, topics=["zforce/*/stats/learner/*"])]
    last = stats[-1]
    # Test return of every published version, keyed by the training iteration it was taken at.
    curve = {str(iteration_of[v]): statistics.mean(r) for v, r in sorted(by_version.items())
             if v in iteration_of and iteration_of[v] is not None}
    return {"test_return": statistics.mean(final_returns) if final_returns else None,
            "test_episodes": len(final_returns), "final_version": final_version,
            "success_rate": success.get(final_version),
            "iterations": last.get("learner/iteration"), "return_at_iteration": curve,
            **{k: last[k] for k in last if k.startswith("test/")}}


def budget_table(runs: list[dict]) -> dict:
    """Mean and std over seeds of the test return at each iteration every seed reached."""
    common = set.intersection(*(set(r["return_at_iteration"]) for r in runs)) if runs else set()
    table = {}
    for key in sorted(common, key=int):
        values = [r["return_at_iteration"][key] for r in runs]
        table[key] = {"mean": statistics.mean(values), "std": statistics.stdev(values) if len(values) > 1 else 0.0}
    return table


def _mean_std(values: list[float], digits: int) -> str:
    if not values:
        return "–"
    std = statistics.stdev(values) if len(values) > 1 else 0.0
    return f"{statistics.mean(values):.{digits}f} ± {std:.{digits}f}"


def markdown_table(results: list[dict]) -> str:
    """Test return (mean ± std over seeds) at a quarter, half and all of the budget (the final
    weights' episodes), the mean over the second half's versions, test -ELBO per step and
    open-loop errors."""
    lines = ["| task (dataset) | method | return at 1/4 budget | at 1/2 | at the budget (final weights) "
             "| mean over the versions of the second half | test -ELBO (NLL) per step "
             "| open-loop MSE h=1 / 10 / 50 / 100 | seeds | wall per run |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for result in results:
        for env_id, task in result["results"].items():
            digits = 0 if abs(task["expert_return"]) > 100 else 2
            for method, entry in task["methods"].items():
                runs = entry["runs"]
                budget = max(r["iterations"] for r in runs)
                at = []
                for fraction in (4, 2):
                    # Each seed's version nearest the fraction (seeds publish a few iterations apart).
                    keys = [min(r["return_at_iteration"], key=lambda k: abs(int(k) - budget / fraction)) for r in runs]
                    span = sorted({int(k) for k in keys})
                    label = f"{span[0]}" if len(span) == 1 else f"{span[0]}–{span[-1]}"
                    at.append(f"{_mean_std([r['return_at_iteration'][k] for r, k in zip(runs, keys)], digits)} (it. {label})")
                final = [r["test_return"] for r in runs if r["test_return"] is not None]
                # Per seed, the mean test return of every version published in the second half of
                # the budget (single versions can collapse: a flipped cheetah), then over seeds.
                late = [statistics.mean(x for k, x in r["return_at_iteration"].items() if int(k) >= budget // 2)
                        for r in runs]
                episodes = min(r["test_episodes"] for r in runs)
                mse = " / ".join(_mean_std([r[f"test/pred_mse_h{k}"] for r in runs], 4) if all(f"test/pred_mse_h{k}" in r for r in runs)
                                 else "–" for k in (1, 10, 50, 100))
                walls = [r["wall_s"] for r in runs]
                rates = [r["success_rate"] for r in runs if r.get("success_rate") is not None]
                success = f"; success rate {_mean_std(rates, 2)}" if env_id in STOCHASTIC and rates else ""
                lines.append(f"| {env_id} ({task['dataset_episodes']} episodes) | {method} | {at[0]} | {at[1]} | "
                             f"**{_mean_std(final, digits)}** (it. {budget}, >= {episodes} episodes per seed"
                             f"{success}) | "
                             f"{_mean_std(late, digits)} | "
                             f"{_mean_std([r['test/neg_elbo_per_step'] for r in runs], 2)} | "
                             f"{mse if method != 'recurrent-policy' else '–'} | {len(runs)} | "
                             f"{min(walls):.0f}–{max(walls):.0f} s |")
            lines.append(f"| {env_id} | expert (the dataset's episodes) | | | {task['expert_return']:.{digits}f} | | | | | |")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--tasks", nargs="+", default=list(TASKS), choices=list(TASKS))
    parser.add_argument("--out", default=str(REPO / "bench" / "out" / "imitation"))
    parser.add_argument("--episodes", type=int, help="dataset size (default: per task)")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                        help="passed to every training run, e.g. --set imitate.iterations=500")
    parser.add_argument("--table", nargs="+", metavar="RESULT.json",
                        help="print the README's markdown table from result files (this script's JSON lines) and exit")
    args = parser.parse_args()
    if args.table:
        print(markdown_table([json.loads(Path(f).read_text().strip().splitlines()[-1]) for f in args.table]))
        return
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    tasks = ["Reacher-v5"] if args.quick and args.tasks == list(TASKS) else args.tasks
    seeds = [0] if args.quick else args.seeds
    results = {}
    for env_id in tasks:
        preset, expert, episodes, overrides = TASKS[env_id]
        episodes = 40 if args.quick else (args.episodes or episodes)
        dataset = out / f"{preset.replace('/', '-')}-data.mcap"
        if not dataset.exists():
            print(f"[imitation] collecting {episodes} expert episodes of {env_id}", file=sys.stderr, flush=True)
            zforce("collect", expert, "--env", env_id, "--episodes", str(episodes), "--out", str(dataset),
                   *(["--stochastic"] if env_id in STOCHASTIC else []), log_path=out / f"{preset}-collect.log")
        expert_returns = [msgpack.unpackb(m.payload)["episode_return"]
                          for m in read_log(dataset, topics=["zforce/*/episodes/*"])]
        table = {}
        for method in METHODS:
            runs = []
            for seed in seeds:
                run_dir = out / f"{preset}-{method}-s{seed}"
                shutil.rmtree(run_dir, ignore_errors=True)  # a fresh run (zforce launch refuses a used folder)
                print(f"[imitation] {env_id} {method} seed {seed}", file=sys.stderr, flush=True)
                start = time.monotonic()
                zforce("launch", preset, "--run-dir", str(run_dir), "--set", f"learner.method={method}",
                       "--set", f"imitate.dataset={dataset}", "--set", f"seed={seed}", *overrides,
                       *(QUICK if args.quick else []), *[a for o in args.overrides for a in ("--set", o)],
                       log_path=out / f"{preset}-{method}-s{seed}.log")
                figures = final_figures(run_dir)
                figures.update(seed=seed, wall_s=round(time.monotonic() - start, 1))
                print(f"[imitation]   test return {figures['test_return']} (success rate {figures['success_rate']})",
                      file=sys.stderr, flush=True)
                runs.append(figures)
            finals = [r["test_return"] for r in runs if r["test_return"] is not None]
            table[method] = {"runs": runs, "test_return_mean": statistics.mean(finals) if finals else None,
                             "test_return_std": statistics.stdev(finals) if len(finals) > 1 else 0.0,
                             "return_at_iteration": budget_table(runs)}
        results[env_id] = {"methods": table, "dataset_episodes": len(expert_returns),
                           "expert_return": statistics.mean(expert_returns)}
    emit({
        "bench": "imitation", "quick": args.quick, "seeds": seeds, "overrides": args.overrides, "results": results,
        "baseline": "the expert's own mean return on the dataset episodes",
        "command": command(), "machine": machine(), "date": now_iso(),
    })


if __name__ == "__main__":
    main()
