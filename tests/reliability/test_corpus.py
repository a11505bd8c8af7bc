"""Table-driven corpus of bad inputs across the API (MPs, distributions, tasks, files) and the
CLI: each case asserts the error type and that the message names the bad value or key.

Counted with the cases of test_bad_mp_inputs.py, test_checkpoints.py and the config ranges of
tests/erl/test_config.py, the suite holds well over 150 such cases (``pytest --collect-only``).
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
import torch

from mp import BMP, ProDMP, ProMP

ROOT = Path(__file__).resolve().parents[2]
F64 = torch.float64

MPS = {
    "BMP": lambda **kw: BMP(2, 7, 3, duration=2.0, start="pos+vel", end="vel", **kw),
    "ProMP": lambda **kw: ProMP(2, 5, duration=2.0, **kw),
    "ProDMP": lambda **kw: ProDMP(2, 5, duration=2.0, **kw),
}
CLASSES = {"BMP": lambda *a, **kw: BMP(*a, **kw), "ProMP": lambda *a, **kw: ProMP(*a, **kw),
           "ProDMP": lambda *a, **kw: ProDMP(*a, **kw)}


def _vals(mp, B=1, dtype=torch.float32):
    return {k: torch.zeros(B, mp.num_dof, dtype=dtype) for k in mp.required_values}


def _times(n=20, dtype=torch.float32):
    return torch.linspace(0, 2, n, dtype=dtype)


def _dist(mp, **kw):
    P = mp.num_params
    args = dict(mean=torch.zeros(1, P), scale_tril=torch.eye(P).expand(1, P, P), times=_times(), noise_std=1e-3)
    args.update(kw)
    return mp.distribution(args.pop("mean"), args.pop("scale_tril"), args.pop("times"), **args, **_vals(mp))


# ---------------------------------------------------------------------- constructors, per MP
def _ctor_cases():
    cases = []
    for name, make in CLASSES.items():
        nb = 7 if name == "BMP" else 5
        for bad, match in ((0, "num_dof must be a positive int, got 0"), (-1, "got -1"), (True, "got True"),
                           (2.5, "got 2.5"), ("2", "got '2'")):
            cases.append((f"{name} num_dof={bad!r}", lambda m=make, b=bad, nb=nb: m(b, nb, duration=2.0), match))
        for bad, match in ((0, "duration must be a positive finite number of seconds, got 0"), (-1.0, "got -1.0"),
                           (float("nan"), "got nan"), (float("inf"), "got inf"), (True, "got True"), ("2", "got '2'")):
            cases.append((f"{name} duration={bad!r}", lambda m=make, b=bad, nb=nb: m(2, nb, duration=b), match))
        for bad, match in ((float("nan"), "t0 must be a finite number of seconds, got nan"), (float("-inf"), "got -inf"),
                           ("0", "got '0'")):
            cases.append((f"{name} t0={bad!r}", lambda m=make, b=bad, nb=nb: m(2, nb, duration=2.0, t0=b), match))
        cases.append((f"{name} clamp_times='yes'", lambda m=make, nb=nb: m(2, nb, duration=2.0, clamp_times="yes"),
                      "clamp_times must be True or False, got 'yes'"))
        for bad in (0, True, 2.5):
            cases.append((f"{name} num_basis={bad!r}", lambda m=make, b=bad: m(2, b, duration=2.0), f"num_basis .*got {bad!r}"))
    for bad in (0, -2, True, 1.5):
        cases.append((f"BMP degree={bad!r}", lambda b=bad: BMP(2, 7, b, duration=2.0), f"degree must be an int >= 1, got {bad!r}"))
    for key, bad in (("start", "position"), ("end", "acc"), ("baseline", "goal"), ("goal", "fixed")):
        cases.append((f"BMP {key}={bad!r}", lambda k=key, b=bad: BMP(2, 7, 3, duration=2.0, **{k: b}), f"{key} must be one of .*got {bad!r}"))
    for bad in (0.0, -1.0, float("nan"), True):
        cases.append((f"BMP weights_scale={bad!r}", lambda b=bad: BMP(2, 7, 3, duration=2.0, weights_scale=b),
                      f"weights_scale must be a positive finite number, got {bad!r}"))
    for key in ("alpha", "alpha_phase"):
        for bad in (0.0, -1.0, float("nan")):
            cases.append((f"ProDMP {key}={bad!r}", lambda k=key, b=bad: ProDMP(2, 5, duration=2.0, **{k: b}), f"{key} .*{bad!r}"))
    for bad in ([1.0, 2.0], float("nan"), 0.0):
        cases.append((f"ProDMP weights_scale={bad!r}", lambda b=bad: ProDMP(2, 5, duration=2.0, weights_scale=b), "weights_scale must be"))
    cases.append(("ProDMP goal_scale=nan", lambda: ProDMP(2, 5, duration=2.0, goal_scale=float("nan")), "goal_scale must be a finite"))
    cases.append(("ProMP zero_start=-1", lambda: ProMP(2, 5, duration=2.0, zero_start=-1), "zero_start must be an int >= 0"))
    return cases


# ---------------------------------------------------------------------- calls, per MP
def _call_cases():
    cases = []
    for name, make in MPS.items():
        mp = make()
        P = mp.num_params
        V = _vals(mp)
        traj = lambda params, times=None, vals=None, mp=mp, V=V: mp.trajectory(params, _times() if times is None else times,
                                                                              **(V if vals is None else vals))
        for dtype in (torch.int64, torch.bool, torch.float16, torch.complex64):
            cases.append((f"{name} trajectory params {dtype}", lambda d=dtype, P=P, t=traj: t(torch.zeros(1, P, dtype=d)),
                          f"params must be a float32 or float64 tensor, got {dtype}"))
        cases += [
            (f"{name} trajectory params [1, P+1]", lambda P=P, t=traj: t(torch.zeros(1, P + 1)), f"params must have shape \\[\\*B, {P}\\]"),
            (f"{name} trajectory params NaN", lambda P=P, t=traj: t(torch.full((1, P), float("nan"))), "params contains .* NaN/inf"),
            (f"{name} trajectory params list", lambda P=P, t=traj: t([0.0] * P), "params must be a torch.Tensor, got list"),
            (f"{name} trajectory times list", lambda P=P, t=traj: t(torch.zeros(1, P), [0.0, 1.0]), "times must be a torch.Tensor, got list"),
            (f"{name} trajectory times int", lambda P=P, t=traj: t(torch.zeros(1, P), torch.arange(3)), "times must be a float32 or float64"),
            (f"{name} trajectory times scalar", lambda P=P, t=traj: t(torch.zeros(1, P), torch.tensor(1.0)), "times must have shape"),
            (f"{name} trajectory times beyond", lambda P=P, t=traj: t(torch.zeros(1, P), torch.linspace(0, 3, 5)),
             "times must lie in \\[t0, t0 \\+ duration\\] = \\[0.0, 2.0\\] s, got values in \\[0, 3\\]"),
            (f"{name} trajectory times NaN", lambda P=P, t=traj: t(torch.zeros(1, P), torch.tensor([0.0, float("nan")])), "times contains"),
            (f"{name} trajectory mixed dtypes", lambda P=P, t=traj: t(torch.zeros(1, P, dtype=F64)), "inputs mix dtypes \\(params float64"),
            (f"{name} trajectory overflow", lambda P=P, t=traj: t(torch.full((1, P), 3e38)), "overflows torch.float32"),
        ]
        for key in mp.required_values:
            cases.append((f"{name} trajectory missing {key}", lambda P=P, t=traj, k=key, V=V: t(torch.zeros(1, P), vals={a: b for a, b in V.items() if a != k}),
                          f"needs {key}=\\[\\*B, 2\\]"))
            cases.append((f"{name} trajectory {key} [1, 3]", lambda P=P, t=traj, k=key, V=V: t(torch.zeros(1, P), vals={**V, k: torch.zeros(1, 3)}),
                          f"{key} must have shape \\[\\*B, 2\\], got \\(1, 3\\)"))
            cases.append((f"{name} trajectory {key} NaN", lambda P=P, t=traj, k=key, V=V: t(torch.zeros(1, P), vals={**V, k: torch.full((1, 2), float("nan"))}),
                          f"{key} contains 2 NaN/inf"))
        bad_tril = torch.eye(P).expand(1, P, P).clone()
        bad_tril[0, 0, 1] = 0.5
        neg_tril = torch.eye(P).expand(1, P, P).clone()
        neg_tril[0, 1, 1] = -1.0
        cases += [
            (f"{name} distribution mean [1, P-1]", lambda mp=mp, P=P: _dist(mp, mean=torch.zeros(1, P - 1)), f"mean must have shape \\[\\*B, {P}\\]"),
            (f"{name} distribution scale_tril [1, P, P-1]", lambda mp=mp, P=P: _dist(mp, scale_tril=torch.zeros(1, P, P - 1)),
             f"scale_tril must have shape \\[\\*B, {P}, {P}\\]"),
            (f"{name} distribution scale_tril upper", lambda mp=mp, L=bad_tril: _dist(mp, scale_tril=L), "lower triangular.*up to 0.5"),
            (f"{name} distribution scale_tril negative diagonal", lambda mp=mp, L=neg_tril: _dist(mp, scale_tril=L), "positive diagonal.*-1"),
            (f"{name} distribution scale_tril NaN", lambda mp=mp, P=P: _dist(mp, scale_tril=torch.full((1, P, P), float("nan")).tril()), "scale_tril contains"),
            (f"{name} distribution scale_tril int", lambda mp=mp, P=P: _dist(mp, scale_tril=torch.eye(P, dtype=torch.long).expand(1, P, P)), "scale_tril must be a float32"),
            (f"{name} distribution noise_std=-1", lambda mp=mp: _dist(mp, noise_std=-1.0), "noise_std must be a finite number >= 0, got -1.0"),
            (f"{name} distribution noise_std=inf", lambda mp=mp: _dist(mp, noise_std=float("inf")), "got inf"),
            (f"{name} distribution noise_std='x'", lambda mp=mp: _dist(mp, noise_std="x"), "got 'x'"),
            (f"{name} distribution mixed dtypes", lambda mp=mp, P=P: _dist(mp, mean=torch.zeros(1, P, dtype=F64)), "inputs mix dtypes"),
            (f"{name} marginal float index", lambda mp=mp: _dist(mp).marginal(torch.zeros(3, 2)), "index must be an integer tensor"),
            (f"{name} marginal index 20", lambda mp=mp: _dist(mp).marginal(torch.tensor([[0, 20]])), "index values must lie in \\[0, 19\\], got \\[0, 20\\]"),
            (f"{name} marginal index 1-D", lambda mp=mp: _dist(mp).marginal(torch.tensor([0, 1])), "index must be an integer tensor \\[\\*B, S, K\\]"),
            (f"{name} marginal kind", lambda mp=mp: _dist(mp).marginal(torch.tensor([[0, 1]]), kind="acc"), "kind .*'acc'"),
            (f"{name} marginal_log_prob pos shape", lambda mp=mp: _dist(mp).marginal_log_prob(torch.tensor([[0, 1]]), torch.zeros(1, 19, 2)),
             "pos must have shape \\[..., \\*B, 20, 2\\], got \\(1, 19, 2\\)"),
            (f"{name} marginal_log_prob needs vel", lambda mp=mp: _dist(mp).marginal_log_prob(torch.tensor([[0, 1]]), torch.zeros(1, 20, 2), kind="pos+vel"),
             "kind='pos\\+vel' needs vel"),
            (f"{name} log_prob pos NaN", lambda mp=mp: _dist(mp).log_prob(torch.full((1, 20, 2), float("nan"))), "pos contains 40 NaN/inf"),
            (f"{name} fit ridge=-1", lambda mp=mp: mp.fit(_times(), torch.zeros(1, 20, 2), ridge=-1.0), "ridge must be a finite number >= 0, got -1.0"),
            (f"{name} fit ridge=inf", lambda mp=mp: mp.fit(_times(), torch.zeros(1, 20, 2), ridge=float("inf")), "got inf"),
            (f"{name} fit one point", lambda mp=mp: mp.fit(torch.tensor([0.5]), torch.zeros(1, 1, 2)), "at least 2 time points"),
            (f"{name} fit wrong DoF", lambda mp=mp: mp.fit(_times(), torch.zeros(1, 20, 3)), "pos must have shape \\[\\*B, T, 2\\], got \\(1, 20, 3\\)"),
            (f"{name} fit times/pos length", lambda mp=mp: mp.fit(_times(10), torch.zeros(1, 20, 2)), "times has 10 points but pos has 20"),
            (f"{name} fit vel shape", lambda mp=mp: mp.fit(_times(), torch.zeros(1, 20, 2), vel=torch.zeros(1, 19, 2)), "vel must have the shape of pos"),
            (f"{name} fit int pos", lambda mp=mp: mp.fit(_times(), torch.zeros(1, 20, 2, dtype=torch.long)), "pos must be a float32 or float64"),
        ]
    return cases


CASES = _ctor_cases() + _call_cases()


@pytest.mark.parametrize("case", CASES, ids=[c[0] for c in CASES])
def test_api_bad_input_is_named(case):
    _, fn, match = case
    with pytest.raises(ValueError, match=match):
        fn()


# ---------------------------------------------------------------------- tasks
def _via(**kw):
    from tasks.via_point import ViaPointEnv

    return ViaPointEnv(**kw)


TASK_CASES = [
    ("ViaPointEnv batch [2, 3]", lambda: _via(batch_size=[2, 3]), "batch_size must be \\[N\\], got \\[2, 3\\]"),
    ("ViaPointEnv num_dof 0", lambda: _via(num_dof=0), "num_dof and num_via must be >= 1, got 0"),
    ("ViaPointEnv dt 0.03", lambda: _via(duration=2.0, dt=0.03), "duration \\(2.0 s\\) must be a multiple >= 2 of dt \\(0.03 s\\)"),
]


@pytest.mark.parametrize("case", TASK_CASES, ids=[c[0] for c in TASK_CASES])
def test_task_bad_input_is_named(case):
    _, fn, match = case
    with pytest.raises(ValueError, match=match):
        fn()


@pytest.mark.parametrize("bad, match", [
    (torch.zeros(2, 10, 2), "pos_des must have shape \\[N, T, D\\] = \\[2, 100, 2\\], got \\[2, 10, 2\\]"),
])  # non-finite targets end only their episodes (tests/tasks/test_extreme_episodes.py)
def test_via_point_episodes_bad_targets(bad, match):
    env = _via(batch_size=[2])
    env.reset()
    with pytest.raises(ValueError, match=match):
        env.run_episodes(bad, torch.zeros(2, 100, 2))


# ---------------------------------------------------------------------- files in a run directory
@pytest.mark.parametrize("content, match", [
    ("iteration,train/return\n0,abc\n", "line 2, column 'train/return': 'abc' is not a number"),
    ("iteration,train/return\n0,1,2\n", "line 2: 3 cells but the header names 2 columns"),
    ("train/return\n1.0\n", "no 'iteration' column"),
    ("iteration,train/return\n,1.0\n", "a row has no 'iteration'"),
])
def test_a_garbage_metrics_csv_names_the_file_and_resume_false(tmp_path, content, match):
    from erl.run.metrics import MetricsLogger

    (tmp_path / "metrics.csv").write_text(content)
    with pytest.raises(ValueError, match=f"metrics.csv.*{match}.*resume=false"):
        MetricsLogger(tmp_path)


# ---------------------------------------------------------------------- CLI
CLI_CASES = [
    (["mp=bmp_schema"], "Could not find 'mp/bmp_schema'"),
    (["+foo=1"], "unknown config key 'foo'"),
    (["algo.num_envs=0"], "config key 'algo.num_envs' must be >= 1, got 0"),
    (["task.reward=sparse"], "reward must be one of .*got 'sparse'"),
    (["device=cuda:x"], "device='cuda:x' is not a device; use cpu, cuda or cuda:N"),
    (["iterations=abc"], "Value 'abc' of type 'str' could not be converted to Integer"),
]


@pytest.mark.parametrize("args, match", CLI_CASES, ids=[" ".join(a) for a, _ in CLI_CASES])
def test_cli_bad_input_is_named_before_any_work(tmp_path, args, match):
    run = tmp_path / "run"
    res = subprocess.run([sys.executable, "-m", "erl.train", *args, f"hydra.run.dir={run}", "progress=false"],
                         capture_output=True, text=True, timeout=180, cwd=ROOT)
    assert res.returncode != 0
    assert __import__("re").search(match, res.stderr), res.stderr[-2000:]
    assert not (run / "checkpoint.pt").exists() and not (run / "metrics.csv").exists()
