"""The presets (``<name>.toml`` beside this file), found through the package's resources.

``load("debug", ["seed=1"])`` resolves a preset name or a TOML file's path, then ``--set``
overrides, into a checked :class:`~zforce.common.config.RunConfig`.
"""

from __future__ import annotations

import tomllib
from importlib import resources
from pathlib import Path

from zforce.common.config import ConfigError, RunConfig, load_file, resolve


def _presets():
    return resources.files(__name__)


def preset_names() -> list[str]:
    return sorted(entry.name[:-5] for entry in _presets().iterdir() if entry.name.endswith(".toml"))


def load_dict(preset_or_path: str) -> dict:
    """A preset's or a TOML file's contents: a path that exists wins over a preset name."""
    path = Path(preset_or_path)
    if path.suffix == ".toml" and path.exists():
        return load_file(path)
    entry = _presets() / f"{preset_or_path}.toml"
    if not entry.is_file():
        raise ConfigError(f"no preset or TOML file {preset_or_path!r} (presets: {', '.join(preset_names())})")
    try:
        return tomllib.loads(entry.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"preset {preset_or_path}: not valid TOML: {exc}") from None


def load(preset_or_path: str | None = None, overrides: list[str] | tuple = ()) -> RunConfig:
    return resolve(load_dict(preset_or_path) if preset_or_path else {}, overrides)
