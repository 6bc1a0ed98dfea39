"""``zforce plot RUN [RUN ...] --out curves.png``: learning curves from run logs, to PNG.

Everything is read from what went over the bus into the MCAP log:
- test return (episode summaries) against training iteration: each episode is stamped with the
  weights version that played it, and the recorded weights messages map a version to the
  iteration it was published at (imitation runs), or to the update count (PPO runs);
- the learner's losses from its stats messages (imitation: NLL of observations and actions, KL,
  auxiliary cost, test negative ELBO; PPO: policy and value losses).
Several runs are overlaid (e.g. the three imitation methods), labelled by ``learner.method``.
"""

from __future__ import annotations

import collections
from pathlib import Path

import msgpack
import numpy as np

from zforce.common.recording import read_log

LOSS_KEYS = {
    "imitation": ["loss/obs_nll", "loss/act_nll", "loss/kl", "loss/aux_nll", "test/neg_elbo_per_step"],
    "ppo": ["loss/policy", "loss/value", "loss/entropy", "ppo/approx_kl"],
    "mbrl": ["loss/neg_elbo_per_step", "loss/obs_nll", "loss/kl", "loss/aux_nll"],
}
# What MPC actors report about their plans (actors/behaviours/mpc.py), plotted against time.
PLAN_KEYS = ("mpc/segment_predicted_return", "mpc/segment_real_return", "mpc/plan_ms_p50")


def curves(path) -> dict:
    """Returns and losses of one run, as plain lists (also used by bench/imitation.py)."""
    reader = read_log(path)
    config = reader.config or {}
    version_to_iteration: dict[int, int] = {}
    returns = collections.defaultdict(list)
    losses = collections.defaultdict(list)
    by_behaviour = collections.defaultdict(list)   # behaviour -> [(seconds into the run, return)]
    planning = collections.defaultdict(list)       # PLAN_KEYS -> [(seconds, value)]
    first_ns = None
    for message in reader:
        first_ns = message.log_time_ns if first_ns is None else first_ns
        seconds = (message.log_time_ns - first_ns) / 1e9
        segment = message.key.split("/")[2] if message.key.count("/") >= 2 else ""
        if segment not in ("weights", "episodes", "stats"):
            continue
        try:
            body = msgpack.unpackb(message.payload, raw=False)
        except Exception:
            continue
        if segment == "weights" and body.get("kind") == "weights":
            iteration = body.get("config", {}).get("iteration")
            version_to_iteration[body["version"]] = body["version"] if iteration is None else iteration
        elif segment == "episodes" and body.get("kind") == "episode":
            returns[body["policy_version"]].append(body["episode_return"])
            by_behaviour[str(body.get("behaviour"))].append((seconds, body["episode_return"]))
        elif segment == "stats" and body.get("role") == "actor":
            for key in PLAN_KEYS:
                value = body.get("metrics", {}).get(key)
                if isinstance(value, (int, float)) and np.isfinite(value):
                    planning[key].append((seconds, value))
        elif segment == "stats" and body.get("role") == "learner":
            metrics = body.get("metrics", {})
            x = metrics.get("learner/iteration", metrics.get("learner/updates"))
            for key, value in metrics.items():
                if (key.startswith(("loss/", "test/", "ppo/")) and isinstance(value, (int, float))
                        and x is not None and np.isfinite(value)):
                    losses[key].append((x, value))
    method = config.get("learner", {}).get("method", "ppo")
    points = sorted((version_to_iteration.get(v, v), float(np.mean(r)), float(np.std(r)), len(r))
                    for v, r in returns.items())
    return {"label": method, "method": method, "env": config.get("env", {}).get("id", "?"),
            "returns": points, "losses": {k: sorted(set(v)) for k, v in losses.items()},
            "returns_by_behaviour": dict(by_behaviour), "planning": dict(planning),
            "truncated": reader.truncated}


def plot(paths: list[str], out: Path, labels: list[str] | None = None) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    runs = [curves(p) for p in paths]
    for run, label in zip(runs, labels or []):
        run["label"] = label
    if any(r["method"] == "mbrl" for r in runs):
        return _plot_mbrl(runs, out, plt)
    kind = "ppo" if all(r["method"] == "ppo" for r in runs) else "imitation"
    keys = [k for k in LOSS_KEYS[kind] if any(k in r["losses"] for r in runs)]
    columns = 1 + len(keys)
    figure, axes = plt.subplots(1, columns, figsize=(4.2 * columns, 3.4), squeeze=False)
    axes = axes[0]
    for run in runs:
        if run["returns"]:
            x, mean, std, _ = map(np.array, zip(*run["returns"]))
            axes[0].plot(x, mean, label=run["label"])
            axes[0].fill_between(x, mean - std, mean + std, alpha=0.2)
        for axis, key in zip(axes[1:], keys):
            if run["losses"].get(key):
                x, y = zip(*run["losses"][key])
                axis.plot(x, y, label=run["label"])
    axes[0].set_title(f"test return ({runs[0]['env']})")
    axes[0].set_xlabel("iteration" if kind == "imitation" else "update")
    for axis, key in zip(axes[1:], keys):
        axis.set_title(key)
        axis.set_xlabel("iteration" if kind == "imitation" else "update")
    for axis in axes:
        axis.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    figure.tight_layout()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(out, dpi=110)
    plt.close(figure)
    return out


def _plot_mbrl(runs: list[dict], out: Path, plt) -> Path:
    """Model-based runs, against seconds into the run: the episode return of each behaviour
    (mpc, explore), the model's losses, the plans' predicted against real return of each
    executed segment (the model's honesty) and the plan latency."""
    keys = [k for k in LOSS_KEYS["mbrl"] if any(k in r["losses"] for r in runs)]
    columns = 3 + len(keys)
    figure, axes = plt.subplots(1, columns, figsize=(4.2 * columns, 3.4), squeeze=False)
    axes = axes[0]
    for run in runs:
        for behaviour, points in sorted(run["returns_by_behaviour"].items()):
            x, y = zip(*points)
            axes[0].plot(x, y, ".", markersize=3, label=f"{run['label']} {behaviour}")
        for axis, key in zip(axes[1:], keys):
            if run["losses"].get(key):
                x, y = zip(*run["losses"][key])
                axis.plot(x, y, label=run["label"])
        for key, style in (("mpc/segment_predicted_return", "--"), ("mpc/segment_real_return", "-")):
            if run["planning"].get(key):
                x, y = zip(*run["planning"][key])
                axes[-2].plot(x, y, style, label=f"{run['label']} {key.split('_')[1]}")
        if run["planning"].get("mpc/plan_ms_p50"):
            x, y = zip(*run["planning"]["mpc/plan_ms_p50"])
            axes[-1].plot(x, y, label=run["label"])
    axes[0].set_title(f"episode return by behaviour ({runs[0]['env']})")
    for axis, key in zip(axes[1:], keys):
        axis.set_title(key)
        axis.set_xlabel("model update")
    axes[-2].set_title("plan: predicted vs real segment return")
    axes[-1].set_title("plan latency p50 (ms)")
    for axis in (axes[0], axes[-2], axes[-1]):
        axis.set_xlabel("seconds")
    for axis in axes:
        axis.grid(alpha=0.3)
    axes[0].legend(fontsize=7)
    axes[-2].legend(fontsize=7)
    figure.tight_layout()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(out, dpi=110)
    plt.close(figure)
    return out


def trace(checkpoint: str, data: str, episode: int, out: Path) -> dict:
    """The subgoal signal (paper, appendix): the auxiliary cost -log p(b_t | z_t) at each step
    of one episode, under a trained latent model, beside the episode's reward."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import torch

    from zforce.common.imitation import Dataset, NormalisedModel
    from zforce.common.weights import load_checkpoint

    meta, states = load_checkpoint(Path(checkpoint), "model")
    model = NormalisedModel.from_config(meta["model_config"])
    model.load_state_dict(states["model"])
    model.eval()  # batch norm (pixel models) from its running statistics
    if model.model.config.kind != "latent":
        raise SystemExit(f"{checkpoint} is a {model.model.config.kind} model: only the latent model has an auxiliary cost")
    dataset = Dataset.from_log(data)
    if not 0 <= episode < len(dataset.episodes):
        raise SystemExit(f"--episode {episode}: the dataset has episodes 0..{len(dataset.episodes) - 1}")
    chosen = dataset.episodes[episode]
    with torch.no_grad():
        output = model(torch.from_numpy(chosen.obs)[None], torch.from_numpy(chosen.actions)[None],
                       generator=torch.Generator().manual_seed(0))
    aux = output.aux_nll[0].numpy()
    figure, (top, bottom) = plt.subplots(2, 1, figsize=(8, 4.5), sharex=True)
    top.plot(np.arange(1, len(aux) + 1), aux)
    top.set_ylabel("aux cost  -log p(b_t | z_t)")
    top.set_title(f"episode {episode} of {Path(data).name} under model v{meta['version']}")
    bottom.plot(np.arange(1, len(aux) + 1), chosen.rewards, color="tab:green")
    bottom.set_ylabel("reward")
    bottom.set_xlabel("step t")
    for axis in (top, bottom):
        axis.grid(alpha=0.3)
    figure.tight_layout()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(out, dpi=110)
    plt.close(figure)
    return {"steps": len(aux), "aux_cost": aux.tolist()}
