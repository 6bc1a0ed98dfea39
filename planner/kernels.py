"""The rollout's per-step elementwise work as compiled loops (planner/kernels.c), built on first use.

As torch ops the cell step is about ten passes over (B, 4H) and (B, H) tensors; in bf16 on this
project's CPUs those passes took a fifth of a plan, twice their share in fp32 since the bf16
matmuls are twice as fast. The C loop reads the gates and the cell once and writes the cell and
h once. It is plain C (no torch headers): one compiler call of well under a second, cached.

    from zforce.planner import kernels
    native = kernels.load()            # a Kernels, or None (then kernels.unavailable() says why)
    native.lstm_cell(gates, cell, h)   # gates (B, 4H), cell (B, H) fp32 in place, h (B, H) out
    native.prior_sample(prior, eps, z, z_row)   # z_t = mean + sigma eps_t into z (fp32) and z_row
    native.normal(out, seed)           # out (fp32) filled with N(0, 1) draws: Philox4x32-10, Box-Muller
    native.bias_leaky(y, bias, leak)   # y = leaky_relu(y + bias) in place (fp32, a column block)
    native.head(x, b1, w, b2, out, leak)   # out = leaky_relu(x + b1) w^T + b2: a narrow output layer

The cell step and the prior's sample also take the bias their matmul left out (``bias=``), and
with the last two make the fp32 BLAS path's layer ends (planner/rollout.py, ``folded``).

The prior's sample (a cast, a clamp, an exp, a multiply-add and a cast back, over (B, 2Z)) is
one loop the same way. The candidates' noise comes from a counter-based generator (Philox4x32-10,
the one torch uses on CUDA) through Box-Muller, vectorised and split over threads; torch.randn
on CPU is one serial Mersenne Twister, 15-22 ms of a plan's 2.6 M draws.

- Built with the machine's C compiler (``$CC``, else ``cc`` or ``gcc``) for this CPU
  (``-march=native``) into ``$ZFORCE_CACHE_DIR`` (default ``$XDG_CACHE_HOME/zforce`` or
  ``~/.cache/zforce``), named by a hash of the source, the flags, the compiler, the CPU's flags
  and the OpenMP runtime, so that a shared home directory never hands one CPU another's build.
  Concurrent builders (actors starting together) each write their own file and rename it in.
  Only a folder this user owns and nobody else may write is used (a library there is code the
  actor runs); a cached library that does not load is built again.
- Threads: compiled with OpenMP and linked against the libgomp that torch itself loaded, so its
  loop runs on torch's thread pool and ``torch.set_num_threads`` holds for it (a second OpenMP
  runtime would have its own threads competing for the cores). No libgomp in the process (a
  torch built on another runtime, a platform without /proc): built serial.
- Checked before first use: the cell and the prior's sample (with and without a bias), the
  head and the bias pass against the torch ops on small cases, the noise against Philox's published answer and a normal's moments; no compiler, a failed build or
  a failed check: ``load()`` is None, and the rollout runs the torch ops (one warning says why).
"""

from __future__ import annotations

import contextlib
import ctypes
import functools
import hashlib
import itertools
import logging
import os
import platform
import shutil
import stat
import subprocess
import tempfile
from pathlib import Path

import torch
from torch.nn import functional as F

from zforce.common.recurrence import LEAKY_SLOPE as LEAK, LOG_VAR_CLAMP

log = logging.getLogger(__name__)

SOURCE = Path(__file__).with_name("kernels.c")
# No -ffast-math: NaN and inf keep their meaning; these two only let the loops vectorise.
# -fopenmp-simd: the heads' dot products are `omp simd` reductions (vectorised in any build, no
# OpenMP runtime needed).
FLAGS = ["-O3", "-march=native", "-fPIC", "-fno-trapping-math", "-fno-math-errno", "-fopenmp-simd"]
BUILD_TIMEOUT_S = 120.0
HEAD_MAX_WIDTH = 1 << 14  # Kernels.head: at most this many inputs and outputs (two input rows and one output row on a thread's stack: 192 KiB)
_unavailable = ""


def unavailable() -> str:
    """Why :func:`load` gave None ("" when it loaded, or was not called yet)."""
    return _unavailable


class Kernels:
    """The loaded library: :meth:`lstm_cell` and :meth:`prior_sample` (the rollout's),
    :meth:`normal` (the planner's noise)."""

    def __init__(self, path: Path, openmp: str):
        self.path, self.openmp = path, openmp
        library = ctypes.CDLL(str(path))
        self._cell, self._prior = {}, {}
        self._zeros: dict[int, torch.Tensor] = {}  # the cell's and the prior's bias where none is given
        pointer, size = ctypes.c_void_p, ctypes.c_int64
        for dtype, suffix in ((torch.bfloat16, "bf16"), (torch.float32, "fp32")):
            self._cell[dtype] = _declare(library, f"zforce_lstm_cell_{suffix}",
                                         [pointer] * 4 + [size] * 3 + [pointer, size] * 2)
            self._prior[dtype] = _declare(library, f"zforce_prior_sample_{suffix}",
                                          [pointer, pointer, pointer, size, pointer, pointer, size, size, size,
                                           ctypes.c_float, pointer, size])
        self._bias_leaky = _declare(library, "zforce_bias_leaky_fp32", [pointer, size, pointer, size, size,
                                                                        ctypes.c_float])
        self._head = _declare(library, "zforce_head_fp32", [pointer, size, pointer, pointer, pointer, pointer, size,
                                                            size, size, size, ctypes.c_float])
        self._normal = _declare(library, "zforce_normal", [pointer, size, ctypes.c_uint64])
        self._philox = _declare(library, "zforce_philox4x32_10", [pointer] * 3)

    def lstm_cell(self, gates: torch.Tensor, cell: torch.Tensor, h: torch.Tensor, *copies: torch.Tensor,
                  bias: torch.Tensor | None = None) -> None:
        """One LSTM cell step: gates (B, 4H) contiguous, in the rollout's (i, f, o, g) order with
        the g pre-activations doubled, bf16 or fp32, plus ``bias`` (4H,) fp32 contiguous if given
        (the gates' matmul ran without it); ``cell`` (B, H) fp32 contiguous, updated in place to
        c_t; ``h`` (B, H), the gates' dtype, unit column stride (any row stride), set to h_t, and
        so is each of up to two ``copies`` like it. CPU tensors only."""
        rows, hidden = cell.shape
        function = self._cell.get(gates.dtype)
        _require(function is not None and cell.dtype == torch.float32
                 and all(t.dtype == gates.dtype for t in (h, *copies)),
                 f"lstm_cell: gates and h bf16 or fp32 alike, cell fp32 (got {gates.dtype}, {h.dtype}, {cell.dtype})")
        _require(gates.shape == (rows, 4 * hidden) and all(t.shape == (rows, hidden) for t in (h, *copies)),
                 f"lstm_cell: gates {tuple(gates.shape)}, cell {tuple(cell.shape)}, h {tuple(h.shape)}")
        _require(len(copies) <= 2, "lstm_cell: at most two copies of h")
        _require_bias(bias, 4 * hidden, "lstm_cell")
        _require_cpu("lstm_cell: CPU tensors; gates and cell contiguous, h with unit column stride",
                     contiguous=(gates, cell), rows=(h, *copies))
        function(gates.data_ptr(), self._bias(bias, 4 * hidden), cell.data_ptr(), h.data_ptr(), rows, hidden, h.stride(0),
                 *_copies(copies, 2))

    def prior_sample(self, prior: torch.Tensor, eps: torch.Tensor, z: torch.Tensor, z_row: torch.Tensor,
                     *copies: torch.Tensor, bias: torch.Tensor | None = None) -> None:
        """z_t = mean + exp(clamp(log_var) / 2) eps_t: ``prior`` (B, 2Z) = [mean, log_var], bf16 or
        fp32, contiguous, plus ``bias`` (2Z,) fp32 contiguous if given (the prior's matmul ran
        without it); ``eps`` (B, Z) fp32, unit column stride; ``z`` (B, Z) fp32 contiguous and
        ``z_row`` (B, Z) in the prior's dtype, unit column stride: both set to z_t, and so is one
        copy like ``z_row`` if given."""
        rows, latent = z.shape
        function = self._prior.get(prior.dtype)
        _require(function is not None and z.dtype == eps.dtype == torch.float32
                 and all(t.dtype == prior.dtype for t in (z_row, *copies)),
                 f"prior_sample: prior and z_row bf16 or fp32 alike, eps and z fp32 (got {prior.dtype}, "
                 f"{z_row.dtype}, {eps.dtype}, {z.dtype})")
        _require(prior.shape == (rows, 2 * latent) and all(t.shape == (rows, latent) for t in (eps, z_row, *copies)),
                 f"prior_sample: prior {tuple(prior.shape)}, eps {tuple(eps.shape)}, z {tuple(z.shape)}, "
                 f"z_row {tuple(z_row.shape)}")
        _require(len(copies) <= 1, "prior_sample: at most one copy of z")
        _require_bias(bias, 2 * latent, "prior_sample")
        _require_cpu("prior_sample: CPU tensors; prior and z contiguous, eps and z_row with unit column stride",
                     contiguous=(prior, z), rows=(eps, z_row, *copies))
        function(prior.data_ptr(), self._bias(bias, 2 * latent), eps.data_ptr(), eps.stride(0), z.data_ptr(), z_row.data_ptr(),
                 z_row.stride(0), rows, latent, LOG_VAR_CLAMP, *_copies(copies, 1))

    def _bias(self, bias: torch.Tensor | None, size: int) -> int:
        """The bias's address, or that of zeros of ``size`` kept for the calls without one."""
        if bias is not None:
            return bias.data_ptr()
        if size not in self._zeros:
            self._zeros[size] = torch.zeros(size)
        return self._zeros[size].data_ptr()

    def bias_leaky(self, y: torch.Tensor, bias: torch.Tensor, leak: float) -> torch.Tensor:
        """y = leaky_relu(y + bias, leak) in place, one pass: ``y`` (B, N) fp32 with unit column
        stride (a column block of a buffer), ``bias`` (N,) fp32 contiguous. Returns ``y``."""
        _require(y.dim() == 2 and y.dtype == torch.float32, f"bias_leaky: y (B, N) fp32, not {tuple(y.shape)} {y.dtype}")
        _require_bias(bias, y.shape[1], "bias_leaky")
        _require_cpu("bias_leaky: CPU tensors, y with unit column stride", contiguous=(bias,), rows=(y,))
        self._bias_leaky(y.data_ptr(), y.stride(0), bias.data_ptr(), y.shape[0], y.shape[1], leak)
        return y

    def head(self, x: torch.Tensor, bias1: torch.Tensor, weight: torch.Tensor, bias2: torch.Tensor,
             out: torch.Tensor, leak: float) -> torch.Tensor:
        """A head's narrow output layer on its first layer's output taken without its bias:
        out = leaky_relu(x + bias1, leak) @ weight^T + bias2. ``x`` (B, K) fp32, unit column stride;
        ``bias1`` (K,); ``weight`` (N, K) contiguous (nn.Linear's layout); ``bias2`` (N,); ``out``
        (B, N) fp32, unit column stride. Returns ``out``."""
        rows, k = x.shape
        n = weight.shape[0]
        _require(all(t.dtype == torch.float32 for t in (x, bias1, weight, bias2, out)),
                 "head: fp32 tensors")
        _require(weight.shape == (n, k) and out.shape == (rows, n),
                 f"head: x {tuple(x.shape)}, weight {tuple(weight.shape)}, out {tuple(out.shape)}")
        _require(k <= HEAD_MAX_WIDTH and n <= HEAD_MAX_WIDTH,
                 f"head: at most {HEAD_MAX_WIDTH} inputs and outputs (the loop keeps a row of each on its stack), "
                 f"not {k} and {n}")
        _require_bias(bias1, k, "head")
        _require_bias(bias2, n, "head")
        _require_cpu("head: CPU tensors; weight contiguous, x and out with unit column stride",
                     contiguous=(weight,), rows=(x, out))
        self._head(x.data_ptr(), x.stride(0), bias1.data_ptr(), weight.data_ptr(), bias2.data_ptr(), out.data_ptr(),
                   out.stride(0), rows, k, n, leak)
        return out

    def normal(self, out: torch.Tensor, seed: int) -> torch.Tensor:
        """Fill ``out`` (fp32, contiguous, CPU) with standard normal draws, a function of
        (``seed``, the draw's index) only: Philox4x32-10 and Box-Muller (kernels.c)."""
        _require(out.dtype == torch.float32 and out.is_contiguous() and out.device.type == "cpu",
                 f"normal: a contiguous fp32 CPU tensor (got {out.dtype}, {out.device})")
        _require(0 <= seed < 2 ** 64, f"normal: a seed in [0, 2^64), not {seed}")
        self._normal(out.data_ptr(), out.numel(), seed)
        return out

    def philox(self, counter: list[int], key: list[int]) -> list[int]:
        """One Philox4x32-10 block (the known-answer test's handle)."""
        words = (ctypes.c_uint32 * 4)()
        self._philox((ctypes.c_uint32 * 4)(*counter), (ctypes.c_uint32 * 2)(*key), words)
        return list(words)


def _require(condition: bool, message: str) -> None:
    if not condition:
        raise ValueError(message)


def _require_bias(bias: torch.Tensor | None, size: int, where: str) -> None:
    """None, or a contiguous fp32 CPU vector of ``size``."""
    if bias is not None:
        _require(bias.shape == (size,) and bias.dtype == torch.float32 and bias.is_contiguous()
                 and bias.device.type == "cpu",
                 f"{where}: a contiguous fp32 CPU bias of ({size},), not {tuple(bias.shape)} {bias.dtype}")


def _require_cpu(message: str, contiguous: tuple, rows: tuple) -> None:
    """CPU tensors, ``contiguous`` ones contiguous, ``rows`` with unit column stride (else the
    C loop would read or write past them)."""
    _require(all(t.device.type == "cpu" for t in contiguous + rows) and all(t.is_contiguous() for t in contiguous)
             and all(t.stride(1) == 1 for t in rows), message)


def _copies(copies: tuple, slots: int) -> list:
    """(pointer, row stride in bytes) per slot, NULL for the slots without a copy."""
    flat = []
    for t in copies:
        flat += [t.data_ptr(), t.stride(0) * t.element_size()]
    return flat + [None, 0] * (slots - len(copies))


def _declare(library: ctypes.CDLL, name: str, argtypes: list):
    function = getattr(library, name)
    function.restype, function.argtypes = None, argtypes
    return function


def reference_prior_sample(prior: torch.Tensor, eps: torch.Tensor) -> torch.Tensor:
    """What :meth:`Kernels.prior_sample` computes, as torch ops in fp32: z_t (B, Z)."""
    mean, log_var = prior.float().chunk(2, dim=-1)
    return mean + (log_var.clamp(-LOG_VAR_CLAMP, LOG_VAR_CLAMP) / 2).exp() * eps


def reference_head(x: torch.Tensor, bias1: torch.Tensor, weight: torch.Tensor, bias2: torch.Tensor) -> torch.Tensor:
    """What :meth:`Kernels.head` computes, as torch ops."""
    return F.linear(F.leaky_relu(x + bias1, LEAK), weight, bias2)


def reference_lstm_cell(gates: torch.Tensor, cell: torch.Tensor) -> torch.Tensor:
    """What :meth:`Kernels.lstm_cell` computes, as torch ops in fp32 (updates ``cell``; returns h_t)."""
    gate_i, gate_f, gate_o, gate_g = gates.float().split(cell.shape[1], dim=1)
    cell.mul_(torch.sigmoid(gate_f)).add_(torch.sigmoid(gate_i) * torch.tanh(gate_g / 2))
    return torch.sigmoid(gate_o) * torch.tanh(cell)


def _compiler() -> str | None:
    return os.environ.get("CC") or shutil.which("cc") or shutil.which("gcc")


def _cache_dir() -> Path:
    if os.environ.get("ZFORCE_CACHE_DIR"):
        return Path(os.environ["ZFORCE_CACHE_DIR"])
    return Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "zforce"


def _writable(folder: Path) -> bool:
    return os.access(folder, os.W_OK)


def _private(folder: Path) -> bool:
    """A directory (not a link) this user owns and nobody else may write: a library in it is
    code this process runs, so a folder others can write (a shared /tmp's) is never used."""
    try:
        st = os.lstat(folder)
    except OSError:
        return False
    return stat.S_ISDIR(st.st_mode) and st.st_uid == os.getuid() and not st.st_mode & 0o022


def _loaded_libgomp() -> str:
    """The path of the libgomp torch loaded into this process, or "" (none, or no /proc)."""
    try:
        with open("/proc/self/maps") as maps:
            paths = {line.split()[-1] for line in maps if "/libgomp" in line}
    except OSError:
        return ""
    return sorted(paths)[0] if len(paths) == 1 else ""


def _cpu_flags() -> str:
    try:
        with open("/proc/cpuinfo") as cpuinfo:
            return next((line for line in cpuinfo if line.startswith(("flags", "Features"))), "")
    except OSError:
        return platform.processor()


def _build(compiler: str, libgomp: str) -> tuple[Path, bool]:
    """The library's path, compiled now or found in the cache (then True); raises RuntimeError
    with the compiler's words."""
    version = subprocess.run([compiler, "--version"], capture_output=True, text=True, timeout=30).stdout
    flags = FLAGS + (["-fopenmp"] if libgomp else [])
    key = hashlib.sha256("\0".join([SOURCE.read_text(), " ".join(flags), compiler, version, platform.machine(),
                                    _cpu_flags(), libgomp]).encode()).hexdigest()[:16]
    name = f"planner-kernels-{key}.so"
    # The cache, else (a read-only home: a container's) a folder of our own in the temporary one.
    folders = [_cache_dir(), Path(tempfile.gettempdir()) / f"zforce-{os.getuid()}"]
    for cache in folders:
        with contextlib.suppress(OSError):
            cache.mkdir(parents=True, exist_ok=True, mode=0o700)
        if not _private(cache):
            continue
        if (cache / name).exists():
            return cache / name, True
        if _writable(cache):
            break
    else:
        raise RuntimeError(f"no folder of this user's alone to build in ({', '.join(map(str, folders))}: "
                           "missing, read-only, or writable by others)")
    target = cache / name
    with tempfile.TemporaryDirectory(dir=cache) as scratch:
        obj, lib = Path(scratch) / "kernels.o", Path(scratch) / "kernels.so"
        # Linked against torch's libgomp by path (not -lgomp): the same OpenMP runtime, one pool.
        steps = [[compiler, *flags, "-c", str(SOURCE), "-o", str(obj)],
                 [compiler, "-shared", str(obj), *([libgomp] if libgomp else []), "-o", str(lib)]]
        for step in steps:
            done = subprocess.run(step, capture_output=True, text=True, timeout=BUILD_TIMEOUT_S)
            if done.returncode != 0:
                raise RuntimeError(f"{' '.join(step[:2])} ... failed: {(done.stderr or done.stdout).strip()[-500:]}")
        os.replace(lib, target)
    return target, False


def _open(compiler: str, libgomp: str) -> Kernels:
    """Build or find the library, load it and check it. A cached file that does not load (a
    damaged file) is built again; one that loads but fails the check is removed (this process
    runs the torch ops: a library once loaded stays mapped under its name), so the next start
    builds it afresh."""
    path, cached = _build(compiler, libgomp)
    try:
        kernels = Kernels(path, libgomp)
    except OSError as exc:
        if not cached:
            raise
        log.warning("planner: the cached %s does not load (%s); building it again", path, exc)
        path.unlink(missing_ok=True)
        kernels = Kernels(_build(compiler, libgomp)[0], libgomp)
    try:
        _check(kernels)
    except RuntimeError as exc:
        if cached:
            path.unlink(missing_ok=True)
            raise RuntimeError(f"{exc} (the cached {path}: removed, the next start builds it again)") from None
        raise
    return kernels


# Random123's kat_vectors for philox4x32-10: (counter, key) -> the block.
PHILOX_KNOWN_ANSWER = ([0x243F6A88, 0x85A308D3, 0x13198A2E, 0x03707344], [0xA4093822, 0x299F31D0],
                       [0xD16CFE09, 0x94FDCCEB, 0x5001E420, 0x24126EA1])


def _check(kernels: Kernels) -> None:
    """The loops against the torch ops on odd sizes, a strided h and saturating inputs; the
    noise against Philox's published answer and the first two moments of a normal."""
    counter, key, block = PHILOX_KNOWN_ANSWER
    if kernels.philox(counter, key) != block:
        raise RuntimeError("the compiled Philox4x32-10 is off Random123's known answer")
    draws = kernels.normal(torch.empty(2 ** 14 + 3), seed=1).double()  # the tail past the last block too
    # 6 and 9 standard errors: a sound loop never fails this, a broken one (zeros, uniforms) does.
    if not (draws.isfinite().all() and abs(draws.mean()) < 0.05 and abs(draws.std() - 1) < 0.05):
        raise RuntimeError(f"the compiled normal draws are not standard normal (mean {draws.mean():.3g}, "
                           f"std {draws.std():.3g})")
    generator = torch.Generator().manual_seed(0)
    rows, hidden, latent = 37, 19, 11
    for (dtype, tolerance), biased in itertools.product(((torch.float32, 1e-5), (torch.bfloat16, 1e-2)), (False, True)):
        name = f"{dtype}{' with a bias' if biased else ''}"
        gates = (torch.randn(rows, 4 * hidden, generator=generator) * 4).to(dtype)
        gates[0, :8] = torch.tensor([-200.0, 200.0, -90.0, 90.0, 0.0, 1e-30, -1e-30, 40.0])
        bias = torch.randn(4 * hidden, generator=generator) if biased else None
        cell = torch.randn(rows, hidden, generator=generator)
        want_cell = cell.clone()
        want_h = reference_lstm_cell(gates.float() + bias if biased else gates, want_cell)
        row = torch.zeros(rows, hidden + 5, dtype=dtype)
        kernels.lstm_cell(gates, cell, row[:, :hidden], bias=bias)
        error = max((row[:, :hidden].float() - want_h).abs().max().item(), (cell - want_cell).abs().max().item())
        if not error <= tolerance or row[:, hidden:].any():
            raise RuntimeError(f"the compiled LSTM cell is off the torch ops by {error:.3g} in {name}")
        prior = (torch.randn(rows, 2 * latent, generator=generator) * 6).to(dtype)
        bias = torch.randn(2 * latent, generator=generator) if biased else None
        eps = torch.randn(rows, 3, latent, generator=generator)[:, 1]
        z, row = torch.empty(rows, latent), torch.zeros(rows, latent + 5, dtype=dtype)
        kernels.prior_sample(prior, eps, z, row[:, :latent], bias=bias)
        want = reference_prior_sample(prior.float() + bias if biased else prior, eps)
        error = max(((z - want).abs() / want.abs().clamp(min=1)).max().item(),
                    ((row[:, :latent].float() - want).abs() / want.abs().clamp(min=1)).max().item())
        if not error <= tolerance or row[:, latent:].any():
            raise RuntimeError(f"the compiled prior sample is off the torch ops by {error:.3g} in {name}")
    # The fp32 layers' ends, on column blocks, odd row counts and an output count that is not a
    # multiple of the loop's four.
    block = torch.randn(rows, 3 * hidden, generator=generator)
    bias1, weight, bias2 = (torch.randn(*shape, generator=generator) for shape in ((hidden,), (7, hidden), (7,)))
    out = torch.zeros(rows, 9)
    kernels.head(block[:, hidden:2 * hidden], bias1, weight, bias2, out[:, 1:8], LEAK)
    want = reference_head(block[:, hidden:2 * hidden], bias1, weight, bias2)
    error = (out[:, 1:8] - want).abs().max().item()
    if not error <= 1e-5 or out[:, [0, 8]].any():
        raise RuntimeError(f"the compiled head is off the torch ops by {error:.3g}")
    want = F.leaky_relu(block[:, hidden:2 * hidden] + bias1, LEAK)
    untouched = block[:, [0, 2 * hidden]].clone()
    kernels.bias_leaky(block[:, 1:2 * hidden], torch.cat([torch.zeros(hidden - 1), bias1]), LEAK)
    error = (block[:, hidden:2 * hidden] - want).abs().max().item()
    if not error <= 1e-6 or not torch.equal(block[:, [0, 2 * hidden]], untouched):
        raise RuntimeError(f"the compiled bias and leaky ReLU are off the torch ops by {error:.3g}")


@functools.lru_cache(maxsize=None)
def load() -> Kernels | None:
    """The compiled kernels for this machine, built on first use; None where that fails."""
    global _unavailable
    compiler = _compiler()
    try:
        if not compiler:
            raise RuntimeError("no C compiler (cc, gcc, or $CC)")
        libgomp = _loaded_libgomp() if torch.__config__.parallel_info().find("OpenMP") >= 0 else ""
        kernels = _open(compiler, libgomp)
    except (RuntimeError, OSError, subprocess.SubprocessError, AttributeError) as exc:
        _unavailable = str(exc)
        log.warning("planner: the compiled loops are unavailable (%s); the rollout runs torch ops instead", exc)
        return None
    _unavailable = ""
    log.info("planner: compiled loops %s (%s)", kernels.path,
             f"OpenMP: {libgomp}" if libgomp else "serial: no libgomp in the process")
    return kernels
