"""The planner's compiled loops (planner/kernels.c, kernels.py): built here, equal to the torch
ops they replace, NaN kept, bad arguments refused, on torch's OpenMP runtime, and a clean
fallback to the torch ops where no compiler is at hand."""

from __future__ import annotations

import copy
import ctypes
import os
import platform
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from zforce.common.config import PlannerConfig
from zforce.planner import FusedRollout, Planner, kernels
from zforce.planner.kernels import reference_lstm_cell, reference_prior_sample

from tests.test_planner import Recording, random_model


@pytest.fixture(scope="module")
def native():
    loaded = kernels.load()
    assert loaded is not None, f"CI's machines have a C compiler; the build failed: {kernels.unavailable()}"
    return loaded


@pytest.mark.parametrize("biased", [False, True], ids=["no-bias", "bias"])
@pytest.mark.parametrize("dtype,tolerance", [(torch.float32, 2e-6), (torch.bfloat16, 4e-3)])
@pytest.mark.parametrize("rows,hidden", [(1, 1), (5, 3), (64, 16), (33, 19), (300, 256)])  # 19: vectors and a tail
def test_lstm_cell_equals_the_torch_ops(native, rows, hidden, dtype, tolerance, biased):
    generator = torch.Generator().manual_seed(rows * hidden)
    gates = (torch.randn(rows, 4 * hidden, generator=generator) * 5).to(dtype)
    bias = torch.randn(4 * hidden, generator=generator) * 2 if biased else None
    cell = torch.randn(rows, hidden, generator=generator) * 3
    want_cell = cell.clone()
    want_h = reference_lstm_cell(gates.float() + bias if biased else gates, want_cell)
    row = torch.full((rows, hidden + 7), 9.0, dtype=dtype)  # h is the leading columns of a wider row
    native.lstm_cell(gates, cell, row[:, :hidden], bias=bias)
    assert (row[:, :hidden].float() - want_h).abs().max() <= tolerance  # bf16: h rounded, |h| < 1
    assert (cell - want_cell).abs().max() <= 1e-5 * (1 + want_cell.abs().max())
    assert (row[:, hidden:] == 9.0).all()  # nothing written past h


@pytest.mark.parametrize("biased", [False, True], ids=["no-bias", "bias"])
@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
@pytest.mark.parametrize("latent", [24, 11])  # 11: a vector and a tail
def test_prior_sample_equals_the_torch_ops(native, dtype, biased, latent):
    rows, steps = 130, 4
    generator = torch.Generator().manual_seed(7)
    prior = (torch.randn(rows, 2 * latent, generator=generator) * 8).to(dtype)  # log-variances past the clamp
    bias = torch.randn(2 * latent, generator=generator) * 3 if biased else None
    eps = torch.randn(rows, steps, latent, generator=generator)
    z, row = torch.empty(rows, latent), torch.full((rows, latent + 3), 9.0, dtype=dtype)
    native.prior_sample(prior, eps[:, 2], z, row[:, :latent], bias=bias)
    want = reference_prior_sample(prior.float() + bias if biased else prior, eps[:, 2])
    assert ((z - want).abs() / want.abs().clamp(min=1)).max() < 3e-6  # a few fp32 ulps
    assert torch.equal(row[:, :latent], z.to(dtype))  # the row holds z_t rounded as torch rounds
    assert (row[:, latent:] == 9.0).all()


@pytest.mark.parametrize("rows,k,n", [(1, 1, 1), (2, 3, 4), (7, 19, 6), (130, 256, 17), (513, 64, 9)])
def test_head_equals_the_torch_ops(native, rows, k, n):
    """leaky(x + b1) W^T + b2 on a column block of a wider buffer, into the middle columns of
    another: odd row counts (the last row pairs with itself), outputs not a multiple of four."""
    generator = torch.Generator().manual_seed(rows + k + n)
    buffer = torch.randn(rows, 2 * k + 3, generator=generator)
    x = buffer[:, k + 1:2 * k + 1]
    bias1, weight, bias2 = (torch.randn(*shape, generator=generator) for shape in ((k,), (n, k), (n,)))
    out = torch.full((rows, n + 2), 9.0)
    before = buffer.clone()
    assert native.head(x, bias1, weight, bias2, out[:, 1:n + 1], kernels.LEAK).data_ptr() == out[:, 1:].data_ptr()
    want = kernels.reference_head(x, bias1, weight, bias2)
    assert (out[:, 1:n + 1] - want).abs().max() <= 2e-6 * (1 + want.abs().max())
    assert (out[:, [0, n + 1]] == 9.0).all() and torch.equal(buffer, before)  # nothing else written


def test_bias_leaky_is_one_pass_over_a_column_block(native):
    generator = torch.Generator().manual_seed(3)
    buffer = torch.randn(33, 40, generator=generator)
    bias = torch.randn(17, generator=generator)
    want = buffer.clone()
    want[:, 5:22] = torch.nn.functional.leaky_relu(want[:, 5:22] + bias, kernels.LEAK)
    native.bias_leaky(buffer[:, 5:22], bias, kernels.LEAK)
    assert torch.allclose(buffer, want, atol=1e-6, rtol=0)
    assert torch.equal(buffer[:, :5], want[:, :5]) and torch.equal(buffer[:, 22:], want[:, 22:])


@pytest.mark.parametrize("hidden,latent", [(4, 2), (12, 10)], ids=["scalar", "vector-and-tail"])
def test_nan_and_inf_stay_visible(native, hidden, latent):
    """In the scalar loops and in the fp32 rows' eight-lane vectors (kernels.c), whose clamps are
    min/max: a NaN at the first unit (a vector lane where hidden >= 8) and at the last (the tail)."""
    gates = torch.zeros(3, 4 * hidden)
    gates[0, 0] = float("nan")                 # input gate of row 0, unit 0
    gates[0, 2 * hidden - 1] = float("nan")    # forget gate of row 0, the last unit
    gates[1, 2 * hidden + 1] = float("inf")    # output gate saturates: h = tanh(c)
    gates[2, 3 * hidden + 2] = -float("inf")   # g = tanh(-inf / 2) = -1
    cell = torch.ones(3, hidden)
    want_cell = cell.clone()
    want_h = reference_lstm_cell(gates, want_cell)
    h = torch.empty(3, hidden)
    native.lstm_cell(gates, cell, h)
    assert h[0, 0].isnan() and cell[0, 0].isnan() and h[0, -1].isnan() and cell[0, -1].isnan()
    finite = ~want_h.isnan()
    assert finite.sum() == 3 * hidden - 2
    assert torch.allclose(h[finite], want_h[finite], atol=1e-6) and torch.allclose(cell[finite], want_cell[finite], atol=1e-6)
    prior = torch.zeros(2, 2 * latent)
    prior[1, latent] = float("nan")            # the first log-variance: the clamp keeps it NaN
    prior[1, latent - 1] = float("nan")        # a mean, the last unit
    z = torch.empty(2, latent)
    native.prior_sample(prior, torch.ones(2, latent), z, torch.empty(2, latent))
    assert z[1, 0].isnan() and z[1, -1].isnan() and z[1].isnan().sum() == 2 and not z[0].isnan().any()


@pytest.mark.skipif(platform.machine() not in ("x86_64", "AMD64"), reason="the AVX-less build is an x86 question")
def test_the_build_without_avx_takes_the_portable_vector_ops(monkeypatch, tmp_path):
    """The fp32 rows' min/max are x86's minps/maxps where AVX is on and a compare-and-select
    elsewhere (ARM, x86 without AVX): that build passes the load-time check (odd sizes, vectors
    and tails, saturating inputs) and keeps NaN."""
    monkeypatch.setenv("ZFORCE_CACHE_DIR", str(tmp_path))
    monkeypatch.setattr(kernels, "FLAGS", [f for f in kernels.FLAGS if f != "-march=native"] + ["-march=x86-64"])
    portable = kernels._open(kernels._compiler(), "")  # builds, loads and runs _check, or raises
    gates, cell = torch.zeros(2, 4 * 12), torch.ones(2, 12)
    gates[0, 11] = float("nan")
    h = torch.empty(2, 12)
    portable.lstm_cell(gates, cell, h)
    assert h[0, 11].isnan() and h.isnan().sum() == 1


def test_bad_arguments_are_refused_before_any_pointer_is_read(native):
    gates, cell, h = torch.zeros(4, 8), torch.zeros(4, 2), torch.zeros(4, 2)
    with pytest.raises(ValueError, match="gates"):
        native.lstm_cell(torch.zeros(4, 7), cell, h)                      # not 4H wide
    with pytest.raises(ValueError, match="cell fp32"):
        native.lstm_cell(gates, cell.double(), h)
    with pytest.raises(ValueError, match="alike"):
        native.lstm_cell(gates, cell, h.bfloat16())
    with pytest.raises(ValueError, match="contiguous"):
        native.lstm_cell(torch.zeros(8, 4).t(), cell, h)                  # a transposed view
    with pytest.raises(ValueError, match="unit column stride"):
        native.lstm_cell(gates, cell, torch.zeros(2, 4).t())
    with pytest.raises(ValueError, match="prior"):
        native.prior_sample(torch.zeros(4, 3), torch.zeros(4, 2), torch.zeros(4, 2), torch.zeros(4, 2))
    with pytest.raises(ValueError, match="eps and z fp32"):
        native.prior_sample(torch.zeros(4, 4), torch.zeros(4, 2).double(), torch.zeros(4, 2), torch.zeros(4, 2))
    with pytest.raises(ValueError, match=r"bias of \(8,\)"):
        native.lstm_cell(gates, cell, h, bias=torch.zeros(7))             # one short: the loop would read past it
    with pytest.raises(ValueError, match=r"bias of \(4,\)"):
        native.prior_sample(torch.zeros(4, 4), torch.zeros(4, 2), torch.zeros(4, 2), torch.zeros(4, 2),
                            bias=torch.zeros(4).double())
    x, b1, w, b2, out = torch.zeros(4, 3), torch.zeros(3), torch.zeros(2, 3), torch.zeros(2), torch.zeros(4, 2)
    with pytest.raises(ValueError, match="head: x"):
        native.head(x, b1, torch.zeros(3, 2), b2, out, 0.01)              # (in, out), not nn.Linear's (out, in)
    with pytest.raises(ValueError, match="head: x"):
        native.head(x, b1, w, b2, torch.zeros(3, 2), 0.01)
    with pytest.raises(ValueError, match=r"bias of \(3,\)"):
        native.head(x, torch.zeros(2), w, b2, out, 0.01)
    with pytest.raises(ValueError, match="fp32"):
        native.head(x.double(), b1, w, b2, out, 0.01)
    with pytest.raises(ValueError, match="unit column stride"):
        native.head(torch.zeros(3, 4).t(), b1, w, b2, out, 0.01)
    wide = kernels.HEAD_MAX_WIDTH + 1
    with pytest.raises(ValueError, match="at most"):
        native.head(torch.zeros(1, wide), torch.zeros(wide), torch.zeros(2, wide), b2, torch.zeros(1, 2), 0.01)
    with pytest.raises(ValueError, match=r"bias of \(2,\)"):
        native.bias_leaky(out, torch.zeros(3), 0.01)
    with pytest.raises(ValueError, match="unit column stride"):
        native.bias_leaky(torch.zeros(2, 4).t(), torch.zeros(2), 0.01)


def test_it_runs_on_torchs_openmp_runtime_and_its_thread_count(native):
    """One libgomp in the process (torch's), and the same result at 1 and 2 threads (rows are
    split, never reduced across threads)."""
    with open("/proc/self/maps") as maps:
        libgomp = {line.split()[-1] for line in maps if "/libgomp" in line}
    assert len(libgomp) <= 1, libgomp
    assert native.openmp == "" or {native.openmp} == libgomp
    generator = torch.Generator().manual_seed(3)
    gates = torch.randn(4096, 4 * 32, generator=generator).bfloat16()
    results, threads = [], torch.get_num_threads()
    try:
        for n in (1, 2):
            torch.set_num_threads(n)
            cell, h = torch.ones(4096, 32), torch.empty(4096, 32, dtype=torch.bfloat16)
            native.lstm_cell(gates, cell, h)
            results.append((cell, h))
    finally:
        torch.set_num_threads(threads)
    assert torch.equal(results[0][0], results[1][0]) and torch.equal(results[0][1], results[1][1])


def test_the_build_is_cached_and_keyed_by_its_inputs(native, tmp_path, monkeypatch):
    monkeypatch.setenv("ZFORCE_CACHE_DIR", str(tmp_path))
    first, cached = kernels._build(kernels._compiler(), native.openmp)
    stamp = first.stat().st_mtime_ns
    assert not cached and kernels._build(kernels._compiler(), native.openmp) == (first, True)
    assert first.stat().st_mtime_ns == stamp
    serial, _ = kernels._build(kernels._compiler(), "")  # another OpenMP setting: another file
    assert serial != first and sorted(p.name for p in tmp_path.iterdir()) == sorted([first.name, serial.name])


def test_actors_starting_together_build_one_library(tmp_path):
    """Four processes load the loops at once into an empty cache: each gets them, from one file,
    and no scratch folder is left behind."""
    script = "from zforce.planner import kernels; k = kernels.load(); print(k.path if k else kernels.unavailable())"
    env = {**os.environ, "ZFORCE_CACHE_DIR": str(tmp_path / "cache")}
    children = [subprocess.Popen([sys.executable, "-c", script], env=env, stdout=subprocess.PIPE, text=True)
                for _ in range(4)]
    try:
        paths = {child.communicate(timeout=240)[0].strip() for child in children}
    finally:
        for child in children:
            child.kill() if child.poll() is None else None
    assert all(child.returncode == 0 for child in children)
    (path,) = paths
    assert [p.name for p in (tmp_path / "cache").iterdir()] == [Path(path).name]


def test_a_damaged_cached_library_is_built_again(native, tmp_path, monkeypatch):
    monkeypatch.setenv("ZFORCE_CACHE_DIR", str(tmp_path))
    path, _ = kernels._build(kernels._compiler(), native.openmp)
    path.write_bytes(b"\x7fELF truncated by a full disk")
    kernels.load.cache_clear()
    try:
        loaded = kernels.load()
    finally:
        kernels.load.cache_clear()
    assert loaded is not None and loaded.path == path and path.stat().st_size > 1000


def test_a_cache_folder_others_may_write_is_never_used(native, tmp_path, monkeypatch):
    """A library in the cache is code the actor runs: a folder another user may write (a shared
    /tmp's zforce-<uid> planted by someone else) is skipped, and with no folder of our own the
    planner runs the torch ops."""
    shared, scratch = tmp_path / "shared", tmp_path / "tmp"
    shared.mkdir(mode=0o777)
    shared.chmod(0o777)
    scratch.mkdir()
    monkeypatch.setenv("ZFORCE_CACHE_DIR", str(shared))
    monkeypatch.setattr(kernels.tempfile, "tempdir", str(scratch))
    built, _ = kernels._build(kernels._compiler(), native.openmp)
    assert built.parent == scratch / f"zforce-{os.getuid()}" and not any(shared.iterdir())
    assert oct(built.parent.stat().st_mode & 0o777) == oct(0o700)
    built.parent.chmod(0o777)  # now the fallback is open to others too: nothing is used
    with pytest.raises(RuntimeError, match="alone"):
        kernels._build(kernels._compiler(), native.openmp)
    built.parent.chmod(0o700)
    if os.geteuid() == 0:  # owned by another user (root can hand it over): skipped as well
        os.chown(built.parent, 12345, -1)
        assert not kernels._private(built.parent)
    link = tmp_path / "link"
    link.symlink_to(scratch)
    assert not kernels._private(link)  # a link may point anywhere: never followed


def test_no_compiler_falls_back_to_the_torch_ops(monkeypatch, tmp_path, caplog):
    monkeypatch.setenv("ZFORCE_CACHE_DIR", str(tmp_path))
    monkeypatch.setenv("CC", str(tmp_path / "no-such-cc"))
    kernels.load.cache_clear()
    try:
        with caplog.at_level("WARNING"):
            assert kernels.load() is None
        assert "no-such-cc" in kernels.unavailable() and "runs torch ops instead" in caplog.text
        model = random_model()
        fused = FusedRollout(model)
        assert fused.native is None
        eps = torch.randn(4, 3, 6)
        got = fused.run(model.model.initial_state(4), eps, reward=Recording()).returns.clone()
    finally:
        monkeypatch.undo()
        kernels.load.cache_clear()
    compiled = FusedRollout(model)
    assert compiled.native is not None
    want = compiled.run(model.model.initial_state(4), eps, reward=Recording()).returns
    assert torch.allclose(got, want, atol=1e-5)


def test_a_read_only_cache_builds_in_the_temporary_directory(native, tmp_path, monkeypatch):
    cache, scratch = tmp_path / "ro", tmp_path / "tmp"
    cache.mkdir()
    scratch.mkdir()
    monkeypatch.setenv("ZFORCE_CACHE_DIR", str(cache))
    monkeypatch.setattr(kernels.tempfile, "tempdir", str(scratch))
    # os.access says what this user may write (root: everything, so a chmod proves nothing in CI).
    monkeypatch.setattr(kernels, "_writable", lambda folder: folder != cache)
    built, _ = kernels._build(kernels._compiler(), native.openmp)
    assert built.parent == scratch / f"zforce-{os.getuid()}" and built.exists() and not any(cache.iterdir())
    assert kernels._build(kernels._compiler(), native.openmp) == (built, True)  # found there the next time


# ------------------------------------------------------------------------------------ noise
def test_philox_matches_the_published_known_answers(native):
    """Random123's kat_vectors for philox4x32-10."""
    cases = [([0, 0, 0, 0], [0, 0], [0x6627E8D5, 0xE169C58D, 0xBC57AC4C, 0x9B00DBD8]),
             ([0xFFFFFFFF] * 4, [0xFFFFFFFF] * 2, [0x408F276D, 0x41C83B0E, 0xA20BC7C6, 0x6D5451FD]),
             ([0x243F6A88, 0x85A308D3, 0x13198A2E, 0x03707344], [0xA4093822, 0x299F31D0],
              [0xD16CFE09, 0x94FDCCEB, 0x5001E420, 0x24126EA1])]
    for counter, key, want in cases:
        assert native.philox(counter, key) == want


def test_the_load_time_check_refuses_a_wrong_noise_loop(native):
    """kernels._check (run before the loops are used) covers the noise: a generator that gives
    the wrong Philox block, or draws that are not standard normal, is refused."""
    kernels._check(native)
    wrong_block = copy.copy(native)
    wrong_block._philox = lambda counter, key, out: None  # leaves the block zero
    with pytest.raises(RuntimeError, match="Philox"):
        kernels._check(wrong_block)
    zeros = copy.copy(native)
    zeros._normal = lambda pointer, count, seed: ctypes.memset(pointer, 0, count * 4)
    with pytest.raises(RuntimeError, match="standard normal"):
        kernels._check(zeros)
    def fill_uniform(pointer, count, seed):
        values = torch.rand(count)  # held until the copy is done
        ctypes.memmove(pointer, values.data_ptr(), count * 4)

    uniform = copy.copy(native)
    uniform._normal = fill_uniform
    with pytest.raises(RuntimeError, match="standard normal"):
        kernels._check(uniform)


def test_the_load_time_check_refuses_wrong_layer_ends(native):
    """_check covers the fp32 path's loops: a cell step or a prior sample that drops the bias,
    a head without its activation, a bias pass that skips the leaky ReLU are each refused."""
    def without_bias(method):
        return lambda *args, bias=None: method(*args)

    def linear_head(x, bias1, weight, bias2, out, leak):
        return out.copy_(torch.nn.functional.linear(x + bias1, weight, bias2))

    breakages = {"LSTM cell": ("lstm_cell", without_bias(native.lstm_cell)),
                 "prior sample": ("prior_sample", without_bias(native.prior_sample)),
                 "head": ("head", linear_head),
                 "bias and leaky": ("bias_leaky", lambda y, bias, leak: y.add_(bias))}
    for message, (name, broken) in breakages.items():
        wrong = copy.copy(native)
        setattr(wrong, name, broken)
        with pytest.raises(RuntimeError, match=message):
            kernels._check(wrong)


def test_normal_draws_are_standard_normal(native):
    """Moments, tails and the Kolmogorov-Smirnov distance of 2^21 draws (at 1 % significance);
    the four planes a block writes are uncorrelated, as are neighbours."""
    n = 2 ** 21
    x = native.normal(torch.empty(n), seed=2026).double()
    assert abs(x.mean()) < 4 / n ** 0.5 and abs(x.var() - 1) < 4 * (2 / n) ** 0.5
    assert abs((x ** 3).mean()) < 0.01 and abs((x ** 4).mean() - 3) < 0.03
    assert abs((x.abs() > 2).double().mean() - 0.0455) < 0.001 and abs((x.abs() > 3).double().mean() - 0.0027) < 0.0003
    cdf = 0.5 * (1 + torch.erf(x.sort().values / 2 ** 0.5))
    assert (cdf - torch.arange(1, n + 1, dtype=torch.float64) / n).abs().max() < 1.63 / n ** 0.5
    planes = x.reshape(4, -1)
    correlation = torch.corrcoef(torch.cat([planes, x[1:].reshape(1, -1)[:, : planes.shape[1]]]))
    assert (correlation - torch.eye(5, dtype=torch.float64)).abs().max() < 5 / (n / 4) ** 0.5


def test_normal_draws_are_a_function_of_the_seed_alone(native):
    a, b = native.normal(torch.empty(1001), 7), native.normal(torch.empty(1001), 7)
    assert torch.equal(a, b) and not torch.equal(a, native.normal(torch.empty(1001), 8))
    assert a.isfinite().all() and a[-1] != 0  # the tail past the last whole block is drawn too
    threads = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        one = native.normal(torch.empty(300_001), 2 ** 64 - 1)
        torch.set_num_threads(2)
        assert torch.equal(one, native.normal(torch.empty(300_001), 2 ** 64 - 1))
    finally:
        torch.set_num_threads(threads)
    with pytest.raises(ValueError, match="seed"):
        native.normal(torch.empty(4), -1)
    with pytest.raises(ValueError, match="contiguous fp32"):
        native.normal(torch.empty(4, 4).t(), 0)


def test_the_planner_draws_its_noise_from_its_generator(native):
    model = random_model()
    planner = Planner(model, PlannerConfig(candidates=16, horizon=3, execute=2), reward=Recording())
    first = planner.noise((16, 3, 6), torch.Generator().manual_seed(1))
    assert torch.equal(first, planner.noise((16, 3, 6), torch.Generator().manual_seed(1)))
    assert not torch.equal(first, planner.noise((16, 3, 6), torch.Generator().manual_seed(2)))
    torch.manual_seed(4)
    default = planner.noise((16, 3, 6))
    torch.manual_seed(4)
    assert torch.equal(default, planner.noise((16, 3, 6)))  # None: torch's default generator
    off = Planner(model, PlannerConfig(candidates=16, horizon=3, execute=2, native=False), reward=Recording())
    assert off.rollout.native is None
    assert torch.equal(off.noise((16, 3, 6), torch.Generator().manual_seed(1)),
                       torch.randn((16, 3, 6), generator=torch.Generator().manual_seed(1)))
