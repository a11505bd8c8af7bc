"""Replanning (``MovementPrimitive.replanned``): position and velocity continuity at the replanning
time to 1e-9 in float64, the replanned ProDMP against a DMP integrated from that time by scipy, and
the replanned MP's trajectory Gaussian against one built by brute force from its trajectories."""

import numpy as np
import pytest
import torch
from scipy.integrate import solve_ivp
from scipy.stats import multivariate_normal

from mp import BMP, ProDMP, ProMP
from test_prodmp import _phase_rbf

F64 = torch.float64


def _mps():
    return {
        "bmp_end_vel": BMP(3, 9, degree=3, duration=2.0, start="pos+vel", end="vel", weights_scale=0.5),
        "bmp_free_end": BMP(3, 7, degree=4, duration=2.0, start="pos+vel", end="none", t0=0.5),
        "bmp_line_goal": BMP(3, 8, degree=3, duration=2.0, start="pos+vel", end="vel", baseline="line"),
        "prodmp": ProDMP(3, 5, 2.0, alpha=10.0, weights_scale=0.3),
        "prodmp_relative_scaled": ProDMP(3, 6, 2.0, alpha=25.0, relative_goal=True, auto_scale_basis=True, t0=0.5),
    }


def _state(rng, n, d):
    return torch.tensor(rng.normal(size=(n, d)), dtype=F64), torch.tensor(rng.normal(size=(n, d)), dtype=F64)


@pytest.mark.parametrize("name", list(_mps()))
def test_replanned_meets_the_measured_state_and_continues_the_desired_one(name):
    mp = _mps()[name]
    rng = np.random.default_rng(0)
    n, D = 5, mp.num_dof
    y0, v0 = _state(rng, n, D)
    kw = {"end_vel": torch.zeros(n, D, dtype=F64)} if "end_vel" in mp.required_values else {}
    w = torch.tensor(rng.normal(size=(n, mp.num_params)), dtype=F64)
    for frac in (0.1, 0.37, 0.5, 0.8):
        at = mp.t0 + frac * mp.duration
        re = mp.replanned(at)
        assert re.condition_time == pytest.approx(at) and re.end_time == pytest.approx(mp.end_time)
        assert re.num_params == mp.num_params
        here = torch.tensor([at], dtype=F64)
        # from a measured state (anything): the new plan starts exactly there
        ym, vm = _state(rng, n, D)
        new = re.trajectory(torch.tensor(rng.normal(size=(n, mp.num_params)), dtype=F64), here,
                            init_pos=ym, init_vel=vm, **kw)
        assert (new.pos[:, 0] - ym).abs().max() < 1e-9
        assert (new.vel[:, 0] - vm).abs().max() < 1e-9
        # from the previous desired state: the desired trajectory is C1 across the replanning point
        old = mp.trajectory(w, here, init_pos=y0, init_vel=v0, **kw)
        cont = re.trajectory(torch.tensor(rng.normal(size=(n, mp.num_params)), dtype=F64), here,
                             init_pos=old.pos[:, 0], init_vel=old.vel[:, 0], **kw)
        assert (cont.pos - old.pos).abs().max() < 1e-9
        assert (cont.vel - old.vel).abs().max() < 1e-9
        # a replanned MP replans again, and its end condition still holds
        again = re.replanned(at + 0.5 * (mp.end_time - at))
        assert again.condition_time > re.condition_time
        if kw:
            end = re.trajectory(w, torch.tensor([mp.end_time], dtype=F64), init_pos=ym, init_vel=vm, **kw)
            assert end.vel.abs().max() < 1e-9


def _integrate_from(tc, times, weights, goal, yc, vc, *, alpha, alpha_phase, tau, t0):
    """solve_ivp of τ²ÿ = α(β(g - y) - τẏ) + x Σφ_i w_i / Σφ_i from (y_c, ẏ_c) at t_c, with the phase
    of global time, x(t_c) = exp(-α_x (t_c - t0) / τ). NumPy: weights [D, N], goal/yc/vc [D]."""
    num_dof, num_basis = weights.shape

    def acc(y, v, x):
        f = x * weights @ _phase_rbf(x, num_basis, alpha_phase, 3.0, 0)
        return (alpha * (alpha / 4 * (goal - y) - tau * v) + f) / tau**2

    def rhs(_, z):
        y, v, x = z[:num_dof], z[num_dof:-1], z[-1]
        return np.concatenate([v, acc(y, v, x), [-alpha_phase * x / tau]])

    z0 = np.concatenate([yc, vc, [np.exp(-alpha_phase * (tc - t0) / tau)]])
    sol = solve_ivp(rhs, (tc, times[-1]), z0, method="DOP853", t_eval=times, rtol=1e-11, atol=1e-12)
    return sol.y[:num_dof].T, sol.y[num_dof:-1].T


@pytest.mark.parametrize("relative_goal", [False, True])
def test_replanned_prodmp_is_the_dmp_integrated_from_the_replanning_time(relative_goal):
    alpha, alpha_phase, tau, t0, N, D = 10.0, 3.0, 1.5, 0.2, 5, 2
    mp = ProDMP(D, N, tau, alpha=alpha, alpha_phase=alpha_phase, relative_goal=relative_goal,
                weights_scale=0.7, goal_scale=1.3, t0=t0)
    rng = np.random.default_rng(1)
    for tc in (t0 + 0.3, t0 + 0.9):
        re = mp.replanned(tc)
        times = np.linspace(tc, t0 + tau, 61)
        theta = rng.normal(size=(D, N + 1)) * np.r_[np.full(N, 150.0), 1.0]
        yc, vc = rng.normal(size=D), rng.normal(size=D)
        goal = 1.3 * theta[:, -1] + (yc if relative_goal else 0.0)  # a relative goal: relative to y(t_c)
        ref_pos, ref_vel = _integrate_from(tc, times, 0.7 * theta[:, :-1], goal, yc, vc,
                                           alpha=alpha, alpha_phase=alpha_phase, tau=tau, t0=t0)
        traj = re.trajectory(torch.tensor(theta.reshape(-1)), torch.tensor(times),
                             init_pos=torch.tensor(yc), init_vel=torch.tensor(vc))
        for ours, theirs in ((traj.pos, ref_pos), (traj.vel, ref_vel)):
            np.testing.assert_allclose(ours.numpy(), theirs, rtol=0, atol=1e-5 * np.abs(theirs).max())


def test_replanned_prodmp_on_its_own_state_continues_its_plan():
    """An ODE's solution is fixed by its state: conditioning the same weights on the plan's own
    state at t_c gives the same trajectory after t_c (ξ_1(s) = ξ_1(s_c) η_1(s) + ξ_1'(s_c) η_2(s))."""
    mp = ProDMP(2, 6, 2.0, alpha=25.0, weights_scale=0.3)
    rng = np.random.default_rng(2)
    w = torch.tensor(rng.normal(size=(4, mp.num_params)), dtype=F64)
    y0, v0 = _state(rng, 4, 2)
    tc = 0.64
    times = torch.linspace(tc, 2.0, 50, dtype=F64)
    plan = mp.trajectory(w, times, init_pos=y0, init_vel=v0)
    re = mp.replanned(tc).trajectory(w, times, init_pos=plan.pos[:, 0], init_vel=plan.vel[:, 0])
    for a, b in zip((re.pos, re.vel, re.acc), (plan.pos, plan.vel, plan.acc)):
        assert (a - b).abs().max() < 1e-9 * max(1.0, b.abs().max().item())


@pytest.mark.parametrize("name", ["bmp_end_vel", "prodmp_relative_scaled"])
def test_replanned_distribution_matches_brute_force(name):
    """Segment log-likelihood of the replanned MP against scipy on the Gaussian built from its
    trajectories alone: mean = traj(μ), covariance = A Σ Aᵀ + σ²I with A's columns traj(e_k) - traj(0)."""
    mp = _mps()[name]
    re = mp.replanned(mp.t0 + 0.6 * mp.duration)
    P, D = re.num_params, re.num_dof
    rng = np.random.default_rng(3)
    times = torch.linspace(re.condition_time, re.end_time, 12, dtype=F64)
    y, v = _state(rng, 1, D)
    kw = dict(init_pos=y[0], init_vel=v[0])
    if "end_vel" in re.required_values:
        kw["end_vel"] = torch.zeros(D, dtype=F64)
    flat = lambda p: re.trajectory(p, times, **kw).pos.T.reshape(-1)  # DoF-major, time fastest
    zero = flat(torch.zeros(P, dtype=F64))
    A = torch.stack([flat(torch.eye(P, dtype=F64)[k]) - zero for k in range(P)], dim=1)
    mean = torch.tensor(rng.normal(size=P), dtype=F64)
    L = torch.tril(torch.tensor(rng.normal(size=(P, P)), dtype=F64), -1) * 0.1 + torch.diag(
        torch.tensor(rng.uniform(0.5, 1.0, size=P), dtype=F64))
    sigma = 1e-2
    cov = A @ L @ L.T @ A.T + sigma**2 * torch.eye(A.shape[0], dtype=F64)
    dist = re.distribution(mean, L, times, noise_std=sigma, **kw)
    sample = torch.tensor(rng.multivariate_normal(flat(mean).numpy(), cov.numpy()), dtype=F64)
    traj = sample.reshape(D, -1).T  # [T, D]
    ref = multivariate_normal(flat(mean).numpy(), cov.numpy()).logpdf(sample.numpy())
    assert dist.log_prob(traj).item() == pytest.approx(ref, rel=1e-9, abs=1e-7)


def test_replanning_errors_name_the_bad_value():
    with pytest.raises(ValueError, match="ProMP cannot meet boundary conditions"):
        ProMP(2, 5, duration=1.0).replanned(0.5)
    with pytest.raises(ValueError, match="start='pos\\+vel'.*got start='pos'"):
        BMP(2, 6, duration=1.0, start="pos").replanned(0.5)
    bmp = BMP(2, 6, duration=1.0, end="vel")
    for bad in (1.0, -0.1, 1.5, float("nan")):
        with pytest.raises(ValueError, match="replanning time"):
            bmp.replanned(bad)
    re = ProDMP(2, 4, 1.0).replanned(0.4)
    with pytest.raises(ValueError, match=r"\[condition_time, t0 \+ duration\] = \[0.4"):
        re.trajectory(torch.zeros(1, re.num_params), torch.tensor([0.2, 0.5]),
                      init_pos=torch.zeros(1, 2), init_vel=torch.zeros(1, 2))
    with pytest.raises(ValueError, match="replanning time"):
        re.replanned(0.3)  # before its own condition time
