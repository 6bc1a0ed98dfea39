"""Training speed: timesteps/s of the latent model's training step against the recurrent
decoder baseline's (fused ``nn.LSTM``, same hidden size, same batch), in one script.

A training step is forward + objective + backward + Adam on one batch of (B, T) steps. Both
models use the same ``ModelConfig`` sizes; the baseline's LSTM is one fused call, the latent
model's forward LSTM is a per-step loop (its input z_t is sampled from a posterior that depends
on h_{t-1}), so the ratio measures what the recurrence costs. Target: latent at most 2x slower.

Beside the measured ratio the script reports the ratio of the two models' multiply-adds per
timestep: every weight matrix of either model is applied once per timestep (forward, and twice
in the backward pass), so that ratio is the ratio of their weight-matrix sizes. It is the
slowdown that perfectly efficient code for both would show at these sizes, where the step is
compute-bound (on CPU); ``time_per_flop_vs_baseline`` = measured ratio / FLOP ratio says how
far the latent model's step is from the fused LSTM's efficiency. The exact auxiliary cut adds
one more product per step with each weight of the time loop (its backward carries a second
gradient channel): ``flop_ratio_with_cut``.

    python bench/train_speed.py            # B=32, T=250 (the paper's chunk), HalfCheetah sizes
    python bench/train_speed.py --quick
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from _common import command, emit, machine, now_iso  # noqa: E402
from common.model import ModelConfig, build_model  # noqa: E402
from common.config import ElboConfig
from learner.elbo import backpropagate, objective  # noqa: E402


def matmul_weights(kind: str, config: ModelConfig) -> int:
    """Entries of the weight matrices one timestep multiplies with (all of them, once)."""
    model = build_model(ModelConfig(**{**config.to_dict(), "kind": kind}))
    return sum(p.numel() for p in model.parameters() if p.dim() == 2)


def loop_weights(config: ModelConfig) -> int:
    """Entries of the weights the latent model's time loop multiplies with each step (the
    posterior's h part and output layer, the LSTM cell's recurrent and z parts)."""
    c = config
    return c.mlp * c.hidden + 2 * c.latent * c.mlp + 4 * c.hidden * c.hidden + 4 * c.hidden * c.latent


def steps_per_second(kind: str, config: ModelConfig, batch: int, steps: int, repeats: int, seed: int) -> float:
    torch.manual_seed(seed)
    model = build_model(ModelConfig(**{**config.to_dict(), "kind": kind}))
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-4, fused=True)
    generator = torch.Generator().manual_seed(seed)
    obs = torch.randn(batch, steps + 1, config.obs_dim, generator=generator)
    actions = torch.randn(batch, steps, config.act_dim, generator=generator)
    elbo = ElboConfig()

    def step(iteration: int) -> None:
        out = model(obs, actions, generator=generator)
        elbo_loss, aux_loss, _ = objective(out, elbo, iteration)
        optimizer.zero_grad(set_to_none=True)
        backpropagate(model, elbo_loss, aux_loss)
        torch.nn.utils.clip_grad_norm_(model.parameters(), elbo.grad_clip)
        optimizer.step()

    step(0)  # warm-up
    start = time.perf_counter()
    for i in range(repeats):
        step(i + 1)
    return batch * steps * repeats / (time.perf_counter() - start)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--threads", type=int, default=1, help="torch threads (the learner's default is 1)")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    config = ModelConfig(obs_dim=17, act_dim=6)  # HalfCheetah-v5 state and action sizes
    batch, steps, repeats = (8, 50, 3) if args.quick else (32, 250, 5)
    seed = 0
    results = {}
    for kind in ("recurrent-decoder", "latent", "recurrent-policy"):
        rate = steps_per_second(kind, config, batch, steps, repeats, seed)
        results[kind] = rate
        print(f"[train_speed] {kind}: {rate:,.0f} timesteps/s", file=sys.stderr, flush=True)
    ratio = results["recurrent-decoder"] / results["latent"]
    flops = {kind: matmul_weights(kind, config) for kind in results}
    flop_ratio = flops["latent"] / flops["recurrent-decoder"]
    # Forward: one product per weight; backward: two (input and weight gradients); the cut's
    # second channel: one more with each loop weight.
    flop_ratio_cut = (3 * flops["latent"] + loop_weights(config)) / (3 * flops["recurrent-decoder"])
    print(f"[train_speed] latent / recurrent-decoder: {ratio:.2f}x slower; {flop_ratio:.2f}x the multiply-adds "
          f"per timestep ({flop_ratio_cut:.2f}x with the cut's second channel)", file=sys.stderr, flush=True)
    emit({
        "bench": "train_speed", "quick": args.quick, "seed": seed,
        "timesteps_per_s": results, "baseline": "recurrent-decoder (fused nn.LSTM), same sizes and batch",
        "slowdown_latent_vs_baseline": ratio, "target_slowdown": 2.0,
        "matmul_weights_per_timestep": flops, "flop_ratio_latent_vs_baseline": flop_ratio,
        "time_per_flop_vs_baseline": ratio / flop_ratio, "flop_ratio_with_cut": flop_ratio_cut,
        "time_per_flop_with_cut_vs_baseline": ratio / flop_ratio_cut,
        "sizes": config.to_dict(), "batch": batch, "steps": steps, "repeats": repeats, "threads": args.threads,
        "command": command(), "machine": machine(), "date": now_iso(),
    })


if __name__ == "__main__":
    main()
