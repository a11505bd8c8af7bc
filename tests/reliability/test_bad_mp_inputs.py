"""Bad MP inputs get a ValueError that names the value and what is allowed; nothing comes back
NaN or inf silently (overflowing weights, infinite noise, NaN ridge)."""

import pytest
import torch

from mp import BMP, ProDMP, ProMP

TIMES = torch.linspace(0, 2, 20)
MP = BMP(2, 7, 3, duration=2.0, start="pos+vel", end="vel")
P = MP.num_params
VALS = dict(init_pos=torch.zeros(1, 2), init_vel=torch.zeros(1, 2), end_vel=torch.zeros(1, 2))
EYE = torch.eye(P).expand(1, P, P)

CASES = {
    "t0 nan": (lambda: BMP(2, 7, 3, duration=2.0, t0=float("nan")), "t0 must be a finite number"),
    "num_dof True": (lambda: BMP(True, 7, 3, duration=2.0), "num_dof must be a positive int, got True"),
    "duration True": (lambda: ProMP(2, 5, duration=True), "duration must be a positive finite number"),
    "clamp_times str": (lambda: ProMP(2, 5, duration=2.0, clamp_times="yes"), "clamp_times must be True or False"),
    "ProDMP weights_scale 0": (lambda: ProDMP(2, 5, duration=2.0, weights_scale=0.0), "weights_scale must be a positive"),
    "ProDMP weights_scale < 0": (lambda: ProDMP(2, 5, duration=2.0, weights_scale=[1, 1, -1, 1, 1]),
                                 "weights_scale must be a positive"),
    "int params": (lambda: MP.trajectory(torch.zeros(1, P, dtype=torch.long), TIMES, **VALS),
                   "params must be a float32 or float64 tensor, got torch.int64"),
    "bool params": (lambda: MP.trajectory(torch.zeros(1, P, dtype=torch.bool), TIMES, **VALS), "got torch.bool"),
    "float16 params": (lambda: MP.trajectory(torch.zeros(1, P, dtype=torch.float16), TIMES, **VALS), "got torch.float16"),
    "complex params": (lambda: MP.trajectory(torch.zeros(1, P, dtype=torch.complex64), TIMES, **VALS), "got torch.complex64"),
    "int times": (lambda: MP.trajectory(torch.zeros(1, P), torch.arange(0, 3), **VALS), "times must be a float32 or float64"),
    "list times": (lambda: MP.trajectory(torch.zeros(1, P), [0.0, 1.0], **VALS), "times must be a torch.Tensor, got list"),
    "mixed dtypes": (lambda: MP.trajectory(torch.zeros(1, P, dtype=torch.float64), TIMES, **VALS),
                     "inputs mix dtypes \\(params float64, times float32"),
    "float32 overflow": (lambda: MP.trajectory(torch.full((1, P), 3e38), TIMES, **VALS), "overflows torch.float32 .* or float64"),
    "float64 overflow": (lambda: MP.trajectory(torch.full((1, P), 1e308, dtype=torch.float64), TIMES.double(),
                                               **{k: v.double() for k, v in VALS.items()}), "overflows torch.float64"),
    "noise inf": (lambda: MP.distribution(torch.zeros(1, P), EYE, TIMES, noise_std=float("inf"), **VALS),
                  "noise_std must be a finite number >= 0, got inf"),
    "noise str": (lambda: MP.distribution(torch.zeros(1, P), EYE, TIMES, noise_std="small", **VALS), "noise_std must be"),
    "int scale_tril": (lambda: MP.distribution(torch.zeros(1, P), torch.eye(P, dtype=torch.long).expand(1, P, P), TIMES, **VALS),
                       "scale_tril must be a float32 or float64 tensor"),
    "float64 scale_tril, float32 mean": (lambda: MP.distribution(torch.zeros(1, P), EYE.double(), TIMES, **VALS),
                                         "inputs mix dtypes"),
    "fit ridge nan": (lambda: MP.fit(TIMES, torch.randn(1, 20, 2), ridge=float("nan")), "ridge must be a finite number >= 0"),
    "fit one point": (lambda: MP.fit(torch.tensor([1.0]), torch.randn(1, 1, 2)), "at least 2 time points"),
    "fit list times": (lambda: MP.fit([0.0, 1.0], torch.randn(1, 2, 2)), "times must be a torch.Tensor"),
    "fit int pos": (lambda: MP.fit(TIMES, torch.zeros(1, 20, 2, dtype=torch.long)), "pos must be a float32 or float64"),
}


@pytest.mark.parametrize("case", list(CASES))
def test_bad_input_is_named(case):
    fn, match = CASES[case]
    with pytest.raises(ValueError, match=match):
        fn()


def test_noise_std_accepts_any_real_number():
    import numpy as np

    for noise in (np.float32(1e-3), torch.tensor(1e-3), 0):
        d = MP.distribution(torch.zeros(1, P), EYE, TIMES, noise_std=noise, **VALS)
        assert d.noise_std == pytest.approx(float(noise))
