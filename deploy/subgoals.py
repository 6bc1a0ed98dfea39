"""Subgoal detection on BabyAI (paper, section 4.3 and appendix), as a figure and as a number.

``zforce trace CHECKPOINT --subgoals EXPERT --episodes N --out trace.png`` plays N test
episodes of ``zforce/BabyAI-UnlockPickup-v0`` with the expert (sampling its actions, as the
imitation dataset was collected), reads the subgoals from the environment's own state at
every step (common/babyai.subgoals: key in view, key picked up, door open, box in view), and
scores each episode under the trained latent model: the auxiliary cost -log p(b_t | z_t) per
step, z_t from the posterior. The PNG shows the first episode's cost with the events marked.

The number (beyond the paper): an *event* is a step t at which a subgoal flag turns on (o_t is
the first observation with it), a *sharp drop* a one-step decrease of the cost, aux[s] -
aux[s + 1], in the top ``SHARP_QUANTILE`` of that episode's one-step changes. The statistic is
the share of events followed within ``window`` steps by a sharp drop; the same share at
random steps, drawn uniformly and independently within each episode (as many as it has
events), gives its null distribution (a permutation test; ``p_value`` the share of draws at or
above the observed share). If the paper's reading holds -- the model becomes sharply more
certain about the future when a subgoal comes into sight -- the share at events is above the
null's and ``p_value`` is small.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np

SHARP_QUANTILE = 0.9
WINDOW = 3
DRAWS = 2000


@dataclasses.dataclass
class TracedEpisode:
    obs: np.ndarray            # (T+1, 7, 7, 3) float32
    actions: np.ndarray        # (T,) int64
    rewards: np.ndarray        # (T,)
    flags: list[dict]          # T+1 dicts of the subgoal flags, flags[t] with o_t
    aux: np.ndarray | None = None  # (T,) the auxiliary cost of z_1..z_T

    def events(self) -> list[tuple[int, str]]:
        """(t, name) for each flag that turns on at o_t, t >= 1 (the cost index is t - 1)."""
        out = []
        for t in range(1, len(self.flags)):
            for name, on in self.flags[t].items():
                if on and not self.flags[t - 1][name]:
                    out.append((t, name))
        return out


def play(expert: str, episodes: int, seed: int, room_size: int | None = None) -> list[TracedEpisode]:
    """``episodes`` episodes of the expert in the BabyAI env, with the subgoal flags per step."""
    import gymnasium as gym
    import torch

    from zforce.actors.behaviours.policy import PolicyBehaviour
    from zforce.common import babyai

    behaviour = PolicyBehaviour.from_checkpoint(expert, "cpu", seed, deterministic=False)
    env = gym.make(babyai.ENV_ID, **({"room_size": room_size} if room_size else {}))
    traced = []
    torch.manual_seed(seed)
    for index in range(episodes):
        obs, _ = env.reset(seed=seed + index)
        observations, actions, rewards, flags = [obs], [], [], [babyai.subgoals(env)]
        while True:
            action, _ = behaviour.act(obs[None].astype(np.float32))
            obs, reward, terminated, truncated, _ = env.step(int(action[0]))
            observations.append(obs)
            actions.append(int(action[0]))
            rewards.append(reward)
            flags.append(babyai.subgoals(env))
            if terminated or truncated:
                break
        traced.append(TracedEpisode(np.stack(observations).astype(np.float32), np.array(actions, np.int64),
                                    np.array(rewards, np.float32), flags))
    env.close()
    return traced


def score(model, episodes: list[TracedEpisode], seed: int = 0) -> None:
    """Fill each episode's ``aux`` under a trained latent model (NormalisedModel)."""
    import torch

    generator = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for episode in episodes:
            out = model(torch.from_numpy(episode.obs)[None], torch.from_numpy(episode.actions)[None],
                        generator=generator)
            episode.aux = out.aux_nll[0].numpy().astype(np.float64)


def sharp_drops(aux: np.ndarray, quantile: float = SHARP_QUANTILE) -> np.ndarray:
    """(T,) bool: step s (a cost index) is followed by a sharp drop, aux[s] - aux[s+1] in the top
    ``1 - quantile`` of the episode's one-step decreases (and > 0)."""
    drops = aux[:-1] - aux[1:]
    out = np.zeros(len(aux), bool)
    if len(drops) == 0:
        return out
    threshold = max(np.quantile(drops, quantile), 0.0)
    out[:-1] = drops > threshold
    return out


def followed_by_drop(sharp: np.ndarray, steps: np.ndarray, window: int) -> np.ndarray:
    """For each cost index in ``steps``: whether a sharp drop starts within [s, s + window)."""
    cumulative = np.concatenate([[0], np.cumsum(sharp)])
    ends = np.minimum(steps + window, len(sharp))
    return cumulative[ends] > cumulative[steps]


def statistic(episodes: list[TracedEpisode], window: int = WINDOW, draws: int = DRAWS, seed: int = 0,
              quantile: float = SHARP_QUANTILE) -> dict:
    """The share of subgoal events followed by a sharp drop of the auxiliary cost, against
    the same share at random steps (see the module docstring); by event kind too."""
    rng = np.random.default_rng(seed)
    hits, kinds, null_parts = [], {}, []
    for episode in episodes:
        if episode.aux is None or len(episode.aux) < 2:
            continue
        sharp = sharp_drops(episode.aux, quantile)
        events = [(t - 1, name) for t, name in episode.events() if t - 1 < len(episode.aux) - 1]
        if not events:
            continue
        steps = np.array([s for s, _ in events])
        hit = followed_by_drop(sharp, steps, window)
        hits.extend(hit.tolist())
        for (_, name), h in zip(events, hit):
            kinds.setdefault(name, []).append(bool(h))
        random_steps = rng.integers(0, len(episode.aux) - 1, size=(draws, len(steps)))
        null_parts.append(followed_by_drop(sharp, random_steps.ravel(), window).reshape(draws, len(steps)))
    if not hits:
        return {"events": 0, "episodes": len(episodes)}
    observed = float(np.mean(hits))
    null = np.concatenate(null_parts, axis=1).mean(1)
    return {"episodes": len(episodes), "events": len(hits), "window": window, "sharp_quantile": quantile,
            "share_at_events": observed, "share_at_random_steps": float(null.mean()),
            "p_value": float((np.sum(null >= observed) + 1) / (draws + 1)),
            "by_event": {name: {"events": len(v), "share": float(np.mean(v))} for name, v in sorted(kinds.items())}}


def plot(episode: TracedEpisode, out: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    colours = {"key_in_view": "tab:orange", "key_picked": "tab:red", "door_open": "tab:green",
               "target_in_view": "tab:purple"}
    figure, axis = plt.subplots(figsize=(9, 3.6))
    steps = np.arange(1, len(episode.aux) + 1)
    axis.plot(steps, episode.aux, color="tab:blue", label="aux cost -log p(b_t | z_t)")
    seen = set()
    for t, name in episode.events():
        axis.axvline(t, color=colours.get(name, "grey"), linestyle="--", alpha=0.8,
                     label=name.replace("_", " ") if name not in seen else None)
        seen.add(name)
    axis.set_xlabel("step t")
    axis.set_ylabel("aux cost")
    axis.set_title(title)
    axis.grid(alpha=0.3)
    axis.legend(fontsize=8, loc="upper right")
    figure.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(out, dpi=110)
    plt.close(figure)


def trace_subgoals(checkpoint: str, expert: str, episodes: int, out: Path, seed: int = 0,
                   room_size: int | None = None) -> dict:
    """The CLI's ``trace --subgoals``: play, score, plot the first episode, the statistic; the
    result also goes to ``out`` with the suffix ``.json``."""
    from zforce.common.imitation import NormalisedModel
    from zforce.common.weights import load_checkpoint

    meta, states = load_checkpoint(Path(checkpoint), "model")
    model = NormalisedModel.from_config(meta["model_config"])
    model.load_state_dict(states["model"])
    model.eval()
    if model.config.kind != "latent":
        raise SystemExit(f"{checkpoint} is a {model.config.kind} model: only the latent model has an auxiliary cost")
    if model.config.obs != "grid":
        raise SystemExit(f"{checkpoint} was trained on {model.config.obs} observations, not BabyAI's grid view")
    traced = play(expert, episodes, seed, room_size)
    score(model, traced, seed)
    out = Path(out)
    plot(traced[0], out, f"BabyAI episode 0 (seed {seed}) under model v{meta['version']}")
    result = {"checkpoint_version": meta["version"], "expert": str(expert), "seed": seed,
              **statistic(traced, seed=seed)}
    out.with_suffix(".json").write_text(json.dumps(result, indent=1) + "\n")
    return result
