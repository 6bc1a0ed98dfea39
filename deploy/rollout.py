"""``zforce rollout CHECKPOINT --data DATA.mcap --steps 15 --out strip.png``: open-loop rollouts
of a trained pixel model as an image strip (paper, section 4.4, CarRacing).

The model (the latent model or the recurrent decoder) reads ``--context`` real frames
o_{s-C}..o_s of one recorded episode from a fresh state (teacher-forced: the latent model with
its posterior, as in training), then runs ``--steps`` steps open loop on the episode's real
actions: each predicted frame is the observation decoder's mean, fed back in place of the real
one (the model's ``imagine``, as learner/evaluation.py: open_loop_errors; the latent model's
z_t from its sequential prior). The strip's top row is the real o_{s+1}..o_{s+K}, the row below
the predicted ones, frame by frame, ``--scale`` times the frame size, with 2-pixel gaps.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from zforce.common.imitation import Dataset, NormalisedModel
from zforce.common.weights import CheckpointError, load_checkpoint

GAP = 2  # pixels between frames (white)


def load_model(checkpoint: str) -> tuple[NormalisedModel, dict]:
    """A trained imitation model from its checkpoint (.json or a checkpoints folder), in eval
    mode (batch norm from its running statistics), and the checkpoint's metadata."""
    try:
        meta, states = load_checkpoint(Path(checkpoint), "model")
    except (CheckpointError, FileNotFoundError) as exc:
        raise SystemExit(f"{checkpoint}: {exc}") from None
    model = NormalisedModel.from_config(meta["model_config"])
    model.load_state_dict(states["model"])
    return model.eval(), meta


@torch.no_grad()
def open_loop_frames(model: NormalisedModel, obs: np.ndarray, actions: np.ndarray, start: int, context: int,
                     steps: int, seed: int = 0) -> np.ndarray:
    """Predicted frames (steps, S, S, 3) uint8 for o_{start+1}..o_{start+steps} of one episode
    (obs (T+1, S, S, 3), actions (T, A)) after reading o_{start-context}..o_start."""
    generator = torch.Generator().manual_seed(seed)
    first = start - context
    frames = torch.from_numpy(obs[first: start + 1])[None]                     # (1, C+1, S, S, 3)
    real_actions = torch.from_numpy(actions[first: start + steps])[None]       # (1, C+K, A)
    if context > 0:
        state = model(frames, real_actions[:, :context], generator=generator).state
    else:
        state = model.start(frames[:, 0].float())
    inner = model.model
    predicted = []
    for k in range(steps):
        step = inner.imagine(state, action=model.normalise_actions(real_actions[:, context + k]), generator=generator)
        predicted.append(step.obs * model.obs_std + model.obs_mean)             # real units: [0, 255]
        state = step.recurrent
    return torch.cat(predicted).clamp(0, 255).round().to(torch.uint8).numpy()


def strip_image(rows: list[np.ndarray], scale: int = 1) -> np.ndarray:
    """Rows of frames, each (K, S, S, 3) uint8, as one (R (S scale + GAP) - GAP, K (S scale + GAP) - GAP, 3) image."""
    count, size = rows[0].shape[:2]
    cell = size * scale + GAP
    image = np.full((len(rows) * cell - GAP, count * cell - GAP, 3), 255, np.uint8)
    for r, frames in enumerate(rows):
        for k, frame in enumerate(frames):
            big = frame.repeat(scale, 0).repeat(scale, 1)
            image[r * cell: r * cell + size * scale, k * cell: k * cell + size * scale] = big
    return image


def rollout(checkpoint: str, data: str, out: Path, *, steps: int = 15, context: int = 5, start: int = 100,
            episode: int = 0, scale: int = 1, seed: int = 0) -> dict:
    model, meta = load_model(checkpoint)
    config = model.config
    if config.obs != "pixels":
        raise SystemExit(f"{checkpoint}: a model of state vectors; the strip shows frames (a pixel model)")
    if config.kind == "recurrent-policy":
        raise SystemExit(f"{checkpoint}: a recurrent-policy model predicts no frames (latent or recurrent-decoder)")
    if steps < 1 or context < 0 or scale < 1:
        raise SystemExit("--steps >= 1, --context >= 0, --scale >= 1")
    dataset = Dataset.from_log(data)
    if not 0 <= episode < len(dataset.episodes):
        raise SystemExit(f"--episode {episode}: the dataset has episodes 0..{len(dataset.episodes) - 1}")
    chosen = dataset.episodes[episode]
    length = chosen.actions.shape[0]
    if chosen.obs.shape[1:] != config.obs_shape:
        raise SystemExit(f"the dataset's frames are {chosen.obs.shape[1:]}, the model's {config.obs_shape}")
    if not context <= start <= length - steps:
        raise SystemExit(f"--start {start}: needs --context ({context}) <= start <= {length - steps} "
                         f"(episode {episode} has {length} steps, --steps {steps})")
    predicted = open_loop_frames(model, chosen.obs, chosen.actions, start, context, steps, seed)
    real = chosen.obs[start + 1: start + steps + 1]
    image = strip_image([real, predicted], scale)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    import matplotlib.image

    matplotlib.image.imsave(out, image)
    # The open-loop error in the units the model is trained in (frames / 255).
    mse = float(np.mean(((predicted.astype(np.float32) - real) / 255.0) ** 2))
    return {"kind": config.kind, "version": meta.get("version"), "steps": steps, "shape": list(image.shape), "mse": mse}
