"""Which matmul precision a component runs in: ``float32``, ``bfloat16``, or ``auto``.

bf16 pays only where the hardware multiplies in it: a bf16 plan ran 1.7-3.7x faster than fp32
on CPUs with AMX or AVX512-BF16 (README, "Planning"), but on a CPU with neither torch has no
fast bf16 matmul at all. On a 2-core AVX2 VM (2026-12-21, torch 2.13) a (2048, 576) x (576, 1024)
bf16 torch.mm took 2,307 ms against fp32's 23 ms: 100x slower, so a bf16 preset there would turn
a 0.4 s plan into minutes. So:

- ``auto`` is bf16 where bf16 is native (:func:`bf16_native`), else fp32: what the model-based
  presets ask for;
- ``bfloat16`` is honoured everywhere (the numerics are the same), with one warning per process
  where it is not native, naming the slowdown;
- ``float32`` is fp32.

Native bf16 means: on CUDA, ``torch.cuda.is_bf16_supported()``; on x86 CPUs, AVX512-BF16 or AMX
(oneDNN runs bf16 there with the CPU's own dot products; on AVX-512 without them it emulates
bf16 through fp32, no faster than fp32 itself); on other CPUs (Arm), oneDNN's own check.
"""

from __future__ import annotations

import functools
import logging
import platform

import torch

from zforce.common.config import PRECISIONS

log = logging.getLogger(__name__)


def bf16_native(device="cpu") -> bool:
    """Whether bf16 matmuls run natively (faster than fp32) on ``device``; see the module docstring."""
    device = torch.device(device)
    if device.type == "cuda":
        return torch.cuda.is_available() and torch.cuda.is_bf16_supported()
    if device.type != "cpu":
        return False
    return _cpu_bf16_native()


@functools.lru_cache(maxsize=None)
def onednn_bf16() -> bool:
    """Whether oneDNN runs bf16 on this CPU at all: natively (AVX512-BF16, AMX, Arm's bf16) or
    emulated through fp32 (AVX-512 without them). Without it torch's bf16 matmul has no fast kernel."""
    try:
        return torch.backends.mkldnn.is_available() and bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())
    except (AttributeError, RuntimeError):
        return False


@functools.lru_cache(maxsize=None)
def _cpu_bf16_native() -> bool:
    if not onednn_bf16():
        return False
    if platform.machine().lower() in ("x86_64", "amd64", "i386", "i686"):
        return bool(torch.cpu._is_avx512_bf16_supported() or torch.cpu._is_amx_tile_supported())
    return True


def resolve_precision(precision: str, device="cpu", key: str = "precision") -> str:
    """``precision`` (one of PRECISIONS) as the component runs it on ``device``: "float32" or
    "bfloat16". ``key`` names the config field in the warning for a bf16 that is not native."""
    if precision not in PRECISIONS:
        raise ValueError(f"{key} = {precision!r}: expected one of {PRECISIONS}")
    if precision == "auto":
        return "bfloat16" if bf16_native(device) else "float32"
    if precision == "bfloat16" and not bf16_native(device):
        _warn_once(key, str(torch.device(device)))
    return precision


@functools.lru_cache(maxsize=None)
def _warn_once(key: str, device: str) -> None:
    why = ("this GPU does not support bf16" if device.startswith("cuda") else
           "this CPU has no AVX512-BF16 or AMX" if device == "cpu" else "no native bf16 here")
    log.warning("%s = 'bfloat16' on %s, which has no native bf16 (%s): its bf16 matmuls run far slower "
                "than fp32 (100x on an AVX2 CPU); set %s = 'auto' or 'float32'", key, device, why, key)
