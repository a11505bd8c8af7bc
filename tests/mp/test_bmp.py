"""BMP against scipy's BSpline and the boundary conditions of Liao et al. (2024)."""

import numpy as np
import pytest
import torch
from scipy.interpolate import BSpline

from mp.bmp import BMP
from mp.bspline import clamped_uniform_knots

F64 = torch.float64


def _scipy_basis(knots: np.ndarray, degree: int, u: np.ndarray, nu: int = 0) -> np.ndarray:
    n = len(knots) - degree - 1
    spline = BSpline(knots, np.eye(n), degree, extrapolate=False)
    if nu:
        spline = spline.derivative(nu)
    out = spline(u)
    return np.nan_to_num(out)


@pytest.mark.parametrize("degree", [1, 2, 3, 4, 5])
def test_basis_and_derivatives_match_scipy(degree):
    u = np.concatenate([np.linspace(0.0, 1.0, 97), np.random.default_rng(degree).uniform(0, 1, 50)])
    for n in range(degree + 1, 21):
        knots = clamped_uniform_knots(n, degree)
        # independent knot vector: p+1 zeros, uniform interior, p+1 ones
        ref_knots = np.concatenate([np.zeros(degree), np.linspace(0, 1, n - degree + 1), np.ones(degree)])
        np.testing.assert_allclose(knots.numpy(), ref_knots, atol=1e-15)
        bmp = BMP(1, n, degree, duration=1.0, start="none", end="none", baseline="none")
        b0, b1, b2 = bmp._spline_bases(torch.tensor(u, dtype=F64))
        np.testing.assert_allclose(b0.numpy(), _scipy_basis(ref_knots, degree, u), atol=1e-10)
        # derivative of order >= degree jumps at knots: compare away from them
        off_knot = np.abs(u[:, None] - ref_knots[None, :]).min(-1) > 1e-9
        smooth1 = off_knot if degree == 1 else slice(None)
        np.testing.assert_allclose(b1.numpy()[smooth1], _scipy_basis(ref_knots, degree, u, 1)[smooth1], atol=1e-10)
        if degree >= 2:
            smooth2 = off_knot if degree == 2 else slice(None)
            np.testing.assert_allclose(
                b2.numpy()[smooth2], _scipy_basis(ref_knots, degree, u, 2)[smooth2], atol=1e-9
            )
        else:
            assert torch.all(b2 == 0)
        # partition of unity and the clamped ends
        np.testing.assert_allclose(b0.sum(-1).numpy(), 1.0, atol=1e-12)
        assert b0[0, 0] == 1.0 and b0[96, -1] == 1.0


def test_time_derivatives_scale_with_duration():
    """ẏ(t) = y'(u) / T and ÿ(t) = y''(u) / T² on t = t0 + uT."""
    T, t0 = 2.5, 0.5
    bmp = BMP(1, 8, 3, duration=T, t0=t0, start="none", end="none", baseline="none")
    knots = bmp.knots.numpy()
    c = np.random.default_rng(0).normal(size=8)
    u = np.linspace(0, 1, 41)
    traj = bmp.trajectory(torch.tensor(c).unsqueeze(0), torch.tensor(t0 + T * u))
    s = BSpline(knots, c, 3)
    np.testing.assert_allclose(traj.pos[0, :, 0].numpy(), s(u), atol=1e-12)
    np.testing.assert_allclose(traj.vel[0, :, 0].numpy(), s.derivative(1)(u) / T, atol=1e-11)
    np.testing.assert_allclose(traj.acc[0, :, 0].numpy(), s.derivative(2)(u) / T**2, atol=1e-10)
    # velocity() alone: the same derivative
    vel = bmp.velocity(torch.tensor(c).unsqueeze(0), torch.tensor(t0 + T * u))
    np.testing.assert_allclose(vel[0, :, 0].numpy(), s.derivative(1)(u) / T, atol=1e-11)


def test_weights_scale_scales_the_residual_control_points():
    """Start pos+vel, end vel, constant baseline: free control points c_i = y0 + s·w_i, then
    c_0 = y0, c_1 = y0 + Δ/p·T·ẏ0, c_{n-2} = c_{n-1} − Δ/p·T·ẏe, built by hand for scipy."""
    n, p, T, s = 9, 3, 2.0, 0.4
    bmp = BMP(1, n, p, duration=T, start="pos+vel", end="vel", weights_scale=s)
    rng = np.random.default_rng(1)
    w = rng.normal(size=bmp.num_weights)
    y0, v0, ve = 0.3, -0.5, 0.2
    span = (1.0 / (n - p)) / p * T
    c = np.empty(n)
    c[0], c[1] = y0, y0 + span * v0
    c[[*range(2, n - 2), n - 1]] = y0 + s * w  # the free points: all but 0, 1 and n-2
    c[n - 2] = c[n - 1] - span * ve
    u = np.linspace(0, 1, 51)
    vals = {k: torch.tensor([[v]], dtype=torch.float64) for k, v in (("init_pos", y0), ("init_vel", v0), ("end_vel", ve))}
    traj = bmp.trajectory(torch.tensor(w).unsqueeze(0), torch.tensor(T * u), **vals)
    spline = BSpline(bmp.knots.numpy(), c, p)
    np.testing.assert_allclose(traj.pos[0, :, 0].numpy(), spline(u), atol=1e-12)
    np.testing.assert_allclose(traj.vel[0, :, 0].numpy(), spline.derivative(1)(u) / T, atol=1e-11)
    np.testing.assert_allclose(bmp.control_points(torch.tensor(w).unsqueeze(0), **vals)[0, :, 0].numpy(), c, atol=1e-12)
    with pytest.raises(ValueError, match="weights_scale must be a positive"):
        BMP(1, n, p, weights_scale=0.0)


CONDITIONS = ["none", "pos", "pos+vel", "vel"]


@pytest.mark.parametrize("start", CONDITIONS)
@pytest.mark.parametrize("end", CONDITIONS)
@pytest.mark.parametrize("degree", [2, 3, 5])
def test_boundary_conditions_hold_exactly(start, end, degree):
    D, T = 3, 1.7
    bmp = BMP(D, 10, degree, duration=T, start=start, end=end)
    g = torch.Generator().manual_seed(hash((start, end, degree)) % 2**31)
    B = 5
    vals = {k: torch.randn(B, D, generator=g, dtype=F64) for k in bmp.required_values}
    w = 3 * torch.randn(B, bmp.num_params, generator=g, dtype=F64)
    times = torch.tensor([0.0, T], dtype=F64)
    traj = bmp.trajectory(w, times, **vals)
    if "pos" in start:
        torch.testing.assert_close(traj.pos[:, 0], vals["init_pos"], atol=1e-8, rtol=0)
    if "vel" in start:
        torch.testing.assert_close(traj.vel[:, 0], vals["init_vel"], atol=1e-8, rtol=0)
    if "pos" in end:
        torch.testing.assert_close(traj.pos[:, 1], vals["end_pos"], atol=1e-8, rtol=0)
    if "vel" in end:
        torch.testing.assert_close(traj.vel[:, 1], vals["end_vel"], atol=1e-8, rtol=0)


def test_end_velocity_only_leaves_end_position_free():
    bmp = BMP(2, 9, 3, duration=2.0, start="pos+vel", end="vel")
    y0, v0, ve = torch.zeros(2, 2, dtype=F64), torch.zeros(2, 2, dtype=F64), torch.zeros(2, 2, dtype=F64)
    w = torch.zeros(2, bmp.num_params, dtype=F64)
    w[1, bmp.num_weights - 1] = 1.0  # last control point of DoF 0
    times = torch.tensor([2.0], dtype=F64)
    traj = bmp.trajectory(w, times, init_pos=y0, init_vel=v0, end_vel=ve)
    assert traj.pos[0, 0, 0] == 0 and abs(traj.pos[1, 0, 0] - 1.0) < 1e-12
    assert traj.vel.abs().max() < 1e-12


def test_velocity_control_points_bound_the_velocity_profile():
    bmp = BMP(2, 9, 3, duration=2.0, start="pos+vel", end="vel")
    g = torch.Generator().manual_seed(1)
    w = torch.randn(4, bmp.num_params, generator=g, dtype=F64)
    vals = {k: torch.randn(4, 2, generator=g, dtype=F64) for k in bmp.required_values}
    vcp = bmp.velocity_control_points(w, **vals)
    assert vcp.shape == (4, 8, 2)
    vel = bmp.trajectory(w, torch.linspace(0, 2, 501, dtype=F64), **vals).vel
    assert torch.all(vel.max(-2).values <= vcp.max(-2).values + 1e-12)
    assert torch.all(vel.min(-2).values >= vcp.min(-2).values - 1e-12)
    # independent: scipy's derivative control points at the ends are p/Δ (c1 - c0) / T
    c = bmp.control_points(w, **vals)
    delta = 1 / (9 - 3)
    torch.testing.assert_close(vcp[:, 0], 3 / delta * (c[:, 1] - c[:, 0]) / 2.0)
    pen = bmp.velocity_bound_penalty(w, 0.5, **vals)
    torch.testing.assert_close(pen, torch.relu(vcp.abs() - 0.5).square().sum((-1, -2)))
    assert torch.all(bmp.velocity_bound_penalty(w, vcp.abs().max() + 1, **vals) == 0)


def test_line_baseline_with_learned_and_given_goal():
    times = torch.linspace(0, 1, 11, dtype=F64)
    y0, g = torch.tensor([[0.0, 1.0]], dtype=F64), torch.tensor([[2.0, -1.0]], dtype=F64)
    learned = BMP(2, 6, 3, start="pos", end="none", baseline="line", goal="learned")
    w = torch.zeros(1, learned.num_params, dtype=F64)
    w[0, learned.num_weights - 1], w[0, -1] = 2.0, -1.0  # the goal weights
    traj = learned.trajectory(w, times, init_pos=y0)
    expected = y0 + (g - y0) * times.unsqueeze(-1)  # linear precision of B-splines
    torch.testing.assert_close(traj.pos[0], expected, atol=1e-12, rtol=0)
    given = BMP(2, 6, 3, start="pos", end="none", baseline="line", goal="given")
    traj2 = given.trajectory(torch.zeros(1, given.num_params, dtype=F64), times, init_pos=y0, goal=g)
    torch.testing.assert_close(traj2.pos[0], expected, atol=1e-12, rtol=0)


def test_batched_equals_looped_and_float32():
    bmp = BMP(3, 9, 3, duration=2.0, start="pos+vel", end="vel")
    g = torch.Generator().manual_seed(2)
    w = torch.randn(2, 3, bmp.num_params, generator=g)
    vals = {k: torch.randn(2, 3, 3, generator=g) for k in bmp.required_values}
    times = torch.linspace(0, 2, 50)
    batched = bmp.trajectory(w, times, **vals)
    assert batched.pos.dtype == torch.float32 and batched.pos.shape == (2, 3, 50, 3)
    for i in range(2):
        for j in range(3):
            one = bmp.trajectory(w[i, j], times, **{k: v[i, j] for k, v in vals.items()})
            torch.testing.assert_close(one.pos, batched.pos[i, j])
            torch.testing.assert_close(one.vel, batched.vel[i, j])


def test_gradcheck_float64():
    bmp = BMP(2, 6, 3, duration=1.0, start="pos+vel", end="vel")
    times = torch.linspace(0, 1, 7, dtype=F64)
    w = torch.randn(2, bmp.num_params, dtype=F64, requires_grad=True)
    y0, v0, ve = (torch.randn(2, 2, dtype=F64, requires_grad=True) for _ in range(3))

    def f(w, y0, v0, ve):
        t = bmp.trajectory(w, times, init_pos=y0, init_vel=v0, end_vel=ve)
        return t.pos, t.vel, t.acc

    assert torch.autograd.gradcheck(f, (w, y0, v0, ve))


def test_fit_recovers_weights():
    bmp = BMP(2, 9, 3, duration=2.0, start="pos+vel", end="vel")
    times = torch.linspace(0, 2, 200, dtype=F64)
    g = torch.Generator().manual_seed(3)
    w = torch.randn(3, bmp.num_params, generator=g, dtype=F64)
    vals = {k: torch.randn(3, 2, generator=g, dtype=F64) for k in bmp.required_values}
    traj = bmp.trajectory(w, times, **vals)
    fitted = bmp.fit(times, traj.pos, vel=traj.vel, ridge=0.0)
    torch.testing.assert_close(fitted, w, atol=1e-8, rtol=0)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(num_basis=3, degree=3), "num_basis"),
        (dict(num_basis=4, degree=0), "degree"),
        (dict(num_basis=4, degree=3, start="pos+vel", end="pos+vel"), "too few free weights"),
        (dict(num_basis=6, degree=3, start="position"), "start must be one of"),
        (dict(num_basis=6, degree=3, duration=-1.0), "duration"),
    ],
)
def test_bad_construction_raises(kwargs, match):
    kwargs = {"num_dof": 2, "duration": 1.0, **kwargs}
    with pytest.raises(ValueError, match=match):
        BMP(**kwargs)


def test_bad_inputs_raise():
    bmp = BMP(2, 6, 3, duration=1.0, start="pos", end="none")
    y0 = torch.zeros(1, 2)
    with pytest.raises(ValueError, match=r"params must have shape \[\*B, 10\]"):
        bmp.trajectory(torch.zeros(1, 9), torch.linspace(0, 1, 5), init_pos=y0)
    with pytest.raises(ValueError, match="times must lie in"):
        bmp.trajectory(torch.zeros(1, 10), torch.linspace(0, 1.5, 5), init_pos=y0)
    with pytest.raises(ValueError, match="needs init_pos"):
        bmp.trajectory(torch.zeros(1, 10), torch.linspace(0, 1, 5))
    with pytest.raises(ValueError, match="NaN"):
        bmp.trajectory(torch.full((1, 10), float("nan")), torch.linspace(0, 1, 5), init_pos=y0)
    with pytest.raises(ValueError, match="init_pos must have shape"):
        bmp.trajectory(torch.zeros(1, 10), torch.linspace(0, 1, 5), init_pos=torch.zeros(1, 3))
    with pytest.raises(ValueError, match="do not broadcast"):
        bmp.trajectory(torch.zeros(3, 10), torch.linspace(0, 1, 5), init_pos=torch.zeros(2, 2))
    clamped = BMP(2, 6, 3, duration=1.0, start="pos", clamp_times=True)
    out = clamped.trajectory(torch.zeros(1, 10), torch.tensor([-0.5, 1.5]), init_pos=y0)
    assert torch.isfinite(out.pos).all()


def test_basis_cache_hits_equal_times_and_misses_changed_ones(count_calls):
    """The B-spline bases are computed once for the same times, whether the same tensor or a new one
    with equal values (a loss's marginals at every policy step), and again after any change,
    including an in-place one of the cached tensor; cached results equal fresh ones."""
    from mp.bmp import BMP as _BMP

    mp = _BMP(2, 7, 3, duration=1.0)
    calls, original = count_calls(_BMP, "_spline_bases_uncached")
    t = torch.linspace(0.1, 0.9, 5, dtype=torch.float64)
    first = mp.basis(t)
    mp.basis(t)
    mp.basis(t.clone())  # equal values, another tensor
    assert len(calls) == 1
    t2 = t.clone()
    t2[2] += 1e-3
    moved = mp.basis(t2)
    assert len(calls) == 2
    t2[2] -= 1e-3  # in place: the cached values are a copy, so this is a miss, not a stale hit
    back = mp.basis(t2)
    assert len(calls) == 3
    fresh = original(mp, t2 + 0.0)
    coef = mp._coef[:, : mp.num_weights].to(torch.float64)
    for a, b in zip(back, fresh):
        assert torch.equal(a, b @ coef)
    assert not torch.equal(moved[0], first[0])


def test_hold_after_plans_the_spline_over_its_span_and_holds_the_end():
    """``hold_after=A``: on ``[0, A]`` the trajectory is scipy's B-spline of the control points at
    ``u = t / A`` (time derivatives divided by A, A² for the acceleration); after A it holds the
    end: the position at A, zero velocity and acceleration. The start conditions hold in time units
    (ẏ(0) = ẏ_0), and the end velocity 0 at A continues into the hold."""
    A, T = 0.8, 2.0
    bmp = BMP(3, 7, 3, duration=T, start="pos+vel", end="vel", weights_scale=1.0, hold_after=A)
    assert bmp.span == A and bmp.hold_after == A and bmp.duration == T
    gen = torch.Generator().manual_seed(0)
    params = torch.randn(2, bmp.num_params, dtype=F64, generator=gen)
    init_pos, init_vel = torch.randn(2, 3, dtype=F64, generator=gen), torch.randn(2, 3, dtype=F64, generator=gen)
    values = dict(init_pos=init_pos, init_vel=init_vel, end_vel=torch.zeros(2, 3, dtype=F64))
    t = torch.linspace(0.0, T, 251, dtype=F64)
    traj = bmp.trajectory(params, t, **values)
    c = bmp.control_points(params, **values).numpy()  # [2, 7, 3]
    knots = np.concatenate([np.zeros(3), np.linspace(0, 1, 7 - 3 + 1), np.ones(3)])
    active, held = t.numpy() <= A, t.numpy() > A
    for b in range(2):
        spline = BSpline(knots, c[b], 3)
        u = t.numpy()[active] / A
        np.testing.assert_allclose(traj.pos[b][active].numpy(), spline(u), atol=1e-10)
        np.testing.assert_allclose(traj.vel[b][active].numpy(), spline.derivative(1)(u) / A, atol=1e-9)
        np.testing.assert_allclose(traj.acc[b][active].numpy(), spline.derivative(2)(u) / A**2, atol=1e-7)
        np.testing.assert_allclose(traj.pos[b][held].numpy(), np.broadcast_to(spline(1.0), (held.sum(), 3)), atol=1e-10)
    assert (traj.vel[:, held] == 0).all() and (traj.acc[:, held] == 0).all()
    torch.testing.assert_close(traj.pos[:, 0], init_pos, atol=1e-12, rtol=0)
    torch.testing.assert_close(traj.vel[:, 0], init_vel, atol=1e-12, rtol=0)
    at_a = bmp.trajectory(params, torch.tensor([A], dtype=F64), **values)
    assert at_a.vel.abs().max() < 1e-12  # the end velocity 0 at A: the hold continues it
    # the velocity control points bound the active part's velocities (scaled by 1 / A)
    vcp = bmp.velocity_control_points(params, **values)
    assert (traj.vel.abs().amax(1) <= vcp.abs().amax(1) + 1e-9).all()
    # a weight Gaussian's trajectory covariance: the held positions' equals the position's at A
    dist = bmp.distribution(torch.zeros(bmp.num_params, dtype=F64), torch.eye(bmp.num_params, dtype=F64),
                            torch.tensor([A, 1.5, T], dtype=F64), **{k: v[0] for k, v in values.items()})
    cov = dist.covariance()
    np.testing.assert_allclose(cov[0:3, 0:3].numpy(), cov[3:6, 3:6].numpy(), atol=1e-12)
    np.testing.assert_allclose(cov[0:3, 0:3].numpy(), cov[6:9, 6:9].numpy(), atol=1e-12)


def test_a_held_bmp_replans_its_spline_and_refuses_the_held_part():
    bmp = BMP(2, 7, 3, duration=2.0, start="pos+vel", end="vel", hold_after=0.8)
    gen = torch.Generator().manual_seed(1)
    params = torch.randn(1, bmp.num_params, dtype=F64, generator=gen)
    values = dict(init_pos=torch.randn(1, 2, dtype=F64, generator=gen), init_vel=torch.zeros(1, 2, dtype=F64),
                  end_vel=torch.zeros(1, 2, dtype=F64))
    at = 0.3
    state = bmp.trajectory(params, torch.tensor([at], dtype=F64), **values)
    later = bmp.replanned(at)
    assert (later.t0, later.duration, later.hold_after) == (at, pytest.approx(1.7), pytest.approx(0.5))
    again = later.trajectory(params, torch.tensor([at, 1.0, 2.0], dtype=F64), init_pos=state.pos[:, 0],
                             init_vel=state.vel[:, 0], end_vel=values["end_vel"])
    torch.testing.assert_close(again.pos[:, 0], state.pos[:, 0], atol=1e-12, rtol=0)
    torch.testing.assert_close(again.vel[:, 0], state.vel[:, 0], atol=1e-12, rtol=0)
    assert (again.vel[:, 1:] == 0).all() and torch.equal(again.pos[:, 1], again.pos[:, 2])  # held from 0.8 s
    with pytest.raises(ValueError, match=r"holds its end from 0.8 s on .*re-planning at 1.0 s, in the held part"):
        bmp.replanned(1.0)


@pytest.mark.parametrize("hold_after", [0.0, -1.0, 2.5, True, "0.8"])
def test_bad_hold_after_is_named(hold_after):
    with pytest.raises(ValueError, match=r"hold_after must be None or a number of seconds in \(0, duration = 2.0\]"):
        BMP(1, 7, 3, duration=2.0, hold_after=hold_after)


def test_only_bmp_offers_the_convex_hull_bound():
    """mp.base.ConvexHullBounded (what algo.kinodynamic needs) holds for BMP, not for the RBF MPs; the
    bound it promises holds: sampled velocities lie within the velocity control points' range."""
    from mp.base import ConvexHullBounded
    from mp.prodmp import ProDMP
    from mp.promp import ProMP

    bmp = BMP(num_dof=2, num_basis=7, duration=2.0, start="pos", end="none")
    assert isinstance(bmp, ConvexHullBounded)
    assert not isinstance(ProDMP(num_dof=2, num_basis=5, duration=2.0), ConvexHullBounded)
    assert not isinstance(ProMP(num_dof=2, num_basis=5, duration=2.0), ConvexHullBounded)
    w = torch.randn(3, bmp.num_params, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    y0 = torch.zeros(3, 2, dtype=torch.float64)
    vel = bmp.velocity(w, torch.linspace(0, 2, 401, dtype=torch.float64), init_pos=y0)
    cps = bmp.velocity_control_points(w, init_pos=y0)
    assert (vel <= cps.amax(-2, keepdim=True) + 1e-12).all() and (vel >= cps.amin(-2, keepdim=True) - 1e-12).all()
