"""Child processes of ``zforce launch`` and ``zforce collect``: one role each, in its own
process group (so a terminal's Ctrl-C reaches only the parent, which stops them in order),
with its output in ``<run>/logs/<name>.log``."""

from __future__ import annotations

import logging
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Callable

log = logging.getLogger(__name__)


def _find_prctl():
    try:
        import ctypes

        return ctypes.CDLL(None, use_errno=True).prctl
    except (OSError, AttributeError):
        return None


# Looked up here, not in the child: between fork and exec the child must not import or take locks
# (the parent has Zenoh's threads running).
_PRCTL = _find_prctl() if sys.platform.startswith("linux") else None
_SIGTERM = int(signal.SIGTERM)


def _stop_with_parent() -> None:
    """In the child before exec: SIGTERM it (a clean stop) when the parent dies, so a launcher
    killed with -9 leaves no orphaned roles behind (Linux ``PR_SET_PDEATHSIG``)."""
    _PRCTL(1, _SIGTERM)  # 1 = PR_SET_PDEATHSIG


def spawn_role(role: str, name: str, run_dir: Path, extra: list[str]) -> subprocess.Popen:
    """Start ``zforce <role> <run_dir>/config.toml --run-dir <run_dir> <extra...>``."""
    logs = run_dir / "logs"
    logs.mkdir(parents=True, exist_ok=True)
    argv = [sys.executable, "-m", "zforce.deploy.cli", role, str(run_dir / "config.toml"), "--run-dir", str(run_dir), *extra]
    with open(logs / f"{name}.log", "ab") as out:
        process = subprocess.Popen(argv, stdout=out, stderr=subprocess.STDOUT, start_new_session=True,
                                   env=dict(os.environ, PYTHONUNBUFFERED="1"),
                                   preexec_fn=_stop_with_parent if _PRCTL is not None else None)
    log.info("started %s (pid %d)", name, process.pid)
    return process


def log_tail(path: Path, lines: int = 6, max_bytes: int = 16384, start: int = 0) -> str:
    """The last ``lines`` non-empty lines of a process log from byte ``start`` on (for a terminal
    message), or ''."""
    try:
        with open(path, "rb") as f:
            f.seek(max(start, f.seek(0, os.SEEK_END) - max_bytes))
            text = f.read().decode("utf-8", "replace")
    except OSError:
        return ""
    kept = [line for line in text.splitlines() if line.strip()][-lines:]
    return "\n".join("  | " + line for line in kept)


def signal_group(process: subprocess.Popen, sig: int) -> None:
    if process.poll() is None:
        try:
            os.killpg(process.pid, sig)
        except ProcessLookupError:
            pass


def stop_processes(processes: dict[str, subprocess.Popen], timeout_s: float = 60.0,
                   while_waiting: Callable[[], None] | None = None) -> None:
    """SIGINT them all, wait up to ``timeout_s`` together, then SIGKILL what is left.
    ``while_waiting`` is called every 0.1 s meanwhile (the launcher keeps the recorder alive)."""
    for process in processes.values():
        signal_group(process, signal.SIGINT)
    deadline = time.monotonic() + timeout_s
    if while_waiting is not None:
        while any(p.poll() is None for p in processes.values()) and time.monotonic() < deadline:
            while_waiting()
            time.sleep(0.1)
    for name, process in processes.items():
        try:
            process.wait(max(0.1, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            log.error("%s did not stop in %.0f s: killing it", name, timeout_s)
            signal_group(process, signal.SIGKILL)
            process.wait()
