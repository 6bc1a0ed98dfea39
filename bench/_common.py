"""Shared plumbing for the benchmark scripts in ``bench/`` (not a benchmark itself).

- :class:`Procs` starts real ``zforce`` processes (``python -m zforce.deploy.cli ...``) in their own
  process groups, logs their output to files, and stops every one of them (SIGINT, then SIGKILL
  after a timeout) when the ``with`` block ends, also on an exception or a signal.
- :func:`machine`, :func:`emit` and :func:`progress` implement the benchmark convention
  (DESIGN.md, "Conventions"): progress on stderr, the last stdout line one JSON object.
"""

from __future__ import annotations

import datetime
import json
import os
import platform
import shlex
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

_T0 = time.monotonic()


def progress(message: str) -> None:
    print(f"[{time.monotonic() - _T0:7.1f}s] {message}", file=sys.stderr, flush=True)


def free_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago (bind to port 0, read it back)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _cpuinfo(field: str) -> str:
    """The first value of ``field`` in /proc/cpuinfo ("" where there is none: not Linux, not x86)."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.lower().startswith(field):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return ""


def _cpu_model() -> str:
    return _cpuinfo("model name")


MATMUL_FLAGS = ("avx2", "fma", "avx512f", "avx512_bf16", "amx_bf16", "amx_tile")


def cpu_flags() -> list[str]:
    """The CPU's vector and matrix extensions that decide the matmuls' speed (x86 Linux)."""
    return sorted(set(_cpuinfo("flags").split()) & set(MATMUL_FLAGS))


def machine() -> dict:
    from zforce.common.precision import bf16_native

    try:
        load = os.getloadavg()
    except OSError:
        load = None
    return {"platform": platform.platform(), "cpu_count": os.cpu_count(),
            "processor": platform.processor() or _cpu_model(), "cpu_model": _cpu_model(),
            "cpu_flags": cpu_flags(), "bf16_native": bf16_native("cpu"),
            "python": platform.python_version(), "loadavg_at_end": load}


def bf16_rows(device: str = "cpu", force: bool = False, size: int = 512) -> dict:
    """Whether a bench times its bf16 rows: where the device has native bf16
    (common/precision.py), or when ``force``d. Elsewhere a bf16 matmul has no fast kernel (100x
    slower than fp32 on an AVX2 CPU) and a bf16 plan would take minutes; the returned record
    says so with the measured time of one (size, size) x (size, size) bf16 matmul over fp32's."""
    import torch

    from zforce.common.precision import bf16_native

    native = bf16_native(device)
    record = {"native": native, "run": native or force}
    if not native:
        a = torch.randn(size, size, device=device)
        seconds = {}
        for dtype in (torch.float32, torch.bfloat16):
            x = a.to(dtype)
            torch.mm(x, x)
            start = time.perf_counter()
            torch.mm(x, x)
            seconds[dtype] = time.perf_counter() - start
        record["matmul_bf16_over_fp32_time"] = seconds[torch.bfloat16] / seconds[torch.float32]
        record["why"] = (f"no native bf16 on {device} (common/precision.py): a ({size}, {size}) x ({size}, {size}) bf16 "
                         f"matmul took {record['matmul_bf16_over_fp32_time']:.0f}x fp32's time"
                         + ("; timed anyway (--force-bf16)" if force else "; bf16 rows skipped (--force-bf16 runs them)"))
        progress(record["why"])
    return record


def now_iso() -> str:
    return datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")


def portable(text: str) -> str:
    """A path as a reader can use it: relative to the repository when inside it, else only its
    last part (where one machine's benchmark wrote its scratch files is no part of the result)."""
    if not os.path.isabs(text):
        return text
    path = Path(text)
    try:
        return str(path.resolve().relative_to(REPO))
    except ValueError:
        return f"<out>/{path.name}"


def command() -> str:
    """The command as run from the repository: ``python bench/x.py ARGS``."""
    return shlex.join(["python", portable(sys.argv[0]), *(portable(a) for a in sys.argv[1:])])


def emit(result: dict, out: Path | None = None) -> None:
    """The benchmark's result: one JSON object, the last line on stdout (and the file ``out``)."""
    if out is not None:
        Path(out).write_text(json.dumps(result, default=str) + "\n")
    sys.stdout.flush()
    print(json.dumps(result, default=str), flush=True)


def cpu_seconds(pid: int) -> float | None:
    """utime + stime of a live process, from /proc (None when gone or without /proc)."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, IndexError, ValueError):
        return None


def _proc_stat() -> list[int] | None:
    try:
        return [int(v) for v in Path("/proc/stat").read_text().splitlines()[0].split()[1:]]
    except (OSError, IndexError, ValueError):
        return None


def machine_busy_seconds() -> float | None:
    """CPU seconds the whole machine spent busy, all cores, from /proc/stat; time the hypervisor
    gave to other guests (steal) counts as busy: those cycles were not ours to use."""
    fields = _proc_stat()
    if fields is None or len(fields) < 8:
        return None
    return (sum(fields[:8]) - fields[3] - fields[4]) / os.sysconf("SC_CLK_TCK")


def steal_seconds() -> float | None:
    """CPU seconds the hypervisor gave to other guests (all cores), from /proc/stat."""
    fields = _proc_stat()
    return None if fields is None or len(fields) < 8 else fields[7] / os.sysconf("SC_CLK_TCK")


class CpuMeter:
    """Cores used by each named process between the first and the last :meth:`sample`, plus
    this benchmark process, the whole machine, and what is left for processes not ours."""

    def __init__(self, pids: dict[str, int]):
        self.pids = dict(pids)
        self.first: dict[str, tuple[float, float]] = {}
        self.last: dict[str, tuple[float, float]] = {}

    def sample(self) -> None:
        now = time.monotonic()
        values = {name: cpu_seconds(pid) for name, pid in self.pids.items()}
        values["bench"] = cpu_seconds(os.getpid())
        values["machine"] = machine_busy_seconds()
        values["steal"] = steal_seconds()
        for name, value in values.items():
            if value is not None:
                self.first.setdefault(name, (now, value))
                self.last[name] = (now, value)

    def cores(self) -> dict[str, float]:
        out = {}
        for name, (t0, c0) in self.first.items():
            t1, c1 = self.last[name]
            if t1 - t0 > 0.5:
                out[name] = round((c1 - c0) / (t1 - t0), 3)
        if "machine" in out:
            ours = sum(v for k, v in out.items() if k not in ("machine", "steal"))
            out["others"] = round(max(0.0, out["machine"] - ours), 3)
        return out


def percentile(values, q: float) -> float | None:
    """Nearest-rank percentile (q in [0, 100]) of a non-empty sequence; None if empty."""
    ordered = sorted(values)
    if not ordered:
        return None
    rank = max(1, min(len(ordered), int(-(-q * len(ordered) // 100))))  # ceil(q/100 * n)
    return float(ordered[rank - 1])


class Procs:
    """Real ``zforce`` processes, each in its own process group; all stopped on exit."""

    def __init__(self, log_dir: Path):
        self.log_dir = Path(log_dir)
        self.log_dir.mkdir(parents=True, exist_ok=True)
        self.children: dict[str, subprocess.Popen] = {}
        self._old_handlers: dict[int, object] = {}

    def __enter__(self) -> "Procs":
        # A SIGTERM (e.g. from `timeout`) must still run the finally blocks that stop children.
        def on_term(signum, frame):
            raise KeyboardInterrupt(f"signal {signum}")

        for sig in (signal.SIGTERM, signal.SIGHUP):
            self._old_handlers[sig] = signal.signal(sig, on_term)
        return self

    def __exit__(self, *exc) -> None:
        try:
            self.stop_all()
        finally:
            for sig, handler in self._old_handlers.items():
                signal.signal(sig, handler)

    def start(self, name: str, *args: str, torch_threads: int = 1) -> subprocess.Popen:
        argv = [sys.executable, "-m", "zforce.deploy.cli", *args]
        out = open(self.log_dir / f"{name}.log", "wb")
        env = dict(os.environ, PYTHONUNBUFFERED="1", OMP_NUM_THREADS=str(torch_threads),
                   MKL_NUM_THREADS=str(torch_threads))
        try:
            process = subprocess.Popen(argv, cwd=REPO, stdout=out, stderr=subprocess.STDOUT,
                                       stdin=subprocess.DEVNULL, start_new_session=True, env=env)
        finally:
            out.close()
        self.children[name] = process
        progress(f"started {name} (pid {process.pid}): {shlex.join(args[:2])} ...")
        return process

    def start_python(self, name: str, argv: list[str]) -> subprocess.Popen:
        """A helper script of ours (not the zforce CLI), same handling."""
        out = open(self.log_dir / f"{name}.log", "wb")
        env = dict(os.environ, PYTHONUNBUFFERED="1", OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
        try:
            process = subprocess.Popen([sys.executable, *argv], cwd=REPO, stdout=out,
                                       stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                       start_new_session=True, env=env)
        finally:
            out.close()
        self.children[name] = process
        progress(f"started {name} (pid {process.pid})")
        return process

    def log_tail(self, name: str, lines: int = 20) -> str:
        try:
            text = (self.log_dir / f"{name}.log").read_text(errors="replace")
        except OSError:
            return ""
        return "\n".join(text.splitlines()[-lines:])

    def check_alive(self, *names: str) -> None:
        for name in names or list(self.children):
            process = self.children[name]
            if process.poll() is not None:
                raise RuntimeError(f"{name} exited early with code {process.returncode}:\n"
                                   f"{self.log_tail(name)}")

    def wait(self, name: str, timeout_s: float) -> int | None:
        """Wait for ``name`` to exit by itself; None if it is still running after the timeout."""
        try:
            return self.children[name].wait(timeout_s)
        except subprocess.TimeoutExpired:
            return None

    def stop(self, name: str, timeout_s: float = 30.0, sig: int = signal.SIGINT) -> int:
        """Signal ``name``'s process group (clean shutdown), SIGKILL it after ``timeout_s``."""
        process = self.children[name]
        if process.poll() is None:
            try:
                os.killpg(process.pid, sig)
            except ProcessLookupError:
                pass
            try:
                process.wait(timeout_s)
            except subprocess.TimeoutExpired:
                progress(f"{name} did not stop within {timeout_s:.0f} s: SIGKILL")
                self.kill(name)
        return process.wait()

    def kill(self, name: str) -> None:
        process = self.children[name]
        try:
            os.killpg(process.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        process.wait()

    def stop_all(self) -> None:
        """Stop every child still running, newest first (actors before learner before recorder
        is the caller's business: it stops them in order itself before this runs)."""
        for name in reversed(list(self.children)):
            if self.children[name].poll() is None:
                try:
                    self.stop(name, timeout_s=15.0)
                except Exception as exc:  # never leave one behind because another failed
                    progress(f"stopping {name}: {exc}")
                    self.kill(name)


def wait_alive(bus, key: str, what: str, procs: Procs, watch: tuple[str, ...] = (),
               timeout_s: float = 60.0) -> None:
    """Wait for a liveliness token under ``key``; fail early if one of the children named in
    ``watch`` (default: all) exited meanwhile."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if bus.alive(key, timeout_s=0.5):
            return
        procs.check_alive(*watch)
        time.sleep(0.1)
    raise RuntimeError(f"{what} did not come up within {timeout_s:.0f} s")
