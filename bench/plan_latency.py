"""Plan latency: one plan (m = 2048 candidates, T_MPC = 20, one env) of the fused rollout
(planner/rollout.py) at the presets' model sizes and at the authors', on one core and on all,
in fp32 and bf16, each beside the machine's compute bound measured in the same run.

For every configuration the script measures, taking turns plan by plan so that a slow spell
of a shared machine hits them all alike:

- the plan's wall time (median of ``--rounds``; min beside it), with the task reward of
  HalfCheetah-v5 (obs 17, act 6) on a randomly initialised model;
- the throughput (GFLOP/s) of the plan's dominant matmul, (m, H+Z+E) x (H+Z+E, 4H) (the LSTM's
  gates from the rollout's [h, z, e] row), in the same precision and thread count, timed in
  the same turns as the plans (after each one): on a shared VM the machine's speed moves
  between spells, and a bound measured in another spell than its plans can give a fraction
  above 1. The faster of torch.mm and oneDNN's linear with a packed weight (what the rollout
  runs on CPU) sets it;
- the plan's multiply-adds, counted from the fused layers' shapes (``macs_per_plan``: T steps less
  the last one's recurrence, which the rollout skips);

so ``compute_bound_fraction`` = (2 x MACs / matmul GFLOP/s) / plan time (medians;
``compute_bound_fraction_min``: the fastest plan against the fastest matmul burst): 1.0 would be a plan
that runs every one of its multiply-adds at the speed of that one large matmul (the elementwise
work, the sampling of the noise and the thin layers (obs 17, act 6) count against it). Beside
it, ``lstm_nonlinearity_s``: the LSTM's nonlinearities alone over the plan as the rollout
computes them (fp32, the same threads; one sigmoid over the gates, tanh as 2 sigmoid(2x) - 1),
which no matmul tuning removes; with AMX bf16 matmuls it is of the order of the whole
matmul bound, so ``bound_with_nonlinearity_fraction`` says how close the rest of the plan is.
``bf16_speedup_vs_fp32``: fp32 plan time / bf16 plan time at the same sizes and threads.
``bf16_choice_quality``: on the same candidates (the same noise), the fp32-scored return of the
candidate the bf16 rollout picks over the fp32 pick's return (``ratio``), and the share of the
best candidate's lead over the median candidate that the bf16 pick gives up (``lead_lost``),
averaged over several start states.

    python bench/plan_latency.py --out bench/results/plan_latency.json
    python bench/plan_latency.py --quick
    python bench/plan_latency.py --compare-native   # + the same plans on the torch ops (native_speedup)
    python bench/plan_latency.py --table bench/results/plan_latency.json   # the README table of a saved run
    # the options beyond the paper (the wheeled task's winning set): deltas, drawn and held candidates
    python bench/plan_latency.py --model-set obs_residual=true --planner-set action_sample=true \
        --planner-set noise_correlation=0.95

``--model-set`` and ``--planner-set`` (KEY=VALUE, TOML values) change ModelConfig and
PlannerConfig fields; the multiply-adds follow (``macs_per_plan``, ``sampled=``), a model with
``obs_residual`` plans from a zero observation, and the bf16 choice quality is left out (its
scoring rollout is the paper's).

On a device without native bf16 (common/precision.py) the bf16 rows are skipped and the JSON's
``bf16`` says why (``--force-bf16`` times them anyway: minutes a plan on an AVX2 CPU).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import statistics
import sys
import time
import tomllib
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from _common import bf16_rows, command, emit, machine, now_iso, progress  # noqa: E402
from zforce.common.config import ModelSizes, PlannerConfig  # noqa: E402
from zforce.common.imitation import NormalisedModel  # noqa: E402
from zforce.common.model import ModelConfig  # noqa: E402
from zforce.planner import FusedRollout, Planner, macs_per_plan, task_reward  # noqa: E402
from zforce.planner import kernels  # noqa: E402
from zforce.planner.rollout import _onednn_runs  # noqa: E402

SIZES = {"presets": {}, "authors": {"embed": 512, "hidden": 512, "latent": 256, "mlp": 256}}
PRECISIONS = {"fp32": "float32", "bf16": "bfloat16"}
ENV_ID, OBS_DIM, ACT_DIM = "HalfCheetah-v5", 17, 6


def build_model(sizes: dict, seed: int = 0, options: dict | None = None) -> NormalisedModel:
    torch.manual_seed(seed)
    fields = {**{k: getattr(ModelSizes(), k) for k in ("embed", "hidden", "latent", "mlp")}, **sizes,
              **(options or {})}
    return NormalisedModel(ModelConfig(obs_dim=OBS_DIM, act_dim=ACT_DIM, **fields))


def parse_sets(pairs: list[str], cls, flag: str) -> dict:
    """``KEY=VALUE`` pairs (TOML values: true, 0.95, "cem") naming fields of dataclass ``cls``."""
    fields = {f.name for f in dataclasses.fields(cls)}
    options = {}
    for pair in pairs:
        key, sep, value = pair.partition("=")
        if not sep or key not in fields:
            raise SystemExit(f"{flag} {pair!r}: want KEY=VALUE with KEY one of {cls.__name__}'s fields")
        try:
            options[key] = tomllib.loads(f"v = {value}")["v"]
        except tomllib.TOMLDecodeError:
            options[key] = value    # a bare word: a string
    return options


def sync(device: str) -> None:
    if device.startswith("cuda"):
        torch.cuda.synchronize()


def matmul_width(config: ModelConfig) -> int:
    """K of the plan's dominant matmul: the gates read the [h, z, e] row (planner/rollout.py)."""
    return config.hidden + config.latent + config.embed


class MatmulProbe:
    """The plan's dominant matmul, (rows, K) x (K, 4H), K = ``matmul_width``, in ``dtype``;
    each call of :meth:`seconds` times one short burst (the fastest of the ways it is run)."""

    def __init__(self, config: ModelConfig, rows: int, dtype, device: str):
        k, n = matmul_width(config), 4 * config.hidden
        self.device = device
        self.x = torch.randn(rows, k, device=device).to(dtype)
        self.w = torch.randn(k, n, device=device).to(dtype)
        self.out = torch.empty(rows, n, device=device, dtype=dtype)
        self.flop = 2 * rows * k * n
        self.ways = {"mm": lambda: torch.mm(self.x, self.w, out=self.out)}
        # oneDNN wherever its packed linear runs, also where the rollout takes BLAS (fp32 on AVX2):
        # the faster of the two sets the bound.
        if _onednn_runs(dtype, torch.device(device)):
            packed = torch.ops.mkldnn._reorder_linear_weight(self.w.t().contiguous())
            self.ways["onednn_packed"] = lambda: torch.ops.mkldnn._linear_pointwise(self.x, packed, None, "none", [], "")
        for way in self.ways.values():
            for _ in range(2):
                way()

    def seconds(self, repeats: int = 10) -> float:
        best = float("inf")
        for way in self.ways.values():
            sync(self.device)
            start = time.perf_counter()
            for _ in range(repeats):
                way()
            sync(self.device)
            best = min(best, (time.perf_counter() - start) / repeats)
        return best


def nonlinearity_seconds(config: ModelConfig, rows: int, steps: int, device: str, repeats: int = 5) -> float:
    """Median seconds of the LSTM's transcendentals alone over a plan, in fp32, as the rollout
    computes them (planner/rollout.py): per step one sigmoid over the (rows, 4H) gates, then
    tanh as 2 sigmoid(2x) - 1 for the g gate and for the cell (rows, H). No matmul tuning
    removes this part."""
    gates = torch.randn(rows, 4 * config.hidden, device=device)
    cell = torch.randn(rows, config.hidden, device=device)
    out = torch.empty_like(cell)
    hidden = config.hidden

    def one_step():
        gates.sigmoid_()
        gates[:, 3 * hidden:].mul_(2.0).sub_(1.0)
        torch.mul(cell, 2.0, out=out).sigmoid_().mul_(2.0).sub_(1.0)

    one_step()
    times = []
    for _ in range(repeats):
        sync(device)
        start = time.perf_counter()
        for _ in range(steps):
            one_step()
        sync(device)
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def choice_quality(model, config: PlannerConfig, device: str, states: int = 4) -> dict:
    """fp32-scored return of the bf16 pick vs the fp32 pick, on the same noise, from ``states``
    random start states."""
    reward = task_reward(ENV_ID)
    rollouts = {p: FusedRollout(model, precision=p, device=device) for p in ("float32", "bfloat16")}
    generator = torch.Generator(device=device).manual_seed(0)
    c = model.config
    ratios, lost, same = [], [], 0
    for _ in range(states):
        h = 0.5 * torch.randn(1, c.hidden, generator=generator, device=device)
        cell = 0.5 * torch.randn(1, c.hidden, generator=generator, device=device)
        rows = (h.expand(config.candidates, -1), cell.expand(config.candidates, -1))
        eps = torch.randn(config.candidates, config.horizon, c.latent, generator=generator, device=device)
        scored = rollouts["float32"].run(rows, eps, reward=reward).returns.clone()
        pick16 = int(rollouts["bfloat16"].run(rows, eps, reward=reward).returns.argmax())
        pick32 = int(scored.argmax())
        best, chosen, median = scored[pick32].item(), scored[pick16].item(), scored.median().item()
        ratios.append(chosen / best if best != 0 else 1.0)
        lost.append((best - chosen) / (best - median) if best > median else 0.0)
        same += pick16 == pick32
    return {"ratio": statistics.mean(ratios), "ratio_min": min(ratios), "lead_lost": statistics.mean(lost),
            "same_pick": same, "states": states,
            "note": "random-init model; HalfCheetah reward; ratio = fp32 return of bf16 pick / fp32 pick's"}


def table(path: Path) -> str:
    """The README table of a saved result line: per size and thread count, each precision's plan
    (median), bound (the matmul's GFLOP/s) and fraction of it (the minima's in brackets), the
    LSTM's nonlinearities alone, bf16's speedup (the matmul's own in brackets) and, where the
    run had ``--compare-native``, the compiled loops' speedup over the torch ops."""
    record = json.loads(Path(path).read_text().strip().splitlines()[-1])
    configs, native = record["configs"], record.get("native_speedup") or {}
    labels = {"presets": "presets", "authors": "authors'"}
    out = ["| sizes, threads | GFLOP per plan | fp32 plan | fp32 bound (matmul GFLOP/s) | fp32 of bound | bf16 plan | "
           "bf16 bound (matmul GFLOP/s) | bf16 of bound | LSTM sigmoid/tanh alone | bf16 speedup (matmul's own) | "
           "compiled loops, fp32 / bf16 |", "|---|" + "---|" * 10]
    for name, row in configs.items():
        size, precision, threads = name.rsplit("-", 2)
        if precision != "fp32":
            continue
        bf16 = configs.get(f"{size}-bf16-{threads}")
        cells = [f"{labels.get(size, size)}, {threads[:-1]}", f"{row['plan_gflop']:.1f}",
                 f"{row['plan_s'] * 1e3:.0f} ms", f"{row['bound_s'] * 1e3:.0f} ms ({row['matmul_gflops']:.0f})",
                 f"**{row['fraction']:.2f}** ({row['fraction_min']:.2f})"]
        if bf16:
            cells += [f"{bf16['plan_s'] * 1e3:.0f} ms", f"{bf16['bound_s'] * 1e3:.0f} ms ({bf16['matmul_gflops']:.0f})",
                      f"**{bf16['fraction']:.2f}** ({bf16['fraction_min']:.2f})"]
        else:
            cells += ["–", "–", "–"]
        cells.append(f"{row['lstm_nonlinearity_s'] * 1e3:.0f} ms")
        cells.append(f"**{row['plan_s'] / bf16['plan_s']:.2f}x** ({bf16['matmul_gflops'] / row['matmul_gflops']:.2f}x)"
                     if bf16 else "–")
        loops = [native.get(f"{size}-{p}-{threads}") for p in ("fp32", "bf16")]
        cells.append(" / ".join(f"{x:.2f}x" for x in loops if x is not None) or "–")
        out.append("| " + " | ".join(cells) + " |")
    targets = record.get("targets", {})
    out.append(f"| target | | | | >= {targets.get('fp32_fraction', 0.85)} | | | >= {targets.get('bf16_fraction', 0.8)} "
               f"| | >= {targets.get('bf16_speedup', 3.5)}x | |")
    options = [f"model.{k} = {json.dumps(v)}" for k, v in record.get("model_options", {}).items()] + \
        [f"planner.{k} = {json.dumps(v)}" for k, v in record.get("planner_options", {}).items()]
    if options:
        out.insert(0, "With " + ", ".join(options) + ":\n")
    return "\n".join(out)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true", help="m = 256, T = 5, 2 rounds: a smoke run")
    parser.add_argument("--rounds", type=int, default=5, help="timed plans per configuration (median)")
    parser.add_argument("--sizes", default="presets,authors")
    parser.add_argument("--threads", default=f"1,{os.cpu_count()}", help="torch thread counts")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--out", type=Path, help="also write the JSON line to this file")
    parser.add_argument("--compare-native", action="store_true",
                        help="also time each configuration with planner.native = false (the torch ops for the "
                             "cell, the prior's sample and the noise), in the same turns: native_speedup")
    parser.add_argument("--table", type=Path, metavar="JSON", help="print the README table of a saved result and exit")
    parser.add_argument("--force-bf16", action="store_true",
                        help="time the bf16 rows on a device without native bf16 too (minutes a plan)")
    parser.add_argument("--model-set", action="append", default=[], metavar="KEY=VALUE",
                        help="a ModelConfig field for every model timed (e.g. obs_residual=true)")
    parser.add_argument("--planner-set", action="append", default=[], metavar="KEY=VALUE",
                        help="a PlannerConfig field for every plan timed (e.g. action_sample=true)")
    args = parser.parse_args()
    if args.table:
        print(table(args.table))
        return
    bf16 = bf16_rows(args.device, args.force_bf16)
    precisions = {p: v for p, v in PRECISIONS.items() if p == "fp32" or bf16["run"]}
    candidates, horizon, rounds = (256, 5, 2) if args.quick else (2048, 20, args.rounds)
    model_options = parse_sets(args.model_set, ModelConfig, "--model-set")
    planner_options = parse_sets(args.planner_set, PlannerConfig, "--planner-set")
    planner_config = {p: PlannerConfig(**{"candidates": candidates, "horizon": horizon, "execute": horizon - 1 or 1,
                                          "precision": precision, **planner_options})
                      for p, precision in precisions.items()}
    some = planner_config["fp32"]
    threads = sorted({int(t) for t in args.threads.split(",") if t})
    reward = task_reward(ENV_ID)
    rows, fractions, fractions_min, speedups, quality, native_speedup = {}, {}, {}, {}, {}, {}
    for size_name in args.sizes.split(","):
        model = build_model(SIZES[size_name], options=model_options).to(args.device)
        config = model.config
        macs = macs_per_plan(config, horizon, some.space, some.prior, learned=some.reward == "learned",
                             sampled=some.action_sample) * candidates
        # a delta model plans from an observation (any: the time does not depend on it)
        obs = torch.zeros(1, config.obs_dim, device=args.device) if config.obs_residual else None
        planners = {p: Planner(model, planner_config[p], reward=reward, device=args.device) for p in precisions}
        if args.compare_native:  # the same plans with the torch ops instead of planner/kernels.py
            planners.update({f"{p}-torch-ops": Planner(model, dataclasses.replace(planner_config[p], native=False),
                                                       reward=reward, device=args.device) for p in precisions})
        for n_threads in threads:
            torch.set_num_threads(n_threads)
            state = model.model.initial_state(1, device=args.device)
            times = {p: [] for p in planners}
            probes = {p: MatmulProbe(config, candidates, torch.bfloat16 if p == "bf16" else torch.float32,
                                     args.device) for p in precisions}
            probe_times = {p: [] for p in precisions}
            for p, planner in planners.items():
                planner.plan(state, obs=obs)  # warm-up: buffers, oneDNN kernels
            for _ in range(rounds):
                for p, planner in planners.items():
                    generator = torch.Generator(device=args.device).manual_seed(len(times[p]))
                    sync(args.device)
                    start = time.perf_counter()
                    planner.plan(state, generator=generator, obs=obs)
                    sync(args.device)
                    times[p].append(time.perf_counter() - start)
                    if p in probes:
                        probe_times[p].append(probes[p].seconds())
            # fp32 in both precisions' rollouts (planner/rollout.py): one measurement serves both rows.
            nonlinear_s = nonlinearity_seconds(config, candidates, horizon, args.device)
            for p in precisions:
                gflops = probes[p].flop / statistics.median(probe_times[p]) / 1e9
                plan_s = statistics.median(times[p])
                bound_s = 2 * macs / 1e9 / gflops
                name = f"{size_name}-{p}-{n_threads}t"
                rows[name] = {"plan_s": plan_s, "plan_s_min": min(times[p]), "matmul_gflops": gflops,
                              "matmul_gflops_range": [probes[p].flop / max(probe_times[p]) / 1e9,
                                                      probes[p].flop / min(probe_times[p]) / 1e9],
                              "plan_gflop": 2 * macs / 1e9, "bound_s": bound_s, "fraction": bound_s / plan_s,
                              "plan_gflops": 2 * macs / 1e9 / plan_s, "threads": n_threads,
                              "lstm_nonlinearity_s": nonlinear_s,
                              "bound_with_nonlinearity_fraction": (bound_s + nonlinear_s) / plan_s}
                fractions[name] = bound_s / plan_s
                # The fastest plan against the fastest probe burst: noise only adds time, so on a
                # shared machine the minima are the steadier pair (the bound is the stricter too).
                bound_min_s = 2 * macs / (probes[p].flop / min(probe_times[p]))
                rows[name].update(bound_min_s=bound_min_s, fraction_min=bound_min_s / min(times[p]))
                fractions_min[name] = bound_min_s / min(times[p])
                progress(f"{name}: plan {plan_s * 1e3:.1f} ms (min {min(times[p]) * 1e3:.1f}), "
                         f"{2 * macs / 1e9:.1f} GFLOP, matmul {gflops:.0f} GFLOP/s -> bound {bound_s * 1e3:.1f} ms "
                         f"({bound_s / plan_s:.2f} of it; minima {fractions_min[name]:.2f}); "
                         f"the LSTM's sigmoid/tanh alone {nonlinear_s * 1e3:.1f} ms")
            key = f"{size_name}-{n_threads}t"
            for p in precisions if args.compare_native else ():
                name, torch_ops = f"{size_name}-{p}-{n_threads}t", times[f"{p}-torch-ops"]
                rows[name].update(torch_ops_plan_s=statistics.median(torch_ops), torch_ops_plan_s_min=min(torch_ops))
                native_speedup[name] = rows[name]["torch_ops_plan_s"] / rows[name]["plan_s"]
                progress(f"{name}: the compiled loops {native_speedup[name]:.2f}x faster than the torch ops "
                         f"({rows[name]['torch_ops_plan_s'] * 1e3:.1f} ms)")
            if "bf16" in precisions:
                fp32_s, bf16_s = (rows[f"{size_name}-{p}-{n_threads}t"]["plan_s"] for p in ("fp32", "bf16"))
                speedups[key] = fp32_s / bf16_s
                progress(f"{key}: bf16 {speedups[key]:.2f}x faster than fp32")
        torch.set_num_threads(max(threads))
        if "bf16" in precisions and not (model_options or planner_options):
            quality[size_name] = choice_quality(model, planner_config["fp32"], args.device)
            progress(f"{size_name}: bf16 choice quality {quality[size_name]}")
    result = {
        "bench": "plan_latency", "quick": args.quick, "candidates": candidates, "horizon": horizon, "envs": 1,
        "rounds": rounds, "env_id": ENV_ID, "device": args.device,
        "model_options": model_options, "planner_options": planner_options,
        "compute_bound_fraction": fractions, "compute_bound_fraction_min": fractions_min,
        "bf16_speedup_vs_fp32": speedups or None, "bf16_choice_quality": quality or None, "bf16": bf16,
        "native_speedup": native_speedup or None, "native": kernels.load() is not None,
        "configs": rows, "sizes": {k: SIZES[k] or "ModelSizes defaults" for k in args.sizes.split(",")},
        "bound": ("the plan's multiply-adds at the measured GFLOP/s of its (m, H+Z+E) x (H+Z+E, 4H) matmul, "
                  "timed after each plan (median over the rounds); the faster of torch.mm and packed oneDNN"),
        "targets": {"fp32_fraction": 0.85, "bf16_fraction": 0.8, "bf16_speedup": 3.5, "choice_within": 0.01},
        "command": command(), "machine": machine(), "date": now_iso(),
    }
    if args.out:
        args.out.write_text(json.dumps(result, default=str) + "\n")
    emit(result)


if __name__ == "__main__":
    main()
