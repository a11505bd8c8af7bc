"""Grouped marginal factors of ``TrajectoryDistribution`` against the Cholesky factor of the
dense covariance ``H Σ Hᵀ + σ²I`` built row by row from the basis, with and without autograd,
per element and with one shared weight factor, on one thread and split over several."""

import pytest
import torch
from torch.distributions import MultivariateNormal

from mp import BMP, ProDMP, ProMP
from mp.distribution import TrajectoryDistribution, check_scale_tril

F64 = torch.float64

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


def _dense(mp, mean, tril, times, vals, index, kind, noise):
    """Mean and covariance of the grouped points from the dense design matrix H, float64.

    H's rows are basis rows in DoF-major (d, q, k) order; the offset comes from the MP's own
    trajectory at zero weights (boundary terms only), so the linear part is built by hand.
    """
    orders = {"pos": [0], "vel": [1], "pos+vel": [0, 1]}[kind]
    B = mean.shape[0]
    D, W = mp.num_dof, mp.num_weights
    psi = [p.to(F64) for p in mp.basis(times)]  # [*, T, W], as the MP computes it, then float64
    L = tril.to(F64)
    sigma = L @ L.transpose(-1, -2)
    zero = mp.trajectory(torch.zeros_like(mean), times, **vals)
    offsets = [zero.pos.to(F64), zero.vel.to(F64)]  # [B, T, D]
    S, K = index.shape[-2:]
    n = D * len(orders) * K
    locs, covs = torch.empty(B, S, n, dtype=F64), torch.empty(B, S, n, n, dtype=F64)
    for b in range(B):
        idx = index if index.dim() == 2 else index[b]
        for s in range(S):
            H = torch.zeros(n, D * W, dtype=F64)
            off = torch.zeros(n, dtype=F64)
            r = 0
            for d in range(D):
                for o in orders:
                    basis = psi[o] if psi[o].dim() == 2 else psi[o][b]
                    for k in range(K):
                        H[r, d * W : (d + 1) * W] = basis[idx[s, k]]
                        off[r] = offsets[o][b, idx[s, k], d]
                        r += 1
            locs[b, s] = H @ mean[b].to(F64) + off
            covs[b, s] = H @ sigma[b] @ H.T + noise**2 * torch.eye(n, dtype=F64)
    return locs, covs


def _pairs(step, stop=40):
    pts = torch.arange(1, stop - 1, step)
    return torch.stack([pts[:-1], pts[1:]], -1)


@pytest.mark.parametrize("name", list(MPS))
@pytest.mark.parametrize("kind", ["pos", "vel", "pos+vel"])
@pytest.mark.parametrize("K", [2, 3])
@pytest.mark.parametrize("dtype", [torch.float32, F64])
@pytest.mark.parametrize("grad", [False, True])
def test_factors_equal_cholesky_of_the_dense_covariance(name, kind, K, dtype, grad):
    mp = MPS[name]()
    B = 11
    mean, tril, times, vals = _inputs(mp, B, dtype)
    tril.requires_grad_(grad)
    start = torch.arange(1, 40 - 3 * K, 3)
    index = torch.stack([start + 2 * k for k in range(K)], -1)  # overlapping groups share points
    dist = mp.distribution(mean, tril, times, noise_std=0.01, **vals)
    got = dist.marginal(index, kind=kind)
    assert got.scale_tril.dtype == dtype and got.scale_tril.requires_grad == grad
    loc, cov = _dense(mp, mean, tril.detach(), times, vals, index, kind, 0.01)
    tol = dict(rtol=1e-9, atol=1e-10) if dtype == F64 else dict(rtol=2e-5, atol=2e-5)
    torch.testing.assert_close(got.scale_tril.detach().to(F64), torch.linalg.cholesky(cov), **tol)
    torch.testing.assert_close(got.loc.detach().to(F64), loc, **tol)


@pytest.mark.parametrize("name", list(MPS))
def test_gradients_equal_those_of_the_dense_marginal(name):
    mp = MPS[name]()
    B = 6
    mean, tril, times, vals = _inputs(mp, B, F64, seed=7)
    mean.requires_grad_()
    tril.requires_grad_()
    index = _pairs(3)
    y = torch.randn(B, 40, mp.num_dof, dtype=F64, generator=torch.Generator().manual_seed(8))
    lp = mp.distribution(mean, tril, times, noise_std=0.01, **vals).marginal_log_prob(index, y, kind="pos")
    grads = torch.autograd.grad(lp.sum(), (mean, tril))
    loc, cov = _dense(mp, mean, tril, times, vals, index, "pos", 0.01)  # differentiable by hand
    pts = y.transpose(-1, -2)[:, :, index].permute(0, 2, 1, 3).reshape(B, index.shape[0], -1)  # (d, k) order
    lp_ref = MultivariateNormal(loc, cov).log_prob(pts)
    refs = torch.autograd.grad(lp_ref.sum(), (mean, tril))
    torch.testing.assert_close(lp.detach(), lp_ref.detach(), rtol=1e-10, atol=1e-9)
    # ProDMP's basis is nearly collinear near the goal: float64 rounding differs by ~1e-7 relative
    for got, ref in zip(grads, (refs[0], refs[1].tril())):  # scale_tril's upper part is not read
        torch.testing.assert_close(got, ref, rtol=1e-6, atol=1e-7 * ref.abs().max().item())


@pytest.mark.parametrize("name", list(MPS))
def test_per_element_indices_and_times(name):
    mp = MPS[name]()
    B = 9
    mean, tril, times, vals = _inputs(mp, B, F64, seed=1, batched_times=True)
    bidx = _pairs(4) + (torch.arange(B) % 3).view(B, 1, 1)
    got = mp.distribution(mean, tril, times, noise_std=0.01, **vals).marginal(bidx, kind="pos+vel").scale_tril
    _, cov = _dense(mp, mean, tril, times, vals, bidx, "pos+vel", 0.01)
    torch.testing.assert_close(got, torch.linalg.cholesky(cov), rtol=1e-9, atol=1e-10)


@pytest.mark.parametrize("grad", [False, True])
def test_a_shared_weight_factor_is_factored_once_and_matches_the_dense_one(grad, monkeypatch):
    mp = MPS["prodmp"]()
    B = 20
    mean, tril, times, vals = _inputs(mp, B, F64, seed=9)
    one = tril[:1].clone().requires_grad_(grad)
    shared = one.expand(B, -1, -1)  # a context-free covariance, as the policy hands it out
    sizes = []
    original = TrajectoryDistribution._factor
    monkeypatch.setattr(TrajectoryDistribution, "_factor", lambda self, L, *a: sizes.append(L.shape[0]) or original(self, L, *a))
    marg = mp.distribution(mean, shared, times, noise_std=0.01, **vals).marginal(_pairs(5), kind="pos+vel")
    assert sizes == [1] and marg._unbroadcasted_scale_tril.shape[0] == 1  # one factor, broadcast
    _, cov = _dense(mp, mean, shared.detach(), times, vals, _pairs(5), "pos+vel", 0.01)
    torch.testing.assert_close(marg.scale_tril.detach().expand_as(cov), torch.linalg.cholesky(cov), rtol=1e-9, atol=1e-10)


def test_a_singular_marginal_and_nan_factors_are_refused():
    mp = BMP(2, 6, 3, duration=1.0, start="pos+vel", end="vel")
    mean, tril, _, vals = _inputs(mp, 10, F64)
    times = torch.linspace(0.0, 1.0, 11, dtype=F64)
    d = mp.distribution(mean, tril, times, noise_std=0.0, **vals)
    with pytest.raises(ValueError, match="not positive definite"):
        d.marginal(torch.tensor([[0, 3]]))  # t = 0 is fixed by the start condition: zero variance
    bad = tril.clone()
    bad[4, 3, 2] = float("nan")
    d = mp.distribution(mean, bad, times, noise_std=0.01, validate_args=False, **vals)
    with pytest.raises(ValueError, match="not positive definite"):
        d.marginal(torch.tensor([[2, 3]]))


@pytest.mark.parametrize("dtype", [torch.float32, F64])
def test_check_scale_tril_names_what_is_wrong(dtype):
    g = torch.Generator().manual_seed(3)
    L = torch.randn(13, 9, 9, generator=g, dtype=dtype).tril()
    L.diagonal(dim1=-2, dim2=-1).copy_(torch.rand(13, 9, generator=g, dtype=dtype) + 0.5)
    check_scale_tril(L, 9)
    L[2, 1, 5] = -3.5
    L[7, 4, 4] = -0.25
    L[11, 8, 0] = float("inf")
    L[12, 0, 0] = float("nan")
    with pytest.raises(ValueError, match="2 NaN/inf"):
        check_scale_tril(L, 9)
    L[11, 8, 0] = L[12, 0, 0] = 0.0
    with pytest.raises(ValueError, match="strict upper part has \\|value\\| up to 3.5"):
        check_scale_tril(L, 9)
    L[2, 1, 5] = 0.0
    with pytest.raises(ValueError, match="positive diagonal .* -0.25"):
        check_scale_tril(L, 9)
    with pytest.raises(ValueError, match=r"shape \[\*B, 8, 8\], got \(13, 9, 9\)"):
        check_scale_tril(L, 8)


@pytest.mark.parametrize("make", [
    lambda: BMP(7, 11, 3, duration=2.0, start="pos+vel", end="vel"),
    lambda: ProMP(7, 8, duration=2.0),
    lambda: ProDMP(7, 8, duration=2.0),
])
def test_factors_at_training_sizes(make):
    """7 DoF and TCE's 24 consecutive pairs, as box pushing uses them."""
    mp = make()
    mean, tril, times, vals = _inputs(mp, 4, F64, seed=5)
    index = _pairs(1, stop=27)
    for kind in ("pos", "pos+vel"):
        got = mp.distribution(mean, tril, times, noise_std=1e-3, **vals).marginal(index, kind=kind).scale_tril
        _, cov = _dense(mp, mean, tril, times, vals, index, kind, 1e-3)
        torch.testing.assert_close(got, torch.linalg.cholesky(cov), rtol=1e-8, atol=1e-9)


@pytest.mark.parametrize("threads", [1, 2, 3])
@pytest.mark.parametrize("grad", [False, True])
def test_blocks_split_over_threads(threads, grad):
    """More elements than one block (chunk_size 16): the blocks run on a pool of threads."""
    mp = MPS["promp"]()
    B = 37
    mean, tril, times, vals = _inputs(mp, B, F64, seed=6)
    tril.requires_grad_(grad)
    index = _pairs(5)
    before = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        got = mp.distribution(mean, tril, times, noise_std=0.01, **vals).marginal(index).scale_tril
    finally:
        torch.set_num_threads(before)
    assert TrajectoryDistribution.chunk_size < B
    _, cov = _dense(mp, mean, tril.detach(), times, vals, index, "pos", 0.01)
    torch.testing.assert_close(got.detach(), torch.linalg.cholesky(cov), rtol=1e-9, atol=1e-10)
