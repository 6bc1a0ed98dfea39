"""The package installs under the ``zforce`` namespace only, and finds its presets as package data."""

from __future__ import annotations

import os
import subprocess
import sys
import zipfile
from pathlib import Path

from tests.helpers import REPO

ROLES = ("common", "actors", "learner", "planner", "deploy")


def test_a_wheel_holds_only_the_zforce_namespace_and_the_presets(tmp_path):
    built = subprocess.run([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "--no-build-isolation",
                            "-w", str(tmp_path), str(REPO)], capture_output=True, text=True, timeout=300)
    assert built.returncode == 0, built.stderr
    (wheel,) = tmp_path.glob("zforce-*.whl")
    names = zipfile.ZipFile(wheel).namelist()
    top = {name.split("/")[0] for name in names}
    assert "zforce" in top and all(name == "zforce" or name.endswith(".dist-info") for name in top), top
    assert {f"zforce/{role}/__init__.py" for role in ROLES} <= set(names)
    assert "zforce/deploy/configs/debug.toml" in names
    assert "zforce/common/assets/wheeled.xml" in names
    assert "zforce/planner/kernels.c" in names  # the planner compiles it on first use (planner/kernels.py)
    entry_points = zipfile.ZipFile(wheel).read(next(n for n in names if n.endswith("entry_points.txt"))).decode()
    assert "zforce = zforce.deploy.cli:main" in entry_points


def test_the_installed_package_has_no_generic_top_level_modules(tmp_path):
    # Outside the repository (no checkout on sys.path) only zforce.* resolves.
    code = ("import importlib.util, zforce.common.config, zforce.deploy.configs as c; "
            f"print([n for n in {ROLES!r} if importlib.util.find_spec(n) is not None]); "
            "print('debug' in c.preset_names())")
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    result = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True,
                            timeout=60, env=env)
    assert result.returncode == 0, result.stderr
    assert result.stdout.split() == ["[]", "True"]


def test_no_module_imports_a_role_package_by_its_bare_name():
    offenders = []
    for path in [*REPO.glob("*/**/*.py")]:
        if ".git" in path.parts or "build" in path.parts:
            continue
        for number, line in enumerate(path.read_text().splitlines(), 1):
            stripped = line.strip()
            if any(stripped.startswith(f"from {role}.") or stripped.startswith(f"from {role} import")
                   or stripped == f"import {role}" or stripped.startswith(f"import {role}.") for role in ROLES):
                offenders.append(f"{path.relative_to(REPO)}:{number}: {stripped}")
    assert offenders == []


def test_every_role_folder_is_mapped_in_pyproject():
    text = (REPO / "pyproject.toml").read_text()
    for role in ROLES:
        assert f'"zforce.{role}" = "{role}"' in text
        assert Path(REPO / role / "__init__.py").exists()
