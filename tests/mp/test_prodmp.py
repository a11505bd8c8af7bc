"""ProDMP: closed form against a numerically integrated DMP, boundary values, scaling, batching."""

import math

import numpy as np
import pytest
import torch
from scipy.integrate import solve_ivp

from mp.prodmp import ProDMP

F64 = torch.float64


def _phase_rbf(x, num_basis, alpha_phase, width_factor, outside):
    """Independent NumPy re-derivation of the documented normalised RBF in the phase x.

    Centers equally spaced in scaled time (one extra appended), mapped to x = exp(-α_x s);
    h_i = width_factor / (x_{i+1} - x_i)².
    """
    if num_basis == 1:
        return np.ones(1)
    ds = 1.0 / (num_basis - 2 * outside - 1)
    cs = -outside * ds + ds * np.arange(num_basis + 1)
    cx = np.exp(-alpha_phase * cs)
    h = width_factor / np.diff(cx) ** 2
    b = np.exp(-0.5 * h * (x - cx[:-1]) ** 2)
    return b / b.sum()


def _integrate_dmp(times, weights, goal, y0, v0, *, alpha, alpha_phase, tau, t0, width_factor=3.0, outside=0):
    """solve_ivp of τ²ÿ = α(β(g - y) - τẏ) + x Σφ_i w_i / Σφ_i, τẋ = -α_x x, x(t0) = 1 (β = α/4).

    Args are NumPy: weights [D, N], goal/y0/v0 [D], times [T]. Returns pos, vel, acc [T, D].
    """
    num_dof, num_basis = weights.shape
    beta = alpha / 4.0

    def acc(y, v, x):
        f = x * weights @ _phase_rbf(x, num_basis, alpha_phase, width_factor, outside)
        return (alpha * (beta * (goal - y) - tau * v) + f) / tau**2

    def rhs(_, z):
        y, v, x = z[:num_dof], z[num_dof:-1], z[-1]
        return np.concatenate([v, acc(y, v, x), [-alpha_phase * x / tau]])

    z0 = np.concatenate([y0, v0, [1.0]])
    sol = solve_ivp(rhs, (t0, times[-1]), z0, method="DOP853", t_eval=times, rtol=1e-10, atol=1e-12)
    pos, vel, x = sol.y[:num_dof].T, sol.y[num_dof:-1].T, sol.y[-1]
    return pos, vel, np.stack([acc(p, v, xx) for p, v, xx in zip(pos, vel, x)])


@pytest.mark.parametrize(
    "alpha,alpha_phase,num_basis,outside,relative_goal,weights_scale,goal_scale",
    [
        (10.0, 3.0, 5, 0, False, 1.0, 1.0),
        (25.0, 3.0, 8, 0, False, 0.3, 2.0),
        (10.0, 2.0, 6, 1, True, [0.5, 1.0, 2.0, 1.0, 0.7, 1.5], 0.3),
        (25.0, 4.0, 1, 0, True, 2.0, 1.0),
    ],
)
def test_matches_integrated_dmp(alpha, alpha_phase, num_basis, outside, relative_goal, weights_scale, goal_scale):
    num_dof, tau, t0 = 2, 1.5, 0.3
    mp = ProDMP(num_dof, num_basis, tau, alpha=alpha, alpha_phase=alpha_phase, num_basis_outside=outside,
                relative_goal=relative_goal, weights_scale=weights_scale, goal_scale=goal_scale, t0=t0)
    rng = np.random.default_rng(num_basis)
    times = t0 + tau * np.linspace(0.0, 1.0, 77)
    ws = np.broadcast_to(np.asarray(weights_scale, dtype=float), (num_basis,))
    for _ in range(3):
        theta = rng.normal(size=(num_dof, num_basis + 1)) * np.r_[np.full(num_basis, 200.0), 1.0]
        y0, v0 = rng.normal(size=num_dof), rng.normal(size=num_dof)
        goal = goal_scale * theta[:, -1] + (y0 if relative_goal else 0.0)
        ref = _integrate_dmp(times, theta[:, :-1] * ws, goal, y0, v0,
                             alpha=alpha, alpha_phase=alpha_phase, tau=tau, t0=t0, outside=outside)
        traj = mp.trajectory(torch.tensor(theta.reshape(-1)), torch.tensor(times),
                             init_pos=torch.tensor(y0), init_vel=torch.tensor(v0))
        vel = mp.velocity(torch.tensor(theta.reshape(-1)), torch.tensor(times), init_pos=torch.tensor(y0),
                          init_vel=torch.tensor(v0))  # the velocity alone
        for ours, theirs in zip((traj.pos, traj.vel, traj.acc, vel), ref + (ref[1],)):
            scale = np.abs(theirs).max()
            np.testing.assert_allclose(ours.numpy(), theirs, rtol=0, atol=1e-5 * scale)  # observed ~5e-7


def test_start_state_is_exact():
    mp = ProDMP(3, 6, duration=2.0, alpha=10.0, t0=1.0, auto_scale_basis=True)
    gen = torch.Generator().manual_seed(0)
    params = 50 * torch.randn(4, mp.num_params, generator=gen, dtype=F64)
    q0, dq0 = torch.randn(4, 3, generator=gen, dtype=F64), torch.randn(4, 3, generator=gen, dtype=F64)
    times = torch.linspace(1.0, 3.0, 41, dtype=F64)
    traj = mp.trajectory(params, times, init_pos=q0, init_vel=dq0)
    torch.testing.assert_close(traj.pos[:, 0], q0, rtol=0, atol=1e-8)
    torch.testing.assert_close(traj.vel[:, 0], dq0, rtol=0, atol=1e-8)


def test_velocity_and_acceleration_match_finite_differences():
    mp = ProDMP(2, 5, duration=1.0, alpha=25.0, relative_goal=True, num_grid_steps=20_000)
    gen = torch.Generator().manual_seed(1)
    params = 100 * torch.randn(3, mp.num_params, generator=gen, dtype=F64)
    q0, dq0 = torch.randn(3, 2, generator=gen, dtype=F64), torch.randn(3, 2, generator=gen, dtype=F64)
    times = torch.linspace(0, 1, 10_001, dtype=F64)
    traj = mp.trajectory(params, times, init_pos=q0, init_vel=dq0)
    dt = times[1] - times[0]
    fd_vel = (traj.pos[:, 2:] - traj.pos[:, :-2]) / (2 * dt)
    fd_acc = (traj.vel[:, 2:] - traj.vel[:, :-2]) / (2 * dt)
    torch.testing.assert_close(traj.vel[:, 1:-1], fd_vel, rtol=0, atol=1e-4 * traj.vel.abs().max().item())
    torch.testing.assert_close(traj.acc[:, 1:-1], fd_acc, rtol=0, atol=1e-3 * traj.acc.abs().max().item())


def test_relative_goal():
    kw = dict(num_dof=2, num_basis=4, duration=1.2, alpha=10.0, alpha_phase=3.0, goal_scale=0.5)
    rel, absolute = ProDMP(relative_goal=True, **kw), ProDMP(relative_goal=False, **kw)
    times = torch.linspace(0, 1.2, 30, dtype=F64)
    gen = torch.Generator().manual_seed(2)
    q0, dq0 = torch.randn(5, 2, generator=gen, dtype=F64), torch.randn(5, 2, generator=gen, dtype=F64)
    # zero weights and zero relative goal: y = y0 + τ ẏ0 s e^{-αs/2}
    zero = rel.trajectory(torch.zeros(5, rel.num_params, dtype=F64), times, init_pos=q0, init_vel=dq0)
    s = (times / 1.2)[:, None]
    torch.testing.assert_close(zero.pos, q0[:, None] + 1.2 * dq0[:, None] * s * torch.exp(-5.0 * s))
    # relative goal θ_g equals absolute goal y0 + goal_scale θ_g
    params = torch.randn(5, 2, 5, generator=gen, dtype=F64)
    params_abs = params.clone()
    params_abs[..., -1] += q0 / 0.5
    a = rel.trajectory(params.reshape(5, -1), times, init_pos=q0, init_vel=dq0)
    b = absolute.trajectory(params_abs.reshape(5, -1), times, init_pos=q0, init_vel=dq0)
    for x, y in zip((a.pos, a.vel, a.acc), (b.pos, b.vel, b.acc)):
        torch.testing.assert_close(x, y)


def test_auto_scale_gives_unit_columns():
    kw = dict(num_dof=1, num_basis=6, duration=2.0, alpha=10.0, num_grid_steps=2000, t0=0.5)
    auto = ProDMP(auto_scale_basis=True, weights_scale=1.0, **kw)
    times = 0.5 + 2.0 * torch.linspace(0, 1, 2001, dtype=F64)  # the internal grid's points
    psi = auto.basis(times)[0]
    torch.testing.assert_close(psi.abs().amax(-2), torch.ones(7, dtype=F64), rtol=0, atol=1e-9)
    # auto-scaled trajectory = plain trajectory with params scaled by the column factors
    plain = ProDMP(**kw)
    scale = auto.basis_scale
    params = torch.randn(3, 7, dtype=F64)
    q0, dq0 = torch.randn(3, 1, dtype=F64), torch.randn(3, 1, dtype=F64)
    a = auto.trajectory(params, times[::50], init_pos=q0, init_vel=dq0)
    b = plain.trajectory(params * scale, times[::50], init_pos=q0, init_vel=dq0)
    torch.testing.assert_close(a.pos, b.pos)
    torch.testing.assert_close(a.vel, b.vel)
    # and weights_scale multiplies on top
    scaled = ProDMP(auto_scale_basis=True, weights_scale=0.3, goal_scale=2.0, **kw)
    torch.testing.assert_close(scaled.basis_scale, scale * torch.tensor([0.3] * 6 + [2.0], dtype=F64))


def test_batch_shapes_match_loop():
    mp = ProDMP(2, 4, duration=1.0, alpha=10.0, relative_goal=True)
    gen = torch.Generator().manual_seed(3)
    times = torch.linspace(0, 1, 25, dtype=F64)
    for batch in ((6,), (2, 3)):
        params = torch.randn(*batch, mp.num_params, generator=gen, dtype=F64)
        q0 = torch.randn(*batch, 2, generator=gen, dtype=F64)
        dq0 = torch.randn(*batch, 2, generator=gen, dtype=F64)
        traj = mp.trajectory(params, times, init_pos=q0, init_vel=dq0)
        assert traj.pos.shape == traj.vel.shape == traj.acc.shape == (*batch, 25, 2)
        flat = [mp.trajectory(p, times, init_pos=a, init_vel=b)
                for p, a, b in zip(params.reshape(-1, mp.num_params), q0.reshape(-1, 2), dq0.reshape(-1, 2))]
        torch.testing.assert_close(traj.pos, torch.stack([t.pos for t in flat]).reshape(*batch, 25, 2))
        torch.testing.assert_close(traj.acc, torch.stack([t.acc for t in flat]).reshape(*batch, 25, 2))
    # per-batch times [B, T]
    tt = torch.rand(6, 25, generator=gen, dtype=F64).sort(-1).values
    params, q0 = torch.randn(6, mp.num_params, dtype=F64), torch.randn(6, 2, dtype=F64)
    traj = mp.trajectory(params, tt, init_pos=q0, init_vel=q0)
    one = mp.trajectory(params[4], tt[4], init_pos=q0[4], init_vel=q0[4])
    torch.testing.assert_close(traj.pos[4], one.pos)


def test_float32_follows_inputs():
    mp = ProDMP(2, 5, duration=1.0, alpha=10.0, auto_scale_basis=True)
    times = torch.linspace(0, 1, 20)
    params, q0, dq0 = torch.randn(3, mp.num_params), torch.randn(3, 2), torch.randn(3, 2)
    traj = mp.trajectory(params, times, init_pos=q0, init_vel=dq0)
    assert traj.pos.dtype == traj.vel.dtype == traj.acc.dtype == torch.float32
    ref = mp.trajectory(params.double(), times.double(), init_pos=q0.double(), init_vel=dq0.double())
    torch.testing.assert_close(traj.pos.double(), ref.pos, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(traj.vel.double(), ref.vel, rtol=1e-4, atol=1e-4)


def test_gradcheck():
    mp = ProDMP(2, 3, duration=1.0, alpha=10.0, relative_goal=True, num_grid_steps=200)
    times = torch.linspace(0, 1, 6, dtype=F64)
    params = torch.randn(2, mp.num_params, dtype=F64, requires_grad=True)
    q0 = torch.randn(2, 2, dtype=F64, requires_grad=True)
    dq0 = torch.randn(2, 2, dtype=F64, requires_grad=True)

    def f(p, y0, v0):
        traj = mp.trajectory(p, times, init_pos=y0, init_vel=v0)
        return traj.pos, traj.vel, traj.acc

    assert torch.autograd.gradcheck(f, (params, q0, dq0))


@pytest.mark.parametrize("auto_scale_basis", [False, True])
def test_fit_recovers_weights(auto_scale_basis):
    mp = ProDMP(2, 5, duration=2.0, alpha=10.0, relative_goal=True, auto_scale_basis=auto_scale_basis)
    gen = torch.Generator().manual_seed(4)
    params = torch.randn(3, mp.num_params, generator=gen, dtype=F64)
    if not auto_scale_basis:
        params = params * torch.tensor([50.0] * 5 + [1.0], dtype=F64).repeat(2)
    q0, dq0 = torch.randn(3, 2, generator=gen, dtype=F64), torch.randn(3, 2, generator=gen, dtype=F64)
    times = torch.linspace(0, 2.0, 200, dtype=F64)
    traj = mp.trajectory(params, times, init_pos=q0, init_vel=dq0)
    fitted = mp.fit(times, traj.pos, vel=traj.vel, ridge=0.0)
    torch.testing.assert_close(fitted, params, rtol=1e-6, atol=1e-6 * params.abs().max().item())


def test_bad_inputs_raise_value_error():
    base = {"num_dof": 2, "num_basis": 4, "duration": 1.0}
    for kwargs in ({"num_basis": 0}, {"alpha": 0.0}, {"alpha": -1.0}, {"alpha_phase": 0.0}, {"width_factor": 0.0},
                   {"weights_scale": [1.0, 2.0]}, {"weights_scale": math.nan}, {"goal_scale": math.inf},
                   {"num_grid_steps": 5}, {"num_basis_outside": 2}, {"duration": -1.0}):
        with pytest.raises(ValueError):
            ProDMP(**{**base, **kwargs})
    mp = ProDMP(**base)
    p, z = torch.zeros(mp.num_params), torch.zeros(2)
    with pytest.raises(ValueError, match="init_vel"):
        mp.trajectory(p, torch.tensor([0.0, 1.0]), init_pos=z)
    with pytest.raises(ValueError, match="times must lie"):
        mp.trajectory(p, torch.tensor([0.0, 1.1]), init_pos=z, init_vel=z)
    with pytest.raises(ValueError, match="params"):
        mp.trajectory(torch.zeros(8), torch.tensor([0.0, 1.0]), init_pos=z, init_vel=z)
    with pytest.raises(ValueError, match="goal"):
        mp.trajectory(p, torch.tensor([0.0, 1.0]), init_pos=z, init_vel=z, goal=z)
    with pytest.raises(ValueError, match="broadcast"):
        mp.trajectory(torch.zeros(3, mp.num_params), torch.tensor([0.0, 1.0]),
                      init_pos=torch.zeros(4, 2), init_vel=torch.zeros(4, 2))


def test_basis_cache_hits_equal_times_and_a_replanned_copy_keeps_its_own(count_calls):
    """The basis is computed once for the same times (the same tensor, or equal values in a new one)
    and again after an in-place change; a replanned ProDMP (a copy of this one) never returns this
    one's cached basis, whose initial conditions sit elsewhere."""
    mp = ProDMP(2, 6, 1.0, alpha=10.0, auto_scale_basis=True)
    calls, original = count_calls(ProDMP, "_basis_uncached")
    t = torch.linspace(0.55, 0.95, 5, dtype=torch.float64)
    first = mp.basis(t)
    mp.basis(t)
    again = mp.basis(t.clone())
    assert len(calls) == 1 and all(a is b for a, b in zip(first, again))
    t2 = t.clone()
    mp.basis(t2)
    t2[1] += 1e-3  # in place: a miss
    moved = mp.basis(t2)
    assert len(calls) == 2 and not torch.equal(moved[0], first[0])
    for a, b in zip(moved, original(mp, t2.clone())):
        assert torch.equal(a, b)
    mp.basis(t)  # this one's cache now holds t
    assert len(calls) == 3
    replanned = mp.replanned(0.5)
    mine = replanned.basis(t)
    assert len(calls) == 4
    for a, b, parent in zip(mine, original(replanned, t.clone()), first):
        assert torch.equal(a, b) and not torch.allclose(a, parent)
