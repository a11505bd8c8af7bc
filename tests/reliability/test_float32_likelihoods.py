"""Float32 likelihoods never come back wrong silently: whole-trajectory and segment
log-likelihoods of float32 inputs agree with the float64 ones on random, often ill-conditioned
parameter sets (ProDMP near its goal, noise down to 1e-5), with no raw LinAlgError."""

import pytest
import torch

from mp import BMP, ProDMP

F64 = torch.float64


def _sets(kind, n, seed):
    g = torch.Generator().manual_seed(seed)
    for _ in range(n):
        D = int(torch.randint(1, 4, (1,), generator=g))
        W = int(torch.randint(4, 9, (1,), generator=g))
        mp = BMP(D, W + 3, 3, duration=2.0, start="pos+vel", end="vel") if kind == "bmp" else ProDMP(D, W, duration=2.0)
        P = mp.num_params
        scale = 10 ** float(torch.empty(1).uniform_(-2, 1, generator=g))
        mean = torch.randn(2, P, generator=g, dtype=F64) * scale
        L = torch.randn(2, P, P, generator=g, dtype=F64).tril()
        L.diagonal(dim1=-2, dim2=-1).copy_(10 ** torch.empty(2, P, dtype=F64).uniform_(-3, 0, generator=g))
        noise = 10 ** float(torch.empty(1).uniform_(-5, -1, generator=g))
        vals = {k: torch.randn(2, D, generator=g, dtype=F64) for k in mp.required_values}
        yield mp, mean, L, noise, vals, g


@pytest.mark.parametrize("kind", ["bmp", "prodmp"])
def test_float32_likelihoods_match_float64(kind, seed=11):
    times = torch.linspace(0.02, 2.0, 50, dtype=F64)
    pts = torch.arange(0, 50, 2)
    index = torch.stack([pts[:-1], pts[1:]], -1)
    worst = {"log_prob": 0.0, "marginal_log_prob": 0.0}
    for mp, mean, L, noise, vals, g in _sets(kind, 80, seed):
        d64 = mp.distribution(mean, L, times, noise_std=noise, **vals)
        d32 = mp.distribution(mean.float(), L.float(), times.float(), noise_std=noise,
                              **{k: v.float() for k, v in vals.items()})
        w = mean + (L @ torch.randn(2, mean.shape[-1], 1, generator=g, dtype=F64)).squeeze(-1)
        y = d64.trajectory_of(w).pos + noise * torch.randn(2, 50, mp.num_dof, dtype=F64, generator=g)
        for name, a, b in (("log_prob", d32.log_prob(y.float()), d64.log_prob(y)),
                           ("marginal_log_prob", d32.marginal_log_prob(index, y.float()), d64.marginal_log_prob(index, y))):
            assert a.dtype == torch.float32
            rel = ((a.double() - b).abs() / b.abs().clamp(min=1.0)).max().item()
            worst[name] = max(worst[name], rel)
    # float32 inputs round the means and factors at ~1e-7 relative; the rest is float64
    assert worst["log_prob"] < 1e-2 and worst["marginal_log_prob"] < 1e-2, worst


def test_a_covariance_beyond_float64_is_named():
    mp = ProDMP(1, 4, duration=2.0)
    L = torch.eye(mp.num_params, dtype=F64) * 1e200
    d = mp.distribution(torch.zeros(1, mp.num_params, dtype=F64), L.expand(1, -1, -1), torch.linspace(0.02, 2, 20, dtype=F64),
                        noise_std=1e-150, init_pos=torch.zeros(1, 1, dtype=F64), init_vel=torch.zeros(1, 1, dtype=F64))
    with pytest.raises(ValueError, match="cannot be factored even in float64 .* raise noise_std"):
        d.log_prob(torch.zeros(1, 20, 1, dtype=F64))
