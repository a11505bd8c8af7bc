"""Claim 3: planning with exact boundary conditions and a velocity bound (BMP) vs reward shaping (ProDMP).

``python -m erl.experiments.planning size=short|full``

A 2-D point moves in ``duration`` s from a start position and velocity to a goal position with a
desired end velocity, around circular obstacles, with a per-axis velocity bound ``|ẏ_d| ≤ v_max``.
Both MPs are optimised with CMA-ES (``cma``) for ``iterations`` generations on the same task
cost (obstacle penetration + a small acceleration cost); they differ in how they handle the
boundary conditions and the bound:

* BMP (degree 3, start ``pos+vel``, end ``pos+vel``, ``line`` baseline towards the given goal):
  the four boundary values are fixed control points (exact by construction, Sec. III-B of [1]);
  the bound is a soft penalty on the velocity control points,
  :meth:`mp.bmp.BMP.velocity_bound_penalty` — by the convex-hull property bounding them bounds
  ``ẏ(t)`` everywhere (Sec. III-C of [1]);
* ProDMP (start position and velocity exact by construction; goal learned): reward shaping, i.e.
  penalties on the end position error, the end velocity error and on velocity-bound violations at
  every time step.

Both have the same number of learned weights per DoF. Reported per MP: obstacle penetration
(m, max over time and obstacles), max velocity excess over the bound, final position and velocity
errors; over ``num_seeds`` CMA-ES seeds (best path of seed 0 is plotted).

References:
    [1] Liao, W., Li, G., Zhou, H., Lioutikov, R. and Neumann, G. (2024). BMP: Bridging the Gap
        between B-Spline and Movement Primitives. arXiv:2411.10336.
"""

from __future__ import annotations

import time
from pathlib import Path

import hydra
import numpy as np
import torch

from erl.experiments.common import CONF_DIR, report, save_figure, save_json, save_table, settings
from mp import BMP, ProDMP

__all__ = ["run", "Problem", "main"]

NAME = "planning"
_DT = torch.float64


class Problem:
    """The planning task: start state, goal state, obstacles, velocity bound and costs.

    Args:
        s: flattened settings (see ``conf/experiments/planning.yaml``).
    """

    def __init__(self, s: dict):
        self.duration = float(s["duration"])
        self.times = torch.linspace(0.0, self.duration, int(s["num_times"]), dtype=_DT)
        self.init_pos = torch.tensor(s["init_pos"], dtype=_DT)
        self.init_vel = torch.tensor(s["init_vel"], dtype=_DT)
        self.goal_pos = torch.tensor(s["goal_pos"], dtype=_DT)
        self.goal_vel = torch.tensor(s["goal_vel"], dtype=_DT)
        obs = torch.tensor(s["obstacles"], dtype=_DT)  # [O, 3]: x, y, radius
        self.centers, self.radii = obs[:, :2], obs[:, 2]
        self.max_vel = float(s["max_vel"])
        self.margin = float(s["obstacle_margin"])
        self.w = dict(s["weights"])

    def values(self, batch: int) -> dict[str, torch.Tensor]:
        e = lambda v: v.expand(batch, 2)  # noqa: E731
        return {"init_pos": e(self.init_pos), "init_vel": e(self.init_vel), "end_pos": e(self.goal_pos),
                "end_vel": e(self.goal_vel), "goal": e(self.goal_pos)}

    def penetration(self, pos: torch.Tensor, margin: float = 0.0) -> torch.Tensor:
        """Depth inside each obstacle (inflated by ``margin``) ``[*B, T, O]`` (m, ≥ 0)."""
        dist = (pos.unsqueeze(-2) - self.centers).norm(dim=-1)  # [*B, T, O]
        return torch.relu(self.radii + margin - dist)

    def task_cost(self, traj) -> torch.Tensor:
        """Cost both MPs share: obstacle penetration (with margin) and mean squared acceleration."""
        pen = self.penetration(traj.pos, self.margin).square().sum((-1, -2))
        acc = traj.acc.square().sum(-1).mean(-1)
        return self.w["obstacle"] * pen + self.w["acc"] * acc

    def vel_excess(self, vel: torch.Tensor) -> torch.Tensor:
        """Per-axis excess over the bound ``[*B, T, D]``."""
        return torch.relu(vel.abs() - self.max_vel)


def _make_mps(s: dict, prob: Problem):
    bmp = BMP(num_dof=2, num_basis=int(s["bmp_num_basis"]), degree=3, duration=prob.duration,
              start="pos+vel", end="pos+vel", baseline="line", goal="given")
    pd = dict(s.get("prodmp") or {})
    prodmp = ProDMP(num_dof=2, num_basis=bmp.num_weights - 1, duration=prob.duration, alpha=pd.get("alpha", 25.0),
                    alpha_phase=pd.get("alpha_phase", 3.0), width_factor=pd.get("width_factor", 3.0),
                    relative_goal=pd.get("relative_goal", False), auto_scale_basis=pd.get("auto_scale_basis", True))
    return bmp, prodmp


def _cost_fn(name: str, mp, prob: Problem):
    """Batched cost ``params [P, D·W] -> [P]`` for ``name`` in ("bmp", "prodmp")."""
    w = prob.w

    def cost(params: torch.Tensor) -> torch.Tensor:
        values = prob.values(params.shape[0])
        kw = {k: values[k] for k in mp.required_values}
        traj = mp.trajectory(params, prob.times, **kw)
        c = prob.task_cost(traj)
        if name == "bmp":
            c = c + w["vel_cp"] * mp.velocity_bound_penalty(params, prob.max_vel, **kw)
        else:  # reward shaping of the same goals
            c = c + w["end_pos"] * (traj.pos[:, -1] - prob.goal_pos).square().sum(-1)
            c = c + w["end_vel"] * (traj.vel[:, -1] - prob.goal_vel).square().sum(-1)
            c = c + w["vel_bound"] * prob.vel_excess(traj.vel).square().sum((-1, -2)) / prob.times.shape[0]
        return c

    return cost


def _initial_mean(name: str, mp, prob: Problem) -> np.ndarray:
    x0 = np.zeros(mp.num_params)
    if name == "prodmp":  # goal weight (last per DoF) at the goal, in the scaled parameterisation
        W = mp.num_weights
        goal_scale = mp.basis_scale[-1].item()
        goal = prob.goal_pos - (prob.init_pos if mp.relative_goal else 0.0)
        for d in range(2):
            x0[d * W + W - 1] = goal[d].item() / goal_scale
    return x0


def optimise(name: str, mp, prob: Problem, s: dict, seed: int) -> dict:
    """CMA-ES on the batched cost; returns the best parameters, cost curve and metrics."""
    import cma

    cost = _cost_fn(name, mp, prob)
    es = cma.CMAEvolutionStrategy(_initial_mean(name, mp, prob), float(s["sigma0"][name]),
                                  {"popsize": int(s["popsize"]), "seed": seed + 1, "verbose": -9,
                                   "maxiter": int(s["iterations"])})
    best_x, best_f, curve = None, np.inf, []
    for _ in range(int(s["iterations"])):
        xs = es.ask()
        with torch.no_grad():
            fs = cost(torch.as_tensor(np.asarray(xs), dtype=_DT)).numpy()
        es.tell(xs, fs.tolist())
        i = int(np.argmin(fs))
        if fs[i] < best_f:
            best_f, best_x = float(fs[i]), np.asarray(xs[i])
        curve.append(best_f)
    params = torch.as_tensor(best_x, dtype=_DT).unsqueeze(0)
    values = prob.values(1)
    kw = {k: values[k] for k in mp.required_values}
    traj = mp.trajectory(params, prob.times, **kw)
    pos, vel = traj.pos[0], traj.vel[0]
    out = {
        "cost": best_f,
        "curve": curve,
        "obstacle_penetration": prob.penetration(pos).max().item(),
        "max_vel_excess": prob.vel_excess(vel).max().item(),
        "max_abs_vel": vel.abs().max().item(),
        "final_pos_error": (pos[-1] - prob.goal_pos).norm().item(),
        "final_vel_error": (vel[-1] - prob.goal_vel).norm().item(),
        "init_pos_error": (pos[0] - prob.init_pos).norm().item(),
        "init_vel_error": (vel[0] - prob.init_vel).norm().item(),
        "pos": pos.numpy(),
        "vel": vel.numpy(),
        "params": best_x,
    }
    if name == "bmp":
        vcp = mp.velocity_control_points(params, **kw)[0]
        out["max_abs_vel_cp"] = vcp.abs().max().item()
        out["vel_cp_excess"] = torch.relu(vcp.abs() - prob.max_vel).max().item()
        out["vel_cp"] = vcp.numpy()
    return out


_METRICS = ("obstacle_penetration", "max_vel_excess", "final_pos_error", "final_vel_error",
            "init_pos_error", "init_vel_error", "cost")


def run(cfg, out_dir) -> dict:
    """Run the experiment; writes ``planning.png``, ``planning.csv`` and ``planning.json``.

    Returns:
        ``{"bmp": {metric: value of seed 0, ..., "mean": {...}, "std": {...}}, "prodmp": {...},
        "max_vel": ..., "paths": [...]}`` (seed-0 entries also hold ``pos``/``vel`` arrays).
    """
    s = settings(cfg)
    out_dir = Path(out_dir)
    t_start = time.perf_counter()
    prob = Problem(s)
    bmp, prodmp = _make_mps(s, prob)
    runs = {"bmp": [], "prodmp": []}
    for seed in range(int(s["num_seeds"])):
        for name, mp in (("bmp", bmp), ("prodmp", prodmp)):
            runs[name].append(optimise(name, mp, prob, s, int(s["seed"]) + seed))
    rows, results = [], {"max_vel": prob.max_vel, "num_weights": bmp.num_weights, "bmp_num_basis": bmp.num_basis,
                         "prodmp_num_basis": prodmp.num_basis}
    for name, rs in runs.items():
        for seed, r in enumerate(rs):
            row = {"mp": name, "seed": seed, **{m: r[m] for m in _METRICS}}
            if name == "bmp":
                row["vel_cp_excess"] = r["vel_cp_excess"]
            rows.append(row)
        summary = dict(rs[0])
        summary["mean"] = {m: float(np.mean([r[m] for r in rs])) for m in _METRICS}
        summary["std"] = {m: float(np.std([r[m] for r in rs])) for m in _METRICS}
        if name == "bmp":
            summary["mean"]["vel_cp_excess"] = float(np.mean([r["vel_cp_excess"] for r in rs]))
            summary["max_vel_cp_excess_all_seeds"] = float(np.max([r["vel_cp_excess"] for r in rs]))
        results[name] = summary
    results["seconds"] = time.perf_counter() - t_start

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(15, 4.3))
    ax = axes[0]
    for k, ((cx, cy), r) in enumerate(zip(prob.centers.numpy(), prob.radii.numpy())):
        ax.add_patch(plt.Circle((cx, cy), r, color="0.6", alpha=0.6, label="obstacle" if k == 0 else None))
    colors = {"bmp": "C0", "prodmp": "C1"}
    for name, label in (("bmp", "BMP"), ("prodmp", "ProDMP")):
        p = results[name]["pos"]
        ax.plot(p[:, 0], p[:, 1], color=colors[name], label=label)
    ax.plot(*prob.init_pos.numpy(), "ks", label="start")
    ax.plot(*prob.goal_pos.numpy(), "k*", ms=12, label="goal")
    sc = 0.25
    ax.arrow(*prob.init_pos.numpy(), *(sc * prob.init_vel.numpy()), head_width=0.05, color="k")
    ax.arrow(*prob.goal_pos.numpy(), *(sc * prob.goal_vel.numpy()), head_width=0.05, color="k")
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title(f"best paths after {s['iterations']} CMA-ES iterations")
    ax.legend(fontsize=7)
    t = prob.times.numpy()
    for d, axis in enumerate(("x", "y")):
        ax = axes[1 + d]
        for name, label in (("bmp", "BMP"), ("prodmp", "ProDMP")):
            ax.plot(t, results[name]["vel"][:, d], color=colors[name], label=label)
        vcp = results["bmp"]["vel_cp"][:, d]
        # velocity control points at their Greville abscissae (degree-2 velocity spline)
        knots = bmp.knots.numpy()[1:-1]
        grev = np.array([knots[i + 1 : i + 3].mean() for i in range(len(vcp))]) * prob.duration
        ax.plot(grev, vcp, "o--", color=colors["bmp"], ms=3, lw=0.6, alpha=0.7, label="BMP velocity ctrl pts")
        for sign in (1, -1):
            ax.axhline(sign * prob.max_vel, color="r", ls="--", lw=1, label="velocity bound" if sign > 0 else None)
        ax.plot([t[-1]], [prob.goal_vel[d].item()], "k*", ms=10, label="desired end vel")
        ax.set_xlabel("time (s)")
        ax.set_ylabel(f"velocity {axis} (m/s)")
        ax.set_title(f"velocity {axis}, bound ±{prob.max_vel}")
        ax.legend(fontsize=7)
    fig_path = save_figure(fig, out_dir / "planning.png")
    table_path = save_table(out_dir / "planning.csv", rows)
    light = {k: v for k, v in results.items() if k not in ("bmp", "prodmp")}
    for name in ("bmp", "prodmp"):
        light[name] = {k: v for k, v in results[name].items() if k not in ("pos", "vel", "params", "vel_cp", "curve")}
    json_path = save_json(out_dir / "planning.json", light)
    results["paths"] = [str(fig_path), str(table_path), str(json_path)]
    return results


@hydra.main(version_base="1.3", config_path=CONF_DIR, config_name=NAME)
def main(cfg) -> None:
    from hydra.core.hydra_config import HydraConfig

    out = run(cfg, HydraConfig.get().runtime.output_dir)
    for name in ("bmp", "prodmp"):
        m = out[name]["mean"]
        print(f"[{NAME}] {name}: penetration {m['obstacle_penetration']:.3g} m, vel excess {m['max_vel_excess']:.3g} m/s, "
              f"final pos err {m['final_pos_error']:.3g} m, final vel err {m['final_vel_error']:.3g} m/s (mean of seeds)")
    report(NAME, out["paths"])


if __name__ == "__main__":
    main()
