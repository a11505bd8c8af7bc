"""The shared trajectory Gaussian, checked against references built by hand in the tests."""

import math

import pytest
import torch
from torch.distributions import MultivariateNormal

from mp.bmp import BMP

F64 = torch.float64


def _mps():
    """All MPs available; ProMP/ProDMP join when their modules exist."""
    out = [("bmp", BMP(3, 7, 3, duration=2.0, start="pos+vel", end="vel"))]
    try:
        from mp.promp import ProMP

        out.append(("promp", ProMP(3, 6, duration=2.0)))
    except ImportError:
        pass
    try:
        from mp.prodmp import ProDMP

        out.append(("prodmp", ProDMP(3, 6, duration=2.0)))
    except ImportError:
        pass
    return out


MPS = _mps()


def _setup(mp, B=3, seed=0, dtype=F64):
    g = torch.Generator().manual_seed(seed)
    P = mp.num_params
    mean = torch.randn(B, P, generator=g, dtype=dtype)
    a = torch.randn(B, P, P, generator=g, dtype=dtype)
    cov = a @ a.transpose(-1, -2) / P + 0.05 * torch.eye(P, dtype=dtype)
    tril = torch.linalg.cholesky(cov)
    vals = {k: torch.randn(B, mp.num_dof, generator=g, dtype=dtype) for k in mp.required_values}
    times = torch.linspace(0.02, 2.0, 100, dtype=dtype)
    return mean, tril, times, vals


def _flat(traj):
    """[*B, T, D] -> [*B, D*T], DoF-major."""
    return traj.transpose(-1, -2).reshape(*traj.shape[:-2], -1)


def _design(mp, times, vals, order=0):
    """Dense block-diagonal design matrix H [D*T, P] (DoF-major rows) and offset, by hand."""
    psi = mp.basis(times)[order]  # [T, W]
    off = mp.offset(times, mp.boundary_values(**vals))[order]
    T, W = psi.shape[-2:]
    D = mp.num_dof
    H = torch.zeros(D, T, D * W, dtype=psi.dtype)
    for d in range(D):
        H[d, :, d * W : (d + 1) * W] = psi
    return H.reshape(D * T, D * W), _flat(off)


@pytest.mark.parametrize("name, mp", MPS)
def test_mean_and_cov_match_dense_formula_and_monte_carlo(name, mp):
    mean, tril, times, vals = _setup(mp)
    dist = mp.distribution(mean, tril, times, noise_std=0.01, **vals)
    H, off = _design(mp, times, vals)
    cov_w = tril @ tril.transpose(-1, -2)
    ref_mean = (H @ mean.unsqueeze(-1)).squeeze(-1) + off
    ref_cov = H @ cov_w @ H.T + 0.01**2 * torch.eye(H.shape[0], dtype=F64)
    torch.testing.assert_close(_flat(dist.mean), ref_mean)
    torch.testing.assert_close(dist.cov, ref_cov)
    # Monte Carlo: samples are smooth (no σ), so compare with Cov - σ²I
    n = 20000
    torch.manual_seed(0)
    samples = _flat(dist.sample((n,)).pos)
    emp_mean = samples.mean(0)
    var = torch.diagonal(ref_cov - 0.01**2 * torch.eye(H.shape[0], dtype=F64), dim1=-2, dim2=-1)
    assert torch.all((emp_mean - ref_mean).abs() <= 5 * (var / n).sqrt() + 1e-9)
    emp_cov = torch.einsum("nbi,nbj->bij", samples - emp_mean, samples - emp_mean) / (n - 1)
    # std of a sample covariance entry: sqrt((σ_ii σ_jj + σ_ij²) / n)
    c = ref_cov - 0.01**2 * torch.eye(H.shape[0], dtype=F64)
    tol = 6 * ((torch.diagonal(c, dim1=-2, dim2=-1).unsqueeze(-1) * torch.diagonal(c, dim1=-2, dim2=-1).unsqueeze(-2) + c**2) / n).sqrt()
    assert torch.all((emp_cov - c).abs() <= tol + 1e-9)


@pytest.mark.parametrize("name, mp", MPS)
def test_velocity_moments(name, mp):
    mean, tril, times, vals = _setup(mp, seed=1)
    dist = mp.distribution(mean, tril, times, noise_std=0.0, **vals)
    Hv, offv = _design(mp, times, vals, order=1)
    torch.testing.assert_close(_flat(dist.vel_mean), (Hv @ mean.unsqueeze(-1)).squeeze(-1) + offv)
    ref = Hv @ (tril @ tril.transpose(-1, -2)) @ Hv.T
    torch.testing.assert_close(dist.covariance("vel"), ref)
    torch.testing.assert_close(_flat(dist.vel_std) ** 2, torch.diagonal(ref, dim1=-2, dim2=-1))


@pytest.mark.parametrize("name, mp", MPS)
def test_log_prob_and_marginals_equal_full_mvn(name, mp):
    mean, tril, times, vals = _setup(mp, seed=2)
    dist = mp.distribution(mean, tril, times, noise_std=0.01, **vals)
    full = MultivariateNormal(_flat(dist.mean), dist.cov)
    y = dist.sample((4,)).pos + 0.01 * torch.randn(4, 3, 100, mp.num_dof, dtype=F64)
    torch.testing.assert_close(dist.log_prob(y), full.log_prob(_flat(y)))
    # TCE's 24 consecutive pairs with interval 4 and offset 1
    pts = torch.arange(1, 100, 4)[:25]
    index = torch.stack([pts[:-1], pts[1:]], -1)  # [24, 2]
    D = mp.num_dof
    T = 100
    flat = (torch.arange(D).view(1, D, 1) * T + index.unsqueeze(1)).reshape(24, D * 2)  # DoF-major
    marg = dist.marginal(index)
    assert marg.batch_shape == (3, 24) and marg.event_shape == (2 * D,)
    ref = MultivariateNormal(full.loc[:, flat], full.covariance_matrix[:, flat.unsqueeze(-1), flat.unsqueeze(-2)])
    torch.testing.assert_close(marg.covariance_matrix, ref.covariance_matrix)
    yf = _flat(y)[..., flat]
    torch.testing.assert_close(dist.marginal_log_prob(index, y), ref.log_prob(yf))
    # per-episode (batched) segment indices
    bidx = torch.stack([index, index + 1, index + 2])
    torch.testing.assert_close(dist.marginal(bidx).loc[1], full.loc[1][flat + 1])


@pytest.mark.parametrize("name, mp", MPS)
def test_pos_vel_marginal(name, mp):
    mean, tril, times, vals = _setup(mp, seed=3)
    dist = mp.distribution(mean, tril, times, noise_std=0.0, **vals)
    H, off = _design(mp, times, vals)
    Hv, offv = _design(mp, times, vals, order=1)
    D = mp.num_dof
    index = torch.tensor([[10, 50]])
    T = 100
    # event order: DoF-major, then pos/vel, then points
    rows = torch.stack([H[d * T + t] if q == 0 else Hv[d * T + t] for d in range(D) for q in (0, 1) for t in (10, 50)])
    ref_cov = rows @ (tril @ tril.transpose(-1, -2)) @ rows.T
    marg = dist.marginal(index, kind="pos+vel")
    torch.testing.assert_close(marg.covariance_matrix[:, 0], ref_cov)


@pytest.mark.parametrize("name, mp", MPS)
def test_conditioning_matches_closed_form(name, mp):
    mean, tril, times, vals = _setup(mp, seed=4)
    dist = mp.distribution(mean, tril, times, noise_std=0.0, **vals)
    tv = torch.tensor([0.5, 1.2], dtype=F64)
    yv = torch.randn(3, 2, mp.num_dof, dtype=F64)
    r = 1e-2
    post = dist.condition(tv, pos=yv, noise_std=r)
    # closed form joint-Gaussian conditioning of the trajectory on the via-points, by hand
    Hg, offg = _design(mp, times, vals)
    Ho, offo = _design(mp, tv, vals)
    S = tril @ tril.transpose(-1, -2)
    Cgo = Hg @ S @ Ho.T
    Coo = Ho @ S @ Ho.T + r**2 * torch.eye(Ho.shape[0], dtype=F64)
    mg = (Hg @ mean.unsqueeze(-1)).squeeze(-1) + offg
    mo = (Ho @ mean.unsqueeze(-1)).squeeze(-1) + offo
    gain = Cgo @ torch.linalg.inv(Coo)
    ref_mean = mg + (gain @ (_flat(yv) - mo).unsqueeze(-1)).squeeze(-1)
    ref_cov = Hg @ S @ Hg.T - gain @ Cgo.transpose(-1, -2)
    torch.testing.assert_close(_flat(post.mean), ref_mean, atol=1e-8, rtol=1e-6)
    torch.testing.assert_close(post.cov, ref_cov, atol=1e-8, rtol=1e-6)
    # near noise-free via-points: mean hits the target, variance ~ 0 there
    tight = dist.condition(tv, pos=yv, noise_std=1e-7)
    hit = mp.trajectory(tight.weight_mean, tv, **vals).pos
    torch.testing.assert_close(hit, yv, atol=1e-6, rtol=0)
    at = tight.marginal(torch.tensor([[0]]), kind="pos")  # a grid point, not a via-point: finite
    assert torch.isfinite(at.loc).all()


def test_conditioning_on_velocity():
    mp = BMP(2, 8, 3, duration=2.0, start="pos", end="none")
    mean, tril, times, vals = _setup(mp, seed=5)
    dist = mp.distribution(mean, tril, times, **vals)
    tv = torch.tensor([1.0], dtype=F64)
    vv = torch.tensor([[[0.3, -0.2]]], dtype=F64).expand(3, 1, 2)
    post = dist.condition(tv, vel=vv, noise_std=1e-7)
    torch.testing.assert_close(mp.trajectory(post.weight_mean, tv, **vals).vel, vv, atol=1e-6, rtol=0)


def test_rsample_is_differentiable_and_gradcheck():
    mp = BMP(2, 5, 3, duration=1.0, start="pos+vel", end="vel")
    P = mp.num_params
    times = torch.linspace(0.1, 1.0, 6, dtype=F64)
    vals = {k: torch.randn(2, 2, dtype=F64) for k in mp.required_values}
    mean = torch.randn(2, P, dtype=F64, requires_grad=True)
    a = torch.randn(2, P, P, dtype=F64)
    tril = torch.linalg.cholesky(a @ a.transpose(-1, -2) + torch.eye(P, dtype=F64)).requires_grad_()
    index = torch.tensor([[0, 2], [2, 4]])
    y = torch.randn(2, 6, 2, dtype=F64)

    def f(mean, tril):
        # gradcheck perturbs every entry; keep the factor lower triangular
        d = mp.distribution(mean, torch.tril(tril), times, noise_std=0.05, **vals)
        return d.marginal_log_prob(index, y), d.log_prob(y)

    assert torch.autograd.gradcheck(f, (mean, tril))
    d = mp.distribution(mean, tril, times, **vals)
    d.rsample((3,)).pos.sum().backward()
    assert mean.grad is not None and torch.isfinite(mean.grad).all()


def test_float32_works():
    mp = BMP(7, 9, 3, duration=2.0, start="pos+vel", end="vel")
    mean, tril, times, vals = _setup(mp, B=8, dtype=torch.float32)
    dist = mp.distribution(mean, tril, times, **vals)
    index = torch.stack([torch.arange(0, 96, 4), torch.arange(4, 100, 4)], -1)
    lp = dist.marginal_log_prob(index, dist.sample().pos)
    assert lp.dtype == torch.float32 and lp.shape == (8, 24) and torch.isfinite(lp).all()


def test_bad_inputs_raise():
    mp = BMP(2, 6, 3, duration=1.0, start="pos", end="none")
    P = mp.num_params
    times = torch.linspace(0, 1, 5)
    y0 = torch.zeros(1, 2)
    eye = torch.eye(P).unsqueeze(0)
    with pytest.raises(ValueError, match="lower triangular"):
        mp.distribution(torch.zeros(1, P), eye + torch.triu(torch.ones(P, P), 1), times, init_pos=y0)
    with pytest.raises(ValueError, match="positive diagonal"):
        mp.distribution(torch.zeros(1, P), -eye, times, init_pos=y0)
    with pytest.raises(ValueError, match="scale_tril must have shape"):
        mp.distribution(torch.zeros(1, P), torch.eye(P + 1), times, init_pos=y0)
    with pytest.raises(ValueError, match="do not broadcast"):
        mp.distribution(torch.zeros(2, P), eye.expand(3, P, P), times, init_pos=y0)
    d = mp.distribution(torch.zeros(1, P), eye, times, init_pos=y0)
    with pytest.raises(ValueError, match="index values must lie"):
        d.marginal(torch.tensor([[0, 5]]))
    with pytest.raises(ValueError, match="kind must be one of"):
        d.marginal(torch.tensor([[0, 1]]), kind="acc")
    with pytest.raises(ValueError, match="pos must have shape"):
        d.log_prob(torch.zeros(1, 4, 2))
    zero_noise = mp.distribution(torch.zeros(1, P), eye, times, noise_std=0.0, init_pos=y0)
    with pytest.raises(ValueError, match="not positive definite"):
        zero_noise.marginal(torch.tensor([[0, 1]]))  # t = 0 is fixed by the start condition
    assert math.isfinite(d.marginal(torch.tensor([[0, 1]])).log_prob(torch.zeros(1, 1, 4)).item())


@pytest.mark.parametrize("bad", [[math.nan], [math.inf], [-math.inf], [math.inf, -math.inf]])
def test_non_finite_weights_raise_and_huge_finite_ones_do_not(bad):
    mp = BMP(2, 6, 3, duration=1.0, start="pos", end="none")
    P = mp.num_params
    times = torch.linspace(0, 1, 5)
    y0 = torch.zeros(3, 2)
    eye = torch.eye(P).expand(3, P, P)
    mean = torch.zeros(3, P)
    mean[1, : len(bad)] = torch.tensor(bad)
    with pytest.raises(ValueError, match=f"mean contains {len(bad)} NaN/inf"):
        mp.distribution(mean, eye, times, init_pos=y0)
    tril = eye.clone()
    tril[2, -1, : len(bad)] = torch.tensor(bad)
    with pytest.raises(ValueError, match="scale_tril contains"):
        mp.distribution(torch.zeros(3, P), tril, times, init_pos=y0)
    # finite float32 values whose sum overflows to inf are valid input
    huge = torch.full((3, P), 3e38)
    assert torch.isinf(huge.sum())
    mp.distribution(huge, eye, times, init_pos=y0)


@pytest.mark.parametrize("name, mp", MPS)
def test_marginals_in_threaded_blocks_match_hand_built_mvn_and_its_gradient(name, mp):
    """Batches larger than a block run in the thread pool; values and gradients must not change."""
    from mp.distribution import TrajectoryDistribution

    threads = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        B = 2 * TrajectoryDistribution.chunk_size + 5  # three blocks
        mean, tril, times, vals = _setup(mp, B=B, seed=4)
        tril = tril.clone().requires_grad_()
        noise = 0.01
        dist = mp.distribution(mean, tril, times, noise_std=noise, **vals)
        H, off = _design(mp, times, vals)
        cov = H @ tril @ tril.transpose(-1, -2) @ H.T + noise**2 * torch.eye(H.shape[0], dtype=F64)
        loc = (H @ mean.unsqueeze(-1)).squeeze(-1) + off
        D, T = mp.num_dof, 100
        pts = torch.arange(1, 98, 4)[:25]
        index = torch.stack([pts[:-1], pts[1:]], -1)
        flat = (torch.arange(D).view(1, D, 1) * T + index.unsqueeze(1)).reshape(24, 2 * D)
        ref = MultivariateNormal(loc[:, flat], cov[:, flat.unsqueeze(-1), flat.unsqueeze(-2)])
        y = dist.sample().pos + noise * torch.randn(B, T, D, dtype=F64, generator=torch.Generator().manual_seed(5))
        lp = dist.marginal_log_prob(index, y)
        lp_ref = ref.log_prob(_flat(y)[:, flat])
        torch.testing.assert_close(lp, lp_ref)
        (grad,) = torch.autograd.grad(lp.sum(), tril)
        (grad_ref,) = torch.autograd.grad(lp_ref.sum(), tril)
        # scale_tril's strict upper triangle is not read (as in torch's MultivariateNormal)
        torch.testing.assert_close(grad, grad_ref.tril())
        assert not grad.triu(1).any()
        with torch.no_grad():  # without autograd each thread writes its rows of one preallocated factor
            torch.testing.assert_close(dist.marginal_log_prob(index, y), lp_ref.detach(), rtol=1e-12, atol=1e-10)
        # per-element indices, shifted by the element's number modulo 3
        shift = (torch.arange(B) % 3).view(B, 1, 1)
        marg = dist.marginal(index + shift)
        for b in (0, 1, B - 1):
            fb = flat + shift[b, 0]
            torch.testing.assert_close(marg.loc[b].detach(), loc[b, fb].detach())
            torch.testing.assert_close(
                marg.covariance_matrix[b].detach(), cov[b][fb.unsqueeze(-1), fb.unsqueeze(-2)].detach()
            )
    finally:
        torch.set_num_threads(threads)


def test_unexpand_keeps_values_and_gradients_and_skips_the_broadcast():
    """``unexpand`` of ``base.expand(...)`` is the base itself (one memory, a direct gradient path),
    with the values and gradients of narrowing the expanded view; a view it cannot trace back
    (a stride-0 tensor of its own) is narrowed."""
    from mp.base import unexpand

    base = torch.randn(1, 4, 4, dtype=torch.float64, requires_grad=True)
    x = base.expand(7, 4, 4)
    out = unexpand(x, 2)
    assert out.shape == (1, 4, 4) and torch.equal(out, x[:1])
    assert "Slice" not in type(out.grad_fn).__name__
    w = torch.randn(1, 4, 4, dtype=torch.float64)
    (out * w).sum().backward()
    grad = base.grad.clone()
    base.grad = None
    (x.narrow(0, 0, 1) * w).sum().backward()
    assert torch.equal(grad, base.grad)
    # a [4, 4] base expanded to [3, 5, 4, 4], and a non-contiguous base
    b2 = torch.randn(4, 4, requires_grad=True)
    assert unexpand(b2.expand(3, 5, 4, 4), 2).shape == (1, 1, 4, 4)
    b3 = torch.randn(4, 4, requires_grad=True).t()
    u3 = unexpand(b3.expand(6, 4, 4), 2)
    assert torch.equal(u3[0], b3) and u3.shape == (1, 4, 4)
    # no stride-0 dim: the tensor itself; a leaf with stride 0 and no base: narrowed
    y = torch.randn(3, 4, 4)
    assert unexpand(y, 2) is y
    leaf = torch.randn(4, 4).expand(5, 4, 4).detach().requires_grad_()
    assert unexpand(leaf, 2).shape == (1, 4, 4)
    # a part of a base broadcast (its first column only) is not the base: narrowed, values kept
    part = torch.randn(4, 4, requires_grad=True)[:, :1]
    u4 = unexpand(part.expand(2, 4, 1).unsqueeze(0).expand(3, 2, 4, 1), 2)
    assert u4.shape == (1, 1, 4, 1) and torch.equal(u4[0, 0], part)
    # shared_factor: the one matrix of an expanded batch, None for a batch of several
    from mp.base import shared_factor

    assert shared_factor(x).shape == (1, 4, 4) and torch.equal(shared_factor(x)[0], base[0])
    assert shared_factor(torch.randn(3, 4, 4)) is None
