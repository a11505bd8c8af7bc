"""The compiled marginal kernel (mp/_cpairs.c) against Cholesky factors of the dense covariance
built by hand, and its fallback, checks and errors."""

import shutil

import pytest
import torch

from mp import BMP, ProDMP, ProMP, _pair_kernel
from mp.distribution import TrajectoryDistribution, check_scale_tril

F64 = torch.float64
HAVE_CC = shutil.which("cc") is not None or shutil.which("gcc") is not None

needs_kernel = pytest.mark.skipif(not _pair_kernel.available(), reason="mp._cpairs not built")


def test_kernel_is_built_where_a_compiler_is():
    # setup.py builds it with optional=True, so a broken build would otherwise go unnoticed
    if not HAVE_CC:
        pytest.skip("no C compiler here")
    assert _pair_kernel.available()


MPS = {
    "bmp": lambda: BMP(3, 7, 3, duration=2.0, start="pos+vel", end="vel"),
    "promp": lambda: ProMP(3, 6, duration=2.0),
    "prodmp": lambda: ProDMP(3, 5, duration=2.0),
}


def _inputs(mp, B, dtype, seed=0, batched_times=False):
    g = torch.Generator().manual_seed(seed)
    P = mp.num_params
    mean = torch.randn(B, P, generator=g, dtype=F64)
    a = torch.randn(B, P, P, generator=g, dtype=F64)
    tril = torch.linalg.cholesky(a @ a.transpose(-1, -2) / P + 0.05 * torch.eye(P, dtype=F64))
    vals = {k: torch.randn(B, mp.num_dof, generator=g, dtype=F64).to(dtype) for k in mp.required_values}
    times = torch.linspace(0.02, 2.0, 40, dtype=F64)
    if batched_times:  # each element on its own grid inside the interval
        times = times * (1 - 0.05 * torch.rand(B, 1, generator=g, dtype=F64))
    return mean.to(dtype), tril.to(dtype), times.to(dtype), vals


def _reference_factor(mp, mean, tril, times, vals, index, kind, noise):
    """Cholesky of the dense covariance [H_p; H_v] Σ [H_p; H_v]ᵀ + σ²I sliced at index, float64."""
    orders = {"pos": [0], "vel": [1], "pos+vel": [0, 1]}[kind]
    B = mean.shape[0]
    D, W, T = mp.num_dof, mp.num_weights, times.shape[-1]
    # the basis in the inputs' dtype, as the MP computes it, then exact float64 arithmetic
    psi = [p.to(F64) for p in mp.basis(times)]  # [*, T, W]
    L = tril.to(F64)
    sigma = L @ L.transpose(-1, -2)
    S, K = index.shape[-2:]
    n = D * len(orders) * K
    out = torch.empty(B, S, n, n, dtype=F64)
    for b in range(B):
        rows = []  # rows of H for DoF-major (d, q, k) order
        idx = index if index.dim() == 2 else index[b]
        for s in range(S):
            H = torch.zeros(n, D * W, dtype=F64)
            r = 0
            for d in range(D):
                for o in orders:
                    basis = psi[o] if psi[o].dim() == 2 else psi[o][b]
                    for k in range(K):
                        H[r, d * W : (d + 1) * W] = basis[idx[s, k]]
                        r += 1
            cov = H @ sigma[b] @ H.T + noise**2 * torch.eye(n, dtype=F64)
            out[b, s] = torch.linalg.cholesky(cov)
    return out


@needs_kernel
@pytest.mark.parametrize("name", list(MPS))
@pytest.mark.parametrize("kind", ["pos", "vel", "pos+vel"])
@pytest.mark.parametrize("K", [2, 3])
@pytest.mark.parametrize("dtype", [torch.float32, F64])
def test_kernel_factors_equal_cholesky_of_dense_covariance(name, kind, K, dtype):
    mp = MPS[name]()
    B = 11  # one full group of 8 lanes and a padded one
    mean, tril, times, vals = _inputs(mp, B, dtype)
    start = torch.arange(1, 40 - 3 * K, 3)
    index = torch.stack([start + 2 * k for k in range(K)], -1)  # overlapping groups share points
    noise = 0.01
    dist = mp.distribution(mean, tril, times, noise_std=noise, **vals)
    got = dist.marginal(index, kind=kind).scale_tril
    assert got.dtype == dtype
    ref = _reference_factor(mp, mean, tril, times, vals, index, kind, noise)
    tol = dict(rtol=1e-9, atol=1e-10) if dtype == F64 else dict(rtol=2e-6, atol=2e-6)
    torch.testing.assert_close(got.to(F64), ref, **tol)


@needs_kernel
@pytest.mark.parametrize("name", list(MPS))
def test_kernel_with_per_element_indices_and_times(name):
    mp = MPS[name]()
    B = 9
    mean, tril, times, vals = _inputs(mp, B, F64, seed=1, batched_times=True)
    pts = torch.arange(1, 37, 4)
    index = torch.stack([pts[:-1], pts[1:]], -1)
    bidx = index + (torch.arange(B) % 3).view(B, 1, 1)
    dist = mp.distribution(mean, tril, times, noise_std=0.01, **vals)
    got = dist.marginal(bidx, kind="pos+vel").scale_tril
    ref = _reference_factor(mp, mean, tril, times, vals, bidx, "pos+vel", 0.01)
    torch.testing.assert_close(got, ref, rtol=1e-9, atol=1e-10)


@needs_kernel
def test_kernel_values_match_the_pytorch_path_that_gradients_use(monkeypatch):
    """With autograd the PyTorch path runs (one forward, one backward); without, the kernel:
    old and new log-likelihoods of a training step must agree."""
    mp = MPS["prodmp"]()
    mean, tril, times, vals = _inputs(mp, 20, torch.float32, seed=2)
    tril = tril.clone().requires_grad_()
    pts = torch.arange(0, 40, 3)
    index = torch.stack([pts[:-1], pts[1:]], -1)
    y = torch.randn(20, 40, 3)
    calls = []
    original = _pair_kernel.pair_factors
    monkeypatch.setattr(_pair_kernel, "pair_factors", lambda *a: calls.append(1) or original(*a))
    d = mp.distribution(mean, tril, times, noise_std=0.01, **vals)
    lp = d.marginal_log_prob(index, y)
    (g,) = torch.autograd.grad(lp.sum(), tril)
    assert not calls and g.abs().sum() > 0  # the gradient path never runs the kernel
    with torch.no_grad():
        lp_kernel = mp.distribution(mean, tril, times, noise_std=0.01, **vals).marginal_log_prob(index, y)
    assert calls
    torch.testing.assert_close(lp_kernel, lp.detach(), rtol=1e-6, atol=1e-4)


@needs_kernel
def test_kernel_rejects_a_singular_marginal_and_nan_factors():
    mp = BMP(2, 6, 3, duration=1.0, start="pos+vel", end="vel")
    mean, tril, times, vals = _inputs(mp, 10, F64)
    times = torch.linspace(0.0, 1.0, 11, dtype=F64)
    d = mp.distribution(mean, tril, times, noise_std=0.0, **vals)
    with pytest.raises(ValueError, match="not positive definite"):
        d.marginal(torch.tensor([[0, 3]]))  # t = 0 is fixed by the start condition: zero variance
    bad = tril.clone()
    bad[4, 3, 2] = float("nan")
    d = mp.distribution(mean, bad, times, noise_std=0.01, validate_args=False, **vals)
    with pytest.raises(ValueError, match="not positive definite"):
        d.marginal(torch.tensor([[2, 3]]))


@needs_kernel
@pytest.mark.parametrize("dtype", [torch.float32, F64])
def test_check_tril_counts_nonfinite_and_finds_upper_and_diagonal(dtype):
    g = torch.Generator().manual_seed(3)
    L = torch.randn(13, 9, 9, generator=g, dtype=dtype).tril()
    L.diagonal(dim1=-2, dim2=-1).copy_(torch.rand(13, 9, generator=g, dtype=dtype) + 0.5)
    nonfinite, upper, diag = _pair_kernel.check_tril(L)
    assert (nonfinite, upper) == (0, 0.0)
    assert diag == pytest.approx(L.diagonal(dim1=-2, dim2=-1).min().item())
    L[2, 1, 5] = -3.5
    L[7, 4, 4] = -0.25
    L[11, 8, 0] = float("inf")
    L[12, 0, 0] = float("nan")
    nonfinite, upper, diag = _pair_kernel.check_tril(L)
    assert nonfinite == 2 and upper == 3.5 and diag == -0.25
    with pytest.raises(ValueError, match="2 NaN/inf"):
        check_scale_tril(L, 9)
    L[11, 8, 0] = L[12, 0, 0] = 0.0
    with pytest.raises(ValueError, match="strict upper part has \\|value\\| up to 3.5"):
        check_scale_tril(L, 9)
    L[2, 1, 5] = 0.0
    with pytest.raises(ValueError, match="positive diagonal .* -0.25"):
        check_scale_tril(L, 9)


def test_pytorch_path_without_the_kernel(monkeypatch):
    """The fallback (no compiler at install time) gives the same factors."""
    mp = MPS["bmp"]()
    mean, tril, times, vals = _inputs(mp, 5, F64, seed=4)
    pts = torch.arange(1, 38, 4)
    index = torch.stack([pts[:-1], pts[1:]], -1)
    monkeypatch.setattr(_pair_kernel, "_cpairs", None)
    assert not _pair_kernel.available() and _pair_kernel.check_tril(tril) is None
    got = mp.distribution(mean, tril, times, noise_std=0.01, **vals).marginal(index).scale_tril
    ref = _reference_factor(mp, mean, tril, times, vals, index, "pos", 0.01)
    torch.testing.assert_close(got, ref, rtol=1e-9, atol=1e-10)


@needs_kernel
@pytest.mark.parametrize("make", [
    lambda: BMP(7, 11, 3, duration=2.0, start="pos+vel", end="vel"),
    lambda: ProMP(7, 8, duration=2.0),
    lambda: ProDMP(7, 8, duration=2.0),
    lambda: ProMP(9, 5, duration=2.0),  # D = 9: a Gram row block of four plus a rest of one
])
def test_kernel_at_benchmark_sizes(make):
    """7 DoF (Gram rows in blocks of four, then the rest), TCE's 24 consecutive pairs."""
    mp = make()
    mean, tril, times, vals = _inputs(mp, 10, F64, seed=5)
    pts = torch.arange(0, 40, 1)[:25]
    index = torch.stack([pts[:-1], pts[1:]], -1)
    for kind in ("pos", "pos+vel"):
        got = mp.distribution(mean, tril, times, noise_std=1e-3, **vals).marginal(index, kind=kind).scale_tril
        ref = _reference_factor(mp, mean, tril, times, vals, index, kind, 1e-3)
        torch.testing.assert_close(got, ref, rtol=1e-8, atol=1e-9)


@needs_kernel
@pytest.mark.parametrize("threads", [1, 2, 3])
@pytest.mark.parametrize("openmp", [True, False])
def test_kernel_thread_splits(threads, openmp, monkeypatch):
    """On PyTorch's OpenMP threads (whole groups of eight per thread) or on Python threads."""
    if openmp and _pair_kernel._OPENMP is None:
        pytest.skip("PyTorch's OpenMP runtime was not found")
    if not openmp:
        monkeypatch.setattr(_pair_kernel, "_OPENMP", None)
    mp = MPS["promp"]()
    mean, tril, times, vals = _inputs(mp, 21, F64, seed=6)
    pts = torch.arange(0, 40, 5)
    index = torch.stack([pts[:-1], pts[1:]], -1)
    before = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        d = mp.distribution(mean, tril, times, noise_std=0.01, **vals)
        got = d.marginal(index).scale_tril
        bad = tril.clone()
        bad[19, 0, 3] = 1.0  # found whichever thread checks element 19
        with pytest.raises(ValueError, match="strict upper part"):
            mp.distribution(mean, bad, times, **vals)
    finally:
        torch.set_num_threads(before)
    ref = _reference_factor(mp, mean, tril, times, vals, index, "pos", 0.01)
    torch.testing.assert_close(got, ref, rtol=1e-9, atol=1e-10)
