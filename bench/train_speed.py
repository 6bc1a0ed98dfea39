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

bf16 (issue 9): ``latent-bf16`` and ``recurrent-decoder-bf16`` are the same steps with forward
and objective under ``precision_context("bfloat16")`` (learner/elbo.py: autocast; the weights,
their gradients and Adam's state stay fp32; on CPUs with AMX the bf16 products run on its
tiles); ``bf16_speedup_vs_fp32`` is each model's fp32 step time over its bf16 one, measured in
the same run. So that the speedup is shown not to cost learning, ``learning`` trains the latent
model from the same seed for a fixed number of steps in each precision on a fixed synthetic
dataset (a stable linear system driven by a noisy tanh policy, HalfCheetah's shapes) and
reports the test loss of each, evaluated in fp32 on held-out episodes. On a CPU without native
bf16 (common/precision.py) the bf16 rows are skipped and ``bf16_rows`` says why (``--force-bf16``
times them anyway).

The models take turns step by step and each rate comes from the median step, so that a slow
spell of a shared machine hits them all alike. ``latent-autograd-loop`` is the straightforward
version of the same maths (a per-step autograd loop, the cut as a second backward pass).

    python bench/train_speed.py                  # B=32, T=250 (the paper's chunk), the presets' sizes
    python bench/train_speed.py --sizes authors  # the authors' HalfCheetah sizes (512/512/256/256)
    python bench/train_speed.py --quick
    python bench/train_speed.py --learn-steps 0     # timing only
"""

from __future__ import annotations

import argparse
import itertools
import statistics
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from _common import bf16_rows, command, cpu_flags, emit, machine, now_iso  # noqa: E402
from zforce.common.model import ModelConfig, build_model  # noqa: E402
from zforce.common.config import ElboConfig  # noqa: E402
from zforce.learner.elbo import backpropagate, objective, precision_context  # noqa: E402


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

    def __init__(self, kind: str, config: ModelConfig, batch: int, steps: int, seed: int, fused: bool = True,
                 precision: str = "float32"):
        torch.manual_seed(seed)
        self.precision = precision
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
        with precision_context(self.precision):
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


def synthetic_episodes(count: int, steps: int, obs_dim: int, act_dim: int, seed: int):
    """A fixed, learnable dataset: x_{t+1} = A x_t + B a_t + noise with A a rotation scaled
    to 0.97 (stable, oscillating), a_t = tanh(K x_t) + noise; the system from seed 0 always,
    the episodes' starts and noise from ``seed``. Returns obs (N, T+1, obs_dim), actions (N, T, act_dim)."""
    system = torch.Generator().manual_seed(0)
    a_matrix = 0.97 * torch.linalg.qr(torch.randn(obs_dim, obs_dim, generator=system))[0]
    b_matrix = 0.3 * torch.randn(obs_dim, act_dim, generator=system)
    k_matrix = 0.5 * torch.randn(act_dim, obs_dim, generator=system)
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(count, obs_dim, generator=g)
    obs, actions = [x], []
    for _ in range(steps):
        a = torch.tanh(x @ k_matrix.T) + 0.1 * torch.randn(count, act_dim, generator=g)
        x = x @ a_matrix.T + a @ b_matrix.T + 0.05 * torch.randn(count, obs_dim, generator=g)
        obs.append(x)
        actions.append(a)
    return torch.stack(obs, 1), torch.stack(actions, 1)


def test_loss(model: torch.nn.Module, obs: torch.Tensor, actions: torch.Tensor, elbo: ElboConfig, iteration: int) -> dict:
    """The objective on held-out episodes, in fp32, with a fixed noise draw: per-step values."""
    with torch.no_grad():
        out = model(obs, actions, generator=torch.Generator().manual_seed(1))
        _, _, metrics = objective(out, elbo, iteration)
    return {"loss_per_step": metrics["loss/total"] / actions.shape[1],
            "neg_elbo_per_step": metrics["loss/neg_elbo_per_step"],
            "obs_nll": metrics["loss/obs_nll"], "act_nll": metrics["loss/act_nll"], "kl": metrics["loss/kl"]}


def learning(config: ModelConfig, precisions: tuple[str, ...], iterations: int, batch: int, steps: int,
             seeds: int) -> dict:
    """Train the latent model ``iterations`` steps from each seed in each precision on the same
    fixed dataset and, per seed, the same batches; the test loss of each (evaluated in fp32)
    and its wall-clock. The spread over seeds is the yardstick for the gap between precisions."""
    train = synthetic_episodes(256, steps, config.obs_dim, config.act_dim, seed=1)
    test = synthetic_episodes(64, steps, config.obs_dim, config.act_dim, seed=2)
    elbo = ElboConfig()
    result = {precision: {"per_seed": []} for precision in precisions}
    for seed, precision in itertools.product(range(seeds), precisions):
        trainer = Trainer("latent", config, batch, steps, seed, precision=precision)
        optimizer = torch.optim.Adam(trainer.model.parameters(), lr=elbo.lr, fused=True)
        trainer.optimizer = optimizer
        picks = torch.Generator().manual_seed(seed)
        initial = test_loss(trainer.model, *test, elbo, 0)
        start = time.perf_counter()
        for _ in range(iterations):
            rows = torch.randint(0, train[0].shape[0], (batch,), generator=picks)
            trainer.obs, trainer.actions = train[0][rows], train[1][rows]
            trainer.step()
        run = {"seed": seed, "test": test_loss(trainer.model, *test, elbo, iterations),
               "test_at_start": initial, "train_seconds": time.perf_counter() - start}
        result[precision]["per_seed"].append(run)
        print(f"[train_speed] learning {precision} seed {seed}: test loss per step {initial['loss_per_step']:.3f} -> "
              f"{run['test']['loss_per_step']:.3f} after {iterations} steps ({run['train_seconds']:.0f} s)",
              file=sys.stderr, flush=True)
    for precision in precisions:
        losses = [run["test"]["loss_per_step"] for run in result[precision]["per_seed"]]
        result[precision]["test_loss_per_step_mean"] = statistics.mean(losses)
        result[precision]["test_loss_per_step_spread"] = max(losses) - min(losses)
    return {"iterations": iterations, "batch": batch, "steps": steps, "lr": elbo.lr, "seeds": seeds,
            "dataset": "synthetic linear system (bench/train_speed.py: synthetic_episodes), 256 train / 64 test episodes",
            "evaluated_in": "float32", **result}


# Model sizes: this project's defaults (the presets'), and the authors' HalfCheetah model
# (../shared/REFERENCE.md: embedding 512, LSTM 512, z 256, MLP 256).
SIZES = {"default": {}, "authors": {"embed": 512, "hidden": 512, "latent": 256, "mlp": 256}}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--threads", type=int, default=1, help="torch threads (the learner's default is 1)")
    parser.add_argument("--sizes", choices=sorted(SIZES), default="default")
    parser.add_argument("--rounds", type=int, default=7, help="timed steps per model (median)")
    parser.add_argument("--learn-steps", type=int, default=200,
                        help="training steps of the fp32-vs-bf16 learning comparison (0: skip it)")
    parser.add_argument("--learn-seeds", type=int, default=2, help="seeds of the learning comparison")
    parser.add_argument("--force-bf16", action="store_true", help="bf16 rows on a CPU without native bf16 too")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    bf16 = bf16_rows("cpu", args.force_bf16)
    precisions = ("float32", "bfloat16") if bf16["run"] else ("float32",)
    amx_bf16 = "amx_bf16" in cpu_flags()
    config = ModelConfig(obs_dim=17, act_dim=6, **SIZES[args.sizes])  # HalfCheetah-v5 state/action
    batch, steps, rounds = (8, 50, 3) if args.quick else (32, 250, args.rounds)
    seed = 0
    trainers = {kind: Trainer(kind, config, batch, steps, seed)
                for kind in ("recurrent-decoder", "latent", "recurrent-policy")}
    # The straightforward version: the same maths as a per-step autograd loop, and the cut as a
    # second backward pass (LatentModel.forward(fused=False); learner/elbo.py: backpropagate).
    trainers["latent-autograd-loop"] = Trainer("latent", config, batch, steps, seed, fused=False)
    for kind in ("latent", "recurrent-decoder") if "bfloat16" in precisions else ():
        trainers[f"{kind}-bf16"] = Trainer(kind, config, batch, steps, seed, precision="bfloat16")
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
    bf16_speedup = ({kind: results[f"{kind}-bf16"] / results[kind] for kind in ("latent", "recurrent-decoder")}
                    if "bfloat16" in precisions else None)
    if bf16_speedup:
        print(f"[train_speed] bf16 / fp32: latent {bf16_speedup['latent']:.2f}x faster, recurrent-decoder "
              f"{bf16_speedup['recurrent-decoder']:.2f}x (amx_bf16: {amx_bf16})", file=sys.stderr, flush=True)
    learn_steps = 5 if args.quick else args.learn_steps
    learned = (learning(config, precisions, learn_steps, 16, 50 if args.quick else 100,
                        1 if args.quick else args.learn_seeds) if learn_steps else None)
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
        "bf16_speedup_vs_fp32": bf16_speedup, "amx_bf16": amx_bf16, "bf16_rows": bf16,
        "bf16": "torch.autocast bf16 around forward + objective (learner/elbo.py: precision_context); "
                "fp32 master weights, gradients and Adam state; the recurrence's cell state and the losses fp32",
        "learning": learned,
        "sizes": config.to_dict(), "batch": batch, "steps": steps, "rounds": rounds,
        "timing": "median step time, the models taking turns step by step", "threads": args.threads,
        "command": command(), "machine": machine(), "date": now_iso(),
    })


if __name__ == "__main__":
    main()
