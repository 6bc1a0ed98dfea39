"""Weights are checked before an actor adopts them: a bad message never touches the held module.

A behaviour calls :func:`checked_state` with the module it holds; only when every check passed
does it load the tensors, so a module is never half-loaded. A failed check raises
:class:`WeightsRejected` with a short reason, which the actor counts as ``rejected/<reason>``
in its stats and otherwise ignores (it keeps acting with what it holds):

==========================  ==================================================================
``wrong_model_config``      the message's model config is not the held one (another learner
                            method, sizes or shapes); keys the learner adds beside the model
                            config (``iteration``, ``final``) are not compared
``bad_model_config``        a first message whose config builds no model (a behaviour's start)
``bad_safetensors``         the bytes do not parse as a safetensors file
``wrong_tensor_names``      other tensors than the held module's acting state (its
                            ``state_dict`` less the training-only tensors)
``wrong_shape``             a tensor of another shape than the held one
``wrong_dtype``             a tensor of another dtype than the held one
``non_finite``              a NaN or an infinity in any floating-point tensor
==========================  ==================================================================

Decode errors (``common/protocol.py``'s reasons, e.g. ``bad_digest``) and a bad time-stamp
attachment (``Received.attachment_error``) are rejected by the actor before a behaviour sees
the message, and counted the same way.
"""

from __future__ import annotations

import json

import torch
from safetensors import SafetensorError
from torch import nn

from zforce.common.protocol import Weights
from zforce.common.weights import acting_state, bytes_to_state


class WeightsRejected(ValueError):
    """Weights that must not be adopted; ``reason`` is the counter label."""

    def __init__(self, reason: str, detail: str = ""):
        super().__init__(f"{reason}: {detail}" if detail else reason)
        self.reason = reason


def _as_json(value):
    # msgpack gives lists where the module's config may hold tuples; compare as JSON holds them.
    return json.loads(json.dumps(value, sort_keys=True, default=str))


def checked_state(weights: Weights, module: nn.Module) -> dict[str, torch.Tensor]:
    """The tensors of ``weights`` if they fit ``module`` (which has a ``model_config`` dict)
    exactly: same model config, tensor names, shapes and dtypes as its acting state (its
    ``state_dict`` less what only training reads, ``common/weights.py``: ``acting_state``), all
    finite. Raises :class:`WeightsRejected` otherwise; ``module`` is not touched either way.
    Load what it returns with ``load_acting_state``."""
    held_config = module.model_config
    offered = {key: weights.config.get(key) for key in held_config} if isinstance(weights.config, dict) else None
    if offered is None or _as_json(offered) != _as_json(held_config):
        differ = sorted(k for k in held_config if offered is None or _as_json(offered.get(k)) != _as_json(held_config[k]))
        raise WeightsRejected("wrong_model_config", f"v{weights.version} differs in {', '.join(differ)}")
    try:
        state = bytes_to_state(weights.data)
    except (SafetensorError, ValueError, TypeError) as exc:
        raise WeightsRejected("bad_safetensors", str(exc)) from None
    held = acting_state(module)
    if set(state) != set(held):
        extra, missing = sorted(set(state) - set(held)), sorted(set(held) - set(state))
        raise WeightsRejected("wrong_tensor_names", f"unexpected {extra[:3]}, missing {missing[:3]}")
    for name, tensor in state.items():
        if tensor.shape != held[name].shape:
            raise WeightsRejected("wrong_shape", f"{name}: {tuple(tensor.shape)}, held {tuple(held[name].shape)}")
        if tensor.dtype != held[name].dtype:
            raise WeightsRejected("wrong_dtype", f"{name}: {tensor.dtype}, held {held[name].dtype}")
        if tensor.is_floating_point() and not bool(torch.isfinite(tensor).all()):
            raise WeightsRejected("non_finite", name)
    return state
