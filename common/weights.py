"""Weights on the wire and on disk: safetensors bytes, a monotonic version, sha256, model config.

A checkpoint is the same thing on disk: ``<name>-v<version>.safetensors`` beside a JSON file with
the version, digest, model config, run config and whatever training state the learner keeps.
``published-<name>.json`` beside them holds the highest version a learner has put on the bus,
so that a learner resumed from an older checkpoint never reuses a version.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
from pathlib import Path

import torch
from safetensors.torch import load as st_load
from safetensors.torch import save as st_save

from zforce.common.files import atomic_write
from zforce.common.protocol import Weights

log = logging.getLogger(__name__)


def state_to_bytes(state: dict[str, torch.Tensor]) -> bytes:
    return st_save({k: v.detach().cpu().contiguous() for k, v in state.items()})


def bytes_to_state(data: bytes) -> dict[str, torch.Tensor]:
    return st_load(data)


def _training_only(module: torch.nn.Module) -> tuple[str, ...]:
    """The key prefixes of the children that a submodule names in its ``TRAINING_ONLY`` (the
    latent model's posterior and auxiliary model): what no actor runs."""
    return tuple(f"{path}.{child}." if path else f"{child}."
                 for path, sub in module.named_modules() for child in getattr(sub, "TRAINING_ONLY", ()))


def acting_state(module: torch.nn.Module) -> dict[str, torch.Tensor]:
    """The tensors an actor runs: ``module.state_dict()`` less the training-only ones."""
    skip = _training_only(module)
    return {key: value for key, value in module.state_dict().items() if not key.startswith(skip)}


def load_acting_state(module: torch.nn.Module, state: dict[str, torch.Tensor]) -> None:
    """Load what :func:`acting_state` gives into ``module``: every key but the training-only
    ones, which keep what they hold (nothing an actor runs reads them)."""
    wrong = sorted(set(state) ^ set(acting_state(module)))
    if wrong:
        raise ValueError(f"not the acting state: {wrong[:3]} (of {len(wrong)}) unexpected or missing")
    module.load_state_dict(state, strict=False)


def to_message(name: str, version: int, module: torch.nn.Module, model_config: dict) -> Weights:
    """``module``'s weights as a message: its acting state (:func:`acting_state`; a checkpoint
    holds the whole of it)."""
    data = state_to_bytes(acting_state(module))
    return Weights(name=name, version=version, sha256=hashlib.sha256(data).hexdigest(), data=data,
                   config=model_config)


def _atomic_write(path: Path, data: bytes) -> None:
    # A unique temporary name per write (common/files.py): two writers never share one.
    atomic_write(path, data)


def save_checkpoint(directory: Path, name: str, version: int, states: dict[str, dict[str, torch.Tensor]],
                    metadata: dict, keep: int = 3) -> Path:
    """Write ``states`` (e.g. {"policy": ..., "optimizer": ...}) flattened into one safetensors file.

    Keys are ``<state>/<param>``. The JSON beside it is written last, so a checkpoint whose JSON
    exists is complete; ``latest.json`` names the newest one.
    """
    directory.mkdir(parents=True, exist_ok=True)
    flat = {f"{group}/{key}": value for group, state in states.items() for key, value in state.items()}
    data = state_to_bytes(flat)
    stem = f"{name}-v{version:06d}"
    _atomic_write(directory / f"{stem}.safetensors", data)
    meta = dict(metadata, name=name, version=version, sha256=hashlib.sha256(data).hexdigest(),
                file=f"{stem}.safetensors")
    _atomic_write(directory / f"{stem}.json", json.dumps(meta, indent=1, default=str).encode())
    _atomic_write(directory / f"latest-{name}.json", json.dumps({"checkpoint": f"{stem}.json"}).encode())
    for old in sorted(directory.glob(f"{name}-v*.json"))[:-keep]:
        old.unlink(missing_ok=True)
        old.with_suffix(".safetensors").unlink(missing_ok=True)
    return directory / f"{stem}.json"


def optimizer_tensors(optimizer: torch.optim.Optimizer) -> tuple[dict[str, torch.Tensor], list]:
    """An optimizer's state as tensors keyed ``<param index>.<name>`` (a checkpoint's
    ``optimizer`` state) and its param groups (JSON: they go in the checkpoint's metadata)."""
    state = optimizer.state_dict()
    tensors = {f"{index}.{name}": torch.as_tensor(value)
               for index, entries in state["state"].items() for name, value in entries.items()}
    return tensors, state["param_groups"]


def load_optimizer(optimizer: torch.optim.Optimizer, tensors: dict[str, torch.Tensor], groups: list) -> None:
    """The inverse of :func:`optimizer_tensors`."""
    state: dict[int, dict] = {}
    for key, value in tensors.items():
        index, name = key.split(".", 1)
        state.setdefault(int(index), {})[name] = value
    optimizer.load_state_dict({"state": state, "param_groups": groups})


def note_published(directory: Path, name: str, version: int) -> None:
    """Record, before it goes on the bus, that ``version`` is about to be published."""
    directory.mkdir(parents=True, exist_ok=True)
    _atomic_write(directory / f"published-{name}.json", json.dumps({"version": version}).encode())


def last_published(directory: Path, name: str) -> int:
    """The highest version :func:`note_published` recorded, -1 if none."""
    path = Path(directory) / f"published-{name}.json"
    return json.loads(path.read_text())["version"] if path.exists() else -1


def version_after(directory: Path, name: str, checkpoint_version: int) -> int:
    """The version a learner resumed from a checkpoint publishes first: above the checkpoint's
    and above every version published since (by the learner that was killed after it)."""
    return max(checkpoint_version, last_published(directory, name)) + 1


class CheckpointError(RuntimeError):
    pass


def load_checkpoint(path: Path, name: str = "policy") -> tuple[dict, dict[str, dict[str, torch.Tensor]]]:
    """Load a checkpoint from its JSON file or from a directory (its latest); verify the digest."""
    path = Path(path)
    if path.is_dir():
        pointer = path / f"latest-{name}.json"
        if not pointer.exists():
            raise CheckpointError(f"no checkpoint in {path} (expected {pointer.name})")
        path = path / json.loads(pointer.read_text())["checkpoint"]
    meta = json.loads(path.read_text())
    data = (path.parent / meta["file"]).read_bytes()
    if hashlib.sha256(data).hexdigest() != meta["sha256"]:
        raise CheckpointError(f"{path}: weights file does not match its sha256")
    states: dict[str, dict[str, torch.Tensor]] = {}
    for key, value in bytes_to_state(data).items():
        group, param = key.split("/", 1)
        states.setdefault(group, {})[param] = value
    return meta, states
