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
gradient channel): ``flop_ratio_with_cut``. ``flop_ratio_floor_lstms_alone`` is the ratio the
recurrences impose even if every MLP head cost nothing in both models: the latent model has two
LSTMs (backward, and a forward cell that also takes z) where the baseline has one, so it is
2 + Z / (E + H), above 2 at any sizes with shared embedding and hidden widths.

The models take turns step by step and each rate comes from the median step, so that a slow
spell of a shared machine hits them all alike. ``latent-autograd-loop`` is the straightforward
version of the same maths (a per-step autograd loop, the cut as a second backward pass).

    python bench/train_speed.py                  # B=32, T=250 (the paper's chunk), the presets' sizes
    python bench/train_speed.py --sizes authors  # the authors' HalfCheetah sizes (512/512/256/256)
    python bench/train_speed.py --quick
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from _common import command, emit, machine, now_iso  # noqa: E402
from zforce.common.model import ModelConfig, build_model  # noqa: E402
from zforce.common.config import ElboConfig  # noqa: E402
from zforce.learner.elbo import backpropagate, objective  # noqa: E402


def matmul_weights(model: torch.nn.Module) -> int:
    """Entries of the weight matrices one timestep multiplies with (all of them, once)."""
    return sum(p.numel() for p in model.parameters() if p.dim() == 2)


def loop_weights(config: ModelConfig) -> int:
    """Entries of the weights the latent model's time loop multiplies with each step (the
    posterior's h part and output layer, the LSTM cell's recurrent and z parts)."""
    c = config
    return c.mlp * c.hidden + 2 * c.latent * c.mlp + 4 * c.hidden * c.hidden + 4 * c.hidden * c.latent


def recurrence_floor(config: ModelConfig) -> float:
    """The multiply-add ratio that the recurrences alone impose, whatever the MLP heads cost:
    the latent model's backward LSTM and forward cell (which also takes z) against the
    baseline's one LSTM, i.e. 2 + Z / (E + H) when embedding and hidden sizes are shared."""
    c = config
    lstm = 4 * c.hidden * (c.embed + c.hidden)
    return (lstm + 4 * c.hidden * (c.embed + c.latent + c.hidden)) / lstm


class Trainer:
    """One model, its optimiser and a fixed random batch; ``step()`` is one training step:
    forward + objective + backward (with the auxiliary cut) + clipping + Adam."""

    def __init__(self, kind: str, config: ModelConfig, batch: int, steps: int, seed: int, fused: bool = True):
        torch.manual_seed(seed)
        self.model = build_model(ModelConfig(**{**config.to_dict(), "kind": kind}))
        self.optimizer = torch.optim.Adam(self.model.parameters(), lr=1e-4, fused=True)
        self.generator = torch.Generator().manual_seed(seed)
        self.obs = torch.randn(batch, steps + 1, config.obs_dim, generator=self.generator)
        self.actions = torch.randn(batch, steps, config.act_dim, generator=self.generator)
        self.kwargs = {} if kind != "latent" else {"fused": fused}
        self.elbo = ElboConfig()
        self.iteration = 0
        self.timesteps = batch * steps

    def step(self) -> float:
        """Seconds for one training step."""
        start = time.perf_counter()
        out = self.model(self.obs, self.actions, generator=self.generator, **self.kwargs)
        elbo_loss, aux_loss, _ = objective(out, self.elbo, self.iteration)
        self.optimizer.zero_grad(set_to_none=True)
        backpropagate(self.model, elbo_loss, aux_loss)
        torch.nn.utils.clip_grad_norm_(self.model.parameters(), self.elbo.grad_clip)
        self.optimizer.step()
        self.iteration += 1
        return time.perf_counter() - start


def measure(trainers: dict[str, Trainer], rounds: int) -> dict[str, float]:
    """Timesteps/s of each trainer from the median of ``rounds`` steps, the trainers taking
    turns step by step so that a slow spell of a shared machine hits them all alike."""
    for trainer in trainers.values():
        trainer.step()  # warm-up
    times = {name: [] for name in trainers}
    for _ in range(rounds):
        for name, trainer in trainers.items():
            times[name].append(trainer.step())
    return {name: trainers[name].timesteps / statistics.median(t) for name, t in times.items()}


# Model sizes: this project's defaults (the presets'), and the authors' HalfCheetah model
# (../shared/REFERENCE.md: embedding 512, LSTM 512, z 256, MLP 256).
SIZES = {"default": {}, "authors": {"embed": 512, "hidden": 512, "latent": 256, "mlp": 256}}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--threads", type=int, default=1, help="torch threads (the learner's default is 1)")
    parser.add_argument("--sizes", choices=sorted(SIZES), default="default")
    parser.add_argument("--rounds", type=int, default=7, help="timed steps per model (median)")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    config = ModelConfig(obs_dim=17, act_dim=6, **SIZES[args.sizes])  # HalfCheetah-v5 state/action
    batch, steps, rounds = (8, 50, 3) if args.quick else (32, 250, args.rounds)
    seed = 0
    trainers = {kind: Trainer(kind, config, batch, steps, seed)
                for kind in ("recurrent-decoder", "latent", "recurrent-policy")}
    # The straightforward version: the same maths as a per-step autograd loop, and the cut as a
    # second backward pass (LatentModel.forward(fused=False); learner/elbo.py: backpropagate).
    trainers["latent-autograd-loop"] = Trainer("latent", config, batch, steps, seed, fused=False)
    results = measure(trainers, rounds)
    for name, rate in results.items():
        print(f"[train_speed] {name}: {rate:,.0f} timesteps/s", file=sys.stderr, flush=True)
    slowdown = {name: results["recurrent-decoder"] / rate for name, rate in results.items()}
    ratio = slowdown["latent"]
    flops = {kind: matmul_weights(trainers[kind].model) for kind in ("recurrent-decoder", "latent", "recurrent-policy")}
    flop_ratio = flops["latent"] / flops["recurrent-decoder"]
    # Forward: one product per weight; backward: two (input and weight gradients); the cut's
    # second channel: one more with each loop weight.
    flop_ratio_cut = (3 * flops["latent"] + loop_weights(config)) / (3 * flops["recurrent-decoder"])
    floor = recurrence_floor(config)
    print(f"[train_speed] latent / recurrent-decoder: {ratio:.2f}x slower (autograd loop: "
          f"{slowdown['latent-autograd-loop']:.2f}x); {flop_ratio:.2f}x the multiply-adds per timestep "
          f"({flop_ratio_cut:.2f}x with the cut's second channel; {floor:.3f}x from the LSTMs alone)",
          file=sys.stderr, flush=True)
    emit({
        "bench": "train_speed", "quick": args.quick, "seed": seed, "sizes_name": args.sizes,
        "timesteps_per_s": results, "slowdown_vs_baseline": slowdown,
        "baseline": "recurrent-decoder (fused nn.LSTM), same sizes and batch",
        "slowdown_latent_vs_baseline": ratio, "target_slowdown": 2.0,
        "matmul_weights_per_timestep": flops, "flop_ratio_latent_vs_baseline": flop_ratio,
        "time_per_flop_vs_baseline": ratio / flop_ratio, "flop_ratio_with_cut": flop_ratio_cut,
        "time_per_flop_with_cut_vs_baseline": ratio / flop_ratio_cut,
        "flop_ratio_floor_lstms_alone": floor,
        "sizes": config.to_dict(), "batch": batch, "steps": steps, "rounds": rounds,
        "timing": "median step time, the models taking turns step by step", "threads": args.threads,
        "command": command(), "machine": machine(), "date": now_iso(),
    })


if __name__ == "__main__":
    main()
