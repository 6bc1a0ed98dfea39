"""Precision choice (common/precision.py): "auto" is bf16 only where the device multiplies in it
natively, an explicit bf16 elsewhere runs with a warning, and the planner, the mbrl learner and
the model-based presets use it."""

from __future__ import annotations

import logging
import platform
from pathlib import Path

import pytest
import torch

from zforce.common import precision as precision_module
from zforce.common.config import ConfigError, MbrlConfig, PlannerConfig, from_dict
from zforce.common.imitation import NormalisedModel
from zforce.common.model import ModelConfig
from zforce.common.precision import bf16_native, resolve_precision
from zforce.deploy.configs import load
from zforce.planner import FusedRollout



@pytest.fixture
def native(monkeypatch):
    """Set whether bf16 counts as native here: native(True) / native(False)."""
    def set_native(value: bool):
        monkeypatch.setattr(precision_module, "bf16_native", lambda device="cpu": value)
        precision_module._warn_once.cache_clear()
    yield set_native
    precision_module._warn_once.cache_clear()


def cpu_flags() -> set[str]:
    for line in Path("/proc/cpuinfo").read_text().splitlines():
        if line.startswith("flags"):
            return set(line.split(":", 1)[1].split())
    return set()


@pytest.mark.skipif(platform.machine() != "x86_64" or not Path("/proc/cpuinfo").exists(), reason="x86 Linux")
def test_native_bf16_on_this_cpu_is_avx512_bf16_or_amx():
    flags = cpu_flags()
    assert bf16_native("cpu") == bool({"avx512_bf16", "amx_bf16"} & flags)


def test_a_device_without_bf16_hardware_is_not_native():
    assert bf16_native("meta") is False
    if not torch.cuda.is_available():
        assert bf16_native("cuda") is False


@pytest.mark.parametrize("is_native,expected", [(True, "bfloat16"), (False, "float32")])
def test_auto_is_bf16_only_where_native(native, is_native, expected):
    native(is_native)
    assert resolve_precision("auto") == expected
    assert resolve_precision("float32") == "float32"


def test_explicit_bf16_runs_where_not_native_with_one_warning(native, caplog):
    native(False)
    with caplog.at_level(logging.WARNING, logger="zforce.common.precision"):
        assert resolve_precision("bfloat16", "cpu", "planner.precision") == "bfloat16"
        assert resolve_precision("bfloat16", "cpu", "planner.precision") == "bfloat16"
    warnings = [r.getMessage() for r in caplog.records]
    assert len(warnings) == 1 and "planner.precision" in warnings[0] and "no native bf16" in warnings[0]


def test_explicit_bf16_where_native_does_not_warn(native, caplog):
    native(True)
    with caplog.at_level(logging.WARNING, logger="zforce.common.precision"):
        assert resolve_precision("bfloat16") == "bfloat16"
    assert not caplog.records


def test_an_unknown_precision_is_refused():
    with pytest.raises(ValueError, match="float16"):
        resolve_precision("float16")
    with pytest.raises(ConfigError, match="precision"):
        from_dict(PlannerConfig, {"precision": "float16"})
    assert from_dict(MbrlConfig, {"precision": "auto"}).precision == "auto"


@pytest.mark.parametrize("is_native,dtype", [(True, torch.bfloat16), (False, torch.float32)])
def test_the_rollout_resolves_auto(native, is_native, dtype):
    native(is_native)
    model = NormalisedModel(ModelConfig(obs_dim=3, act_dim=2, embed=8, hidden=8, latent=4, mlp=8))
    rollout = FusedRollout(model, precision="auto")
    assert rollout.dtype == dtype
    assert rollout.w["gates"].dtype == dtype


@pytest.mark.parametrize("preset", ["halfcheetah-mbrl", "reacher-mbrl", "wheeled-mbrl"])
def test_the_model_based_presets_choose_their_precision_per_machine(preset):
    config = load(preset)
    assert config.planner.precision == "auto" and config.mbrl.precision == "auto"
