"""algo.kinodynamic=hard: the bounded bijection h of BMP weights (erl.algos.kinodynamic.VelocityBound).

References are independent of the map's own formulas: a dense evaluation of the executed
trajectory, autograd's Jacobian, and Monte Carlo for the density of the executed weights."""

import math

import pytest
import torch

from erl.algos.kinodynamic import VelocityBound, velocity_violations
from erl.run.metrics import read_metrics
from mp import BMP, ProDMP

torch.set_num_threads(1)
PANDA = [2.175] * 4 + [2.61] * 3


def _box_pushing_bmp():
    return BMP(7, 9, 3, duration=2.0, start="pos+vel", end="vel", weights_scale=0.5)


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
@pytest.mark.parametrize("scale", [0.3, 3.0, 30.0])
def test_every_executed_trajectory_is_within_the_bound(dtype, scale):
    """Checked at 5,000 points per second (250x the control rate), far beyond the bound in latent space."""
    g = torch.Generator().manual_seed(int(scale * 10))
    mp = _box_pushing_bmp()
    bound = VelocityBound(mp, PANDA)
    n = 500
    latent = scale * torch.randn(n, mp.num_params, generator=g, dtype=dtype)
    init_pos = torch.randn(n, 7, generator=g, dtype=dtype)
    init_vel = 0.5 * torch.rand(n, 7, generator=g, dtype=dtype) * torch.tensor(PANDA, dtype=dtype)  # inside
    executed = bound(latent, init_pos, init_vel)
    limits = torch.tensor(PANDA, dtype=torch.float64)
    assert not velocity_violations(mp, executed, init_pos, init_vel, limits, times_per_second=5000).any()
    if scale >= 3.0:  # the latent plans themselves violate: the map is what bounds them
        assert velocity_violations(mp, latent, init_pos, init_vel, limits).float().mean() > 0.5
    # the executed plan keeps the boundary conditions: start position and velocity, end velocity 0
    times = torch.tensor([0.0, 2.0], dtype=dtype)
    from erl.episode import start_state_values

    traj = mp.trajectory(executed, times, **start_state_values(mp, init_pos, init_vel))
    tol = 1e-9 if dtype == torch.float64 else 1e-4
    assert torch.allclose(traj.pos[:, 0], init_pos, atol=tol) and torch.allclose(traj.vel[:, 0], init_vel, atol=tol)
    assert traj.vel[:, -1].abs().max() < tol


def test_map_is_a_bijection_and_near_identity_inside():
    g = torch.Generator().manual_seed(1)
    mp = _box_pushing_bmp()
    bound = VelocityBound(mp, PANDA)
    latent = torch.randn(64, mp.num_params, generator=g, dtype=torch.float64)
    init_pos = torch.randn(64, 7, generator=g, dtype=torch.float64)
    init_vel = torch.zeros(64, 7, dtype=torch.float64)
    executed = bound(latent, init_pos, init_vel)
    assert torch.allclose(bound.inverse(executed, init_pos, init_vel), latent, atol=1e-10)
    # tanh(x) = x - x^3/3 + ...: small plans pass through changed only at third order
    change = [(bound(s * latent, init_pos, init_vel) - s * latent).abs().max() for s in (1e-2, 1e-3)]
    assert 500 < change[0] / change[1] < 2000 and change[1] < 1e-7


def test_log_det_jacobian_matches_autograd():
    g = torch.Generator().manual_seed(2)
    mp = _box_pushing_bmp()
    bound = VelocityBound(mp, PANDA)
    init_pos, init_vel = torch.randn(1, 7, generator=g, dtype=torch.float64), torch.zeros(1, 7, dtype=torch.float64)
    for scale in (0.1, 1.0, 4.0):
        w = scale * torch.randn(mp.num_params, generator=g, dtype=torch.float64)
        jac = torch.autograd.functional.jacobian(lambda x: bound(x[None], init_pos, init_vel)[0], w)
        expected = torch.linalg.slogdet(jac)[1]
        assert torch.allclose(bound.log_abs_det_jacobian(w[None], init_pos, init_vel)[0], expected, atol=1e-9)


def test_density_of_executed_weights_matches_monte_carlo():
    """P(h(w̃) ∈ B) for w̃ ~ N(μ, Σ), by sampling, against ∫_B N(h⁻¹(w); μ, Σ) / |det ∂h/∂w̃| dw on a grid."""
    mp = BMP(1, 5, 3, duration=1.0, start="pos+vel", end="vel")  # 2 weights: a 2-D density
    bound = VelocityBound(mp, [1.5])
    mean = torch.tensor([0.10, -0.05], dtype=torch.float64)
    tril = torch.tensor([[0.25, 0.0], [0.1, 0.2]], dtype=torch.float64)
    init_pos, init_vel = torch.zeros(1, 1, dtype=torch.float64), torch.zeros(1, 1, dtype=torch.float64)
    gauss = torch.distributions.MultivariateNormal(mean, scale_tril=tril)
    g = torch.Generator().manual_seed(3)
    n = 400_000
    latent = mean + (torch.randn(n, 2, generator=g, dtype=torch.float64) @ tril.T)
    executed = bound(latent, init_pos.expand(n, 1), init_vel.expand(n, 1))
    centre = bound(mean[None], init_pos, init_vel)[0]
    half = torch.tensor([0.12, 0.08], dtype=torch.float64)
    inside = ((executed - centre).abs() <= half).all(-1).double()
    p_mc, se = inside.mean().item(), inside.std().item() / math.sqrt(n)
    # the analytic density on a 300 x 300 midpoint grid over B
    k = 300
    axes = [centre[i] - half[i] + (torch.arange(k, dtype=torch.float64) + 0.5) * (2 * half[i] / k) for i in range(2)]
    grid = torch.cartesian_prod(*axes)
    z = bound.inverse(grid, init_pos.expand(len(grid), 1), init_vel.expand(len(grid), 1))
    log_p = gauss.log_prob(z) - bound.log_abs_det_jacobian(z, init_pos.expand(len(grid), 1),
                                                           init_vel.expand(len(grid), 1))
    p_grid = (log_p.exp().sum() * (2 * half[0] / k) * (2 * half[1] / k)).item()
    assert 0.1 < p_mc < 0.9, p_mc  # a box that matters
    assert abs(p_grid - p_mc) < 4 * se + 1e-4, (p_grid, p_mc, se)


def test_hard_mode_is_refused_where_it_cannot_hold():
    with pytest.raises(ValueError, match="BMP's velocity control points; ProDMP"):
        VelocityBound(ProDMP(2, 5, duration=1.0), [1.0])
    with pytest.raises(ValueError, match="free velocity control points are as many as its"):
        VelocityBound(BMP(2, 6, 3, duration=1.0, start="pos+vel", end="pos+vel"), [1.0])  # end position fixed
    with pytest.raises(ValueError, match="margin must be in"):
        VelocityBound(_box_pushing_bmp(), PANDA, margin=1.0)


ARGS = ["task=via_point", "mp=bmp", "progress=false", "eval_every=0", "num_threads=1", "algo.num_envs=8",
        "algo.episodes_per_env=2", "algo.policy_epochs=2", "algo.critic_epochs=2", "algo.critic.hidden=[16]",
        "algo.max_vel=[1.0]", "iterations=3"]


@pytest.mark.parametrize("algo", ["tce", "bbrl"])
def test_training_in_hard_mode_never_executes_a_violation(tmp_path, algo):
    """Both trainers, a few via-point iterations with a bound the unbounded plans exceed (trained in
    this process, without a Python start-up per run)."""
    from short_runs import train_via_point

    rates = {}
    for mode in ("none", "hard"):
        rows = train_via_point(tmp_path / mode, *ARGS, f"algo={algo}", f"algo.kinodynamic={mode}")
        rates[mode] = [r["train/vel_violation_rate"] for r in rows]
    assert rates["hard"] == [0.0] * 3
    assert min(rates["none"]) > 0.5


def test_tce_hard_mode_evaluates_segments_at_the_latent_plan():
    """TCE's segment likelihoods in hard mode are the Gaussian marginals of the latent plan y(w̃) (the
    sample of the behaviour policy), not of the executed y(h(w̃)). Reference: the trajectory's affine
    map built from unit weight vectors (y(w) = H w + y(0)), sliced at each segment's two points."""
    from tensordict import TensorDict
    from torch.distributions import MultivariateNormal

    from erl.algos.tce import TCELoss
    from erl.algos.trust_region import TrustRegion
    from erl.episode import start_state_values
    from erl.nets.policy import make_policy
    from erl.nets.value import make_value_net

    torch.manual_seed(0)
    n, dof, steps, dt, noise = 6, 2, 30, 0.02, 1e-3
    mp = BMP(num_dof=dof, num_basis=7, degree=3, duration=steps * dt, start="pos+vel", end="vel")
    limit = [0.5, 0.5]
    bound = VelocityBound(mp, limit)
    policy = make_policy(3, mp.num_params, hidden=(16,), init_std=1.0, output_gain=1.0)
    critic = make_value_net(5 + 1, in_key="observation", hidden=(8,))
    context = torch.randn(n, 3)
    with torch.no_grad():
        td = policy(TensorDict({"context": context}, batch_size=[n]))
    mean, tril = td["weight_mean"], td["weight_scale_tril"]
    latent = mean + (tril @ torch.randn(n, mp.num_params, 1)).squeeze(-1)
    init_pos, init_vel = 0.3 * torch.randn(n, dof), torch.zeros(n, dof)
    times = dt * torch.arange(1, steps + 1, dtype=torch.float32)
    bv = start_state_values(mp, init_pos, init_vel)
    executed = mp.trajectory(bound(latent, init_pos, init_vel), times, **bv).pos
    done = torch.zeros(n, steps, dtype=torch.bool)
    done[:, -1] = True
    batch = TensorDict({"context": context, "weight_mean": mean, "weight_scale_tril": tril, "weights": latent,
                        "init_pos": init_pos, "init_vel": init_vel, "pos_des": executed,
                        "reward": torch.randn(n, steps), "done": done, "observation": torch.randn(n, steps + 1, 5)},
                       batch_size=[n])
    loss_fn = TCELoss(policy, critic, TrustRegion("kl"), mp, times, num_points=5, interval=4, noise_std=noise,
                      kinodynamic="hard", max_vel=limit)
    batch = loss_fn.prepare(batch, torch.Generator().manual_seed(3))
    seg = batch["segment_times"][0]

    # y(w) = H w + y(0) per episode, H from unit weight vectors (float64)
    t64, P = times.double(), mp.num_params
    bv64 = start_state_values(mp, init_pos.double(), init_vel.double())
    base = mp.trajectory(torch.zeros(n, P, dtype=torch.float64), t64, **bv64).pos.reshape(n, -1)  # [n, T·D]
    H = torch.stack([mp.trajectory(torch.eye(P, dtype=torch.float64)[j].expand(n, P), t64, **bv64).pos.reshape(n, -1)
                     - base for j in range(P)], -1)  # [n, T·D, P]
    cov = H @ (tril.double() @ tril.double().mT) @ H.mT + noise**2 * torch.eye(steps * dof, dtype=torch.float64)
    mu = (H @ mean.double().unsqueeze(-1)).squeeze(-1) + base
    latent_y = (H @ latent.double().unsqueeze(-1)).squeeze(-1) + base

    def ref(y):
        out = torch.zeros(n, len(seg) - 1, dtype=torch.float64)
        for i in range(n):
            for k in range(len(seg) - 1):
                a, b = int(seg[k]) - 1, int(seg[k + 1]) - 1
                rows = torch.tensor([a * dof + d for d in range(dof)] + [b * dof + d for d in range(dof)])
                out[i, k] = MultivariateNormal(mu[i, rows], cov[i][rows][:, rows]).log_prob(y[i, rows])
        return out

    expected = ref(latent_y)
    assert torch.allclose(batch["old_log_prob"].double(), expected, atol=1e-6, rtol=1e-6)
    # the executed plan is far from the latent one here: its likelihood would be another number
    assert (ref(executed.double().reshape(n, -1)) - expected).abs().max() > 1.0
    assert "plan_pos" in loss_fn.in_keys and "pos_des" not in loss_fn.in_keys
