"""CarRacing long-horizon likelihood (paper, section 4.4): the latent model against the recurrent
decoder, trained on the same 1000-step episodes of 64x64 frames, tested on held-out ones.

Both models train in one process (no bus: this measures the models, not the system) exactly as
the imitation learner trains them (learner/elbo.py: train_on_sequences): batches of whole
episodes cut into chunks of ``--chunk`` steps (250: four per episode), the forward state
carried across chunks, detached, one optimiser step per chunk; same sizes, same batches (one
numpy stream per model, same seed), same budget of ``--iterations`` optimiser steps, the
paper's CarRacing settings (lr 1e-3, KL start 0.2, KL step 5e-4, aux weight 5e-4, clip 1.0).

The test NLL is per trajectory, summed over its steps and pixels (learner/evaluation.py:
trajectory_nll): -log p(o_{1:T}, a_{0:T-1} | o_0) under the same observation likelihood for
both models (a unit-variance Gaussian on frames scaled to [-0.5, 0.5], the constant included),
exact for the recurrent decoder, the ELBO's bound (one posterior sample) for the latent model;
the observation part alone is reported too. Lower is better.

    zforce collect --controller pursuit --env zforce/CarRacing-v0 --episodes 40 --obs pixels \\
        --envs-per-actor 1 --out data/carracing-40.mcap
    python bench/carracing_nll.py --data data/carracing-40.mcap --test-episodes 8 --iterations 120 \\
        --save runs/carracing-nll --out bench/results/carracing_nll.json
    python bench/carracing_nll.py --data ... --device cuda --iterations 4000 --batch 20   # the paper's scale

``--save DIR`` keeps both models as checkpoints (DIR/latent, DIR/recurrent-decoder) for
``zforce rollout``.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "bench"))

from _common import command, emit, machine, now_iso, progress  # noqa: E402
from zforce.common.config import ElboConfig, ModelSizes  # noqa: E402
from zforce.common.imitation import Dataset, NormalisedModel, load_dataset_paths  # noqa: E402
from zforce.common.model import ModelConfig  # noqa: E402
from zforce.learner.elbo import precision_context, train_on_sequences  # noqa: E402
from zforce.learner.evaluation import trajectory_nll  # noqa: E402
from zforce.learner.imitation import save_training  # noqa: E402

KINDS = ("latent", "recurrent-decoder")
PAPER = {"latent": -526.0, "recurrent-decoder": -352.8, "test_trajectories": 1000, "train_trajectories": 10000}


def train_and_test(kind: str, train: Dataset, test: Dataset, sizes: ModelSizes, elbo: ElboConfig, args,
                   save: Path | None) -> dict:
    torch.manual_seed(args.seed)
    device = torch.device(args.device)
    config = ModelConfig.from_sizes(sizes, **train.model_obs(), act_dim=train.episodes[0].actions.shape[1], kind=kind)
    model = NormalisedModel(config).to(device)
    model.set_statistics(train.statistics())
    optimizer = torch.optim.Adam(model.parameters(), lr=elbo.lr)
    rng = np.random.default_rng(args.seed)
    generator = torch.Generator(device=device).manual_seed(args.seed)
    iteration, started, history = 0, time.monotonic(), []
    while iteration < args.iterations:
        obs, actions, mask = (t.to(device) for t in train.batch(args.batch, rng))
        with precision_context(args.precision, device):  # the update's matmuls and convs (weights stay fp32)
            iteration, chunks = train_on_sequences(model, optimizer, obs, actions, elbo, iteration, mask, generator)
        history.append(float(np.mean([c["loss/obs_nll"] for c in chunks])))
        if len(history) % 5 == 0:
            progress(f"{kind}: iteration {iteration}/{args.iterations}, train obs NLL per step {history[-1]:.1f}, "
                     f"{time.monotonic() - started:.0f} s")
    train_s = time.monotonic() - started
    nll = trajectory_nll(model, test, elbo.chunk_length, seed=args.seed)
    if save is not None:
        save_training(save / kind, 1, iteration, model, optimizer, rng, generator,
                      {"bench": "carracing_nll", "kind": kind})
    steps = float(np.mean([e.actions.shape[0] for e in test.episodes]))
    return {"kind": kind, "iterations": iteration, "train_s": round(train_s, 1),
            "params": sum(p.numel() for p in model.parameters()),
            "test_nll_per_trajectory": float(nll["nll"].mean()),
            "test_nll_per_trajectory_std": float(nll["nll"].std()),
            "test_obs_nll_per_trajectory": float(nll["obs"].mean()),
            "test_act_nll_per_trajectory": float(nll["act"].mean()),
            "test_kl_per_trajectory": float(nll["kl"].mean()),
            "test_nll_per_step": float(nll["nll"].mean() / steps),
            "test_nll_trajectories": [round(v, 1) for v in nll["nll"].tolist()],
            "test_obs_nll_trajectories": [round(v, 1) for v in nll["obs"].tolist()],
            "final_train_obs_nll_per_step": history[-1]}


def paired(latent: list[float], decoder: list[float]) -> dict:
    """Latent minus decoder per test trajectory: mean, sample std, and on how many the latent is lower."""
    difference = np.array(latent) - np.array(decoder)
    return {"mean": float(difference.mean()), "std": float(difference.std(ddof=1)) if len(difference) > 1 else 0.0,
            "latent_lower_on": int((difference < 0).sum()), "trajectories": len(difference)}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", required=True, help="a CarRacing pixel dataset (zforce collect ... --obs pixels)")
    parser.add_argument("--test-episodes", type=int, default=8, help="held-out trajectories (default 8)")
    parser.add_argument("--max-episodes", type=int, default=0, help="use at most this many episodes (0: all)")
    parser.add_argument("--iterations", type=int, default=120, help="optimiser steps per model (4 per batch of "
                                                                     "1000-step episodes at --chunk 250)")
    parser.add_argument("--batch", type=int, default=4, help="episodes per batch (paper: 20)")
    parser.add_argument("--chunk", type=int, default=250)
    parser.add_argument("--embed", type=int, default=256)
    parser.add_argument("--hidden", type=int, default=256)
    parser.add_argument("--latent", type=int, default=64)
    parser.add_argument("--mlp", type=int, default=256)
    parser.add_argument("--conv", default="32,64,128,256", help="conv channels (paper: 32,64,128,256)")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--precision", default="float32", choices=["float32", "bfloat16"],
                        help="the training update's autocast precision (the test NLL is computed in fp32)")
    parser.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--save", type=Path, help="keep both models' checkpoints here (for zforce rollout)")
    parser.add_argument("--out", type=Path, help="also write the JSON result here")
    args = parser.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    dataset = Dataset.from_log(load_dataset_paths(args.data), args.max_episodes)
    if not dataset.pixels:
        raise SystemExit(f"{args.data}: state vectors; this benchmark needs frames (collect with --obs pixels)")
    if not 1 <= args.test_episodes < len(dataset.episodes):
        raise SystemExit(f"--test-episodes {args.test_episodes}: the dataset has {len(dataset.episodes)} episodes")
    order = np.random.default_rng(args.seed).permutation(len(dataset.episodes))
    test = Dataset([dataset.episodes[i] for i in order[: args.test_episodes]], dataset.env_id)
    train = Dataset([dataset.episodes[i] for i in order[args.test_episodes:]], dataset.env_id)
    sizes = ModelSizes(embed=args.embed, hidden=args.hidden, latent=args.latent, mlp=args.mlp,
                       conv_channels=[int(c) for c in args.conv.split(",")])
    elbo = ElboConfig(lr=1e-3, kl_start=0.2, kl_step=5e-4, aux_weight=5e-4, grad_clip=1.0, chunk_length=args.chunk)
    started = time.monotonic()
    results = {kind: train_and_test(kind, train, test, sizes, elbo, args, args.save) for kind in KINDS}
    latent, decoder = results["latent"], results["recurrent-decoder"]
    result = {
        "bench": "carracing_nll", "date": now_iso(), "command": command(), "machine": machine(),
        "env": dataset.env_id, "device": args.device, "precision": args.precision,
        "dataset": {"train_trajectories": len(train.episodes), "test_trajectories": len(test.episodes),
                    "train_steps": train.steps, "test_steps": test.steps, "frame": list(dataset.episodes[0].obs.shape[1:])},
        "budget": {"iterations": args.iterations, "batch": args.batch, "chunk": args.chunk,
                   "episodes_seen": args.iterations * args.batch // max(1, -(-train.episodes[0].actions.shape[0] // args.chunk))},
        "sizes": {"embed": args.embed, "hidden": args.hidden, "latent": args.latent, "mlp": args.mlp,
                  "conv_channels": sizes.conv_channels},
        "elbo": {"lr": elbo.lr, "kl_start": elbo.kl_start, "kl_step": elbo.kl_step, "aux_weight": elbo.aux_weight,
                 "grad_clip": elbo.grad_clip},
        "results": results,
        # Negative: the latent model's bound is below the recurrent decoder's exact NLL (the paper's ordering).
        "latent_minus_decoder_nll": latent["test_nll_per_trajectory"] - decoder["test_nll_per_trajectory"],
        "latent_minus_decoder_obs_nll": latent["test_obs_nll_per_trajectory"] - decoder["test_obs_nll_per_trajectory"],
        # The same test trajectories under both models: the difference per trajectory.
        "paired": {key: paired(latent[f"test_{key}_trajectories"], decoder[f"test_{key}_trajectories"])
                   for key in ("nll", "obs_nll")},
        "paper": PAPER, "wall_s": round(time.monotonic() - started, 1),
    }
    emit(result, args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
