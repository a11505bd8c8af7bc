"""Claim 4: imitation learning of digit writing from images with BMP, ProMP and ProDMP.

``python -m erl.experiments.imitation size=short|full``

An encoder–decoder network maps a 28 × 28 digit image to the weight distribution of an MP,
``N(μ, LLᵀ)`` over ``2 × W`` weights (full covariance across both DoFs; ``L`` lower triangular
with a softplus diagonal). The MP decodes it into a trajectory distribution given the start
position and velocity of the demonstration. Training minimises the pairwise loss of [1]
(Sec. IV-A):

.. math::
    \\mathcal{L} = -\\frac{1}{J} \\sum_{j=1}^{J} \\log \\mathcal{N}\\big(y_{(t,t')_j} \\mid
    \\mu_{(t,t')_j}, \\Sigma_{(t,t')_j}\\big)

over ``J`` random pairs of time points ``(t, t')`` per demonstration, from the MP marginals
(:meth:`mp.distribution.TrajectoryDistribution.marginal_log_prob` with index ``[B, J, 2]``).
Reported on held-out images: the pairwise NLL (fixed seeded pairs) and the MSE of the mean
trajectory. All MPs get the same ``W`` learned weights per DoF (BMP: ``W + 2`` control points,
two fixed by the start; ProMP: ``W`` RBFs; ProDMP: ``W − 1`` + goal).

The start point of BMP and ProDMP has zero variance (exact start), so time index 0 is not sampled
and ``noise_std`` (σ, added as σ²I) regularises the marginals near the start.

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
from torch import nn
from torch.nn import functional as F

from erl.run.curves import MP_NAMES
from erl.experiments.common import CONF_DIR, report, save_figure, save_json, save_table, settings
from erl.experiments.digits import make_digits
from erl.experiments.regression import make_mp

__all__ = ["run", "DigitEncoder", "pair_index", "main"]

NAME = "imitation"


class DigitEncoder(nn.Module):
    """Image ``[B, 1, 28, 28]`` → weight mean ``[B, P]`` and Cholesky factor ``[B, P, P]``.

    A small CNN encoder (two strided convolutions) and an MLP decoder with two heads.

    Args:
        num_params: ``P = 2 W``.
        channels: convolution channels.
        hidden: width of the MLP.
        min_std: added to the softplus diagonal of the factor.
        init_std: initial diagonal of the factor.
    """

    def __init__(self, num_params: int, channels: tuple[int, int] = (16, 32), hidden: int = 128,
                 min_std: float = 1e-3, init_std: float = 0.1):
        super().__init__()
        c1, c2 = channels
        self.conv = nn.Sequential(nn.Conv2d(1, c1, 3, stride=2, padding=1), nn.ReLU(),
                                  nn.Conv2d(c1, c2, 3, stride=2, padding=1), nn.ReLU())
        self.mlp = nn.Sequential(nn.Flatten(), nn.Linear(c2 * 7 * 7, hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU())
        self.num_params, self.min_std = num_params, min_std
        self.mean_head = nn.Linear(hidden, num_params)
        rows, cols = torch.tril_indices(num_params, num_params)
        self.register_buffer("_rows", rows, persistent=False)
        self.register_buffer("_cols", cols, persistent=False)
        self.register_buffer("_diag", rows == cols, persistent=False)
        self.tril_head = nn.Linear(hidden, rows.numel())
        nn.init.zeros_(self.tril_head.weight)
        nn.init.zeros_(self.tril_head.bias)
        self._diag_bias = float(np.log(np.expm1(init_std - min_std)))

    def forward(self, images: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        h = self.mlp(self.conv(images))
        raw = self.tril_head(h)
        vals = torch.where(self._diag, F.softplus(raw + self._diag_bias) + self.min_std, raw)
        tril = raw.new_zeros(*raw.shape[:-1], self.num_params, self.num_params)
        tril[..., self._rows, self._cols] = vals
        return self.mean_head(h), tril


def pair_index(batch: int, num_pairs: int, num_times: int, generator: torch.Generator) -> torch.Tensor:
    """Random distinct time-index pairs ``[B, J, 2]`` from ``1 … T−1`` (index 0 has zero variance)."""
    a = torch.randint(1, num_times, (batch, num_pairs, 1), generator=generator)
    off = torch.randint(1, num_times - 1, (batch, num_pairs, 1), generator=generator)
    b = 1 + (a - 1 + off) % (num_times - 1)  # ≠ a
    return torch.cat([a, b], dim=-1)


def _nll(mp, net, images, pos, vel, times, index, noise_std):
    mean, tril = net(images)
    values = {"init_pos": pos[:, 0], "init_vel": vel[:, 0]}
    kw = {k: values[k] for k in mp.required_values}
    dist = mp.distribution(mean, tril, times, noise_std=noise_std, **kw)
    return -dist.marginal_log_prob(index, pos).mean(), dist


def _data(s: dict, dtype=torch.float32):
    n_train, n_test = int(s["num_train"]), int(s["num_test"])
    data = make_digits(n_train + n_test, seed=int(s["seed"]), duration=float(s["duration"]),
                       num_times=int(s["num_times"]), image=True)
    t = lambda x: torch.as_tensor(x, dtype=dtype)  # noqa: E731
    split = lambda x: (x[:n_train], x[n_train:])  # noqa: E731
    images = t(data["images"]).unsqueeze(1)
    return t(data["times"]), split(images), split(t(data["pos"])), split(t(data["vel"])), split(data["labels"])


def train_one(name: str, s: dict, times, images, pos, vel) -> dict:
    """Train the network for MP ``name``; returns per-epoch curves, held-out metrics and the model."""
    torch.manual_seed(int(s["seed"]))
    mp = make_mp(name, int(s["num_weights"]), float(s["duration"]), (s.get("mp_opts") or {}).get(name))
    net = DigitEncoder(mp.num_params, hidden=int(s["hidden"]), init_std=float(s["init_std"]))
    opt = torch.optim.Adam(net.parameters(), lr=float(s["lr"]))
    (im_tr, im_te), (p_tr, p_te), (v_tr, v_te) = images, pos, vel
    n, T, bs = im_tr.shape[0], times.shape[0], int(s["batch_size"])
    gen = torch.Generator().manual_seed(int(s["seed"]))
    test_index = pair_index(im_te.shape[0], int(s["num_pairs"]), T, torch.Generator().manual_seed(12345))
    noise = float(s["noise_std"])
    train_curve, test_curve = [], []
    t0 = time.perf_counter()
    budget = float(s.get("time_budget_s") or float("inf"))
    for epoch in range(int(s["epochs"])):
        net.train()
        perm = torch.randperm(n, generator=gen)
        total, count = 0.0, 0
        for lo in range(0, n, bs):
            idx = perm[lo : lo + bs]
            index = pair_index(idx.numel(), int(s["num_pairs"]), T, gen)
            loss, _ = _nll(mp, net, im_tr[idx], p_tr[idx], v_tr[idx], times, index, noise)
            opt.zero_grad()
            loss.backward()
            nn.utils.clip_grad_norm_(net.parameters(), 10.0)
            opt.step()
            total += loss.item() * idx.numel()
            count += idx.numel()
        train_curve.append(total / count)
        test_curve.append(evaluate(mp, net, s, times, im_te, p_te, v_te, test_index)["nll"])
        if time.perf_counter() - t0 > budget:
            break
    seconds = time.perf_counter() - t0
    metrics = evaluate(mp, net, s, times, im_te, p_te, v_te, test_index)
    return {"mp": mp, "net": net, "train_nll": train_curve, "test_nll": test_curve, "epochs": len(train_curve),
            "seconds": seconds, **metrics}


@torch.no_grad()
def evaluate(mp, net, s, times, images, pos, vel, index) -> dict:
    """Held-out pairwise NLL (fixed pairs ``index``) and MSE of the mean trajectory."""
    net.eval()
    nll, dist = _nll(mp, net, images, pos, vel, times, index, float(s["noise_std"]))
    mse = (dist.mean - pos).square().mean().item()
    return {"nll": nll.item(), "mse": mse}


def run(cfg, out_dir) -> dict:
    """Run the experiment; writes ``imitation.png``, ``imitation_curves.png``, ``imitation.csv``, ``imitation.json``.

    Returns:
        ``{mp: {"test_nll_final", "test_mse", "train_nll" (per epoch), "test_nll" (per epoch),
        "epochs", "seconds"}, ..., "paths": [...]}``.
    """
    s = settings(cfg)
    out_dir = Path(out_dir)
    torch.set_num_threads(int(s.get("num_threads", 2)))
    times, images, pos, vel, labels = _data(s)
    results, models, rows = {}, {}, []
    for name in s["mps"]:
        r = train_one(name, s, times, images, pos, vel)
        models[name] = (r.pop("mp"), r.pop("net"))
        results[name] = {"test_nll_final": r["nll"], "test_mse": r["mse"], "train_nll": r["train_nll"],
                         "test_nll": r["test_nll"], "best_test_nll": min(r["test_nll"]),
                         "best_epoch": int(np.argmin(r["test_nll"])), "epochs": r["epochs"], "seconds": r["seconds"],
                         "num_weights": models[name][0].num_weights}
        rows.append({"mp": name, "num_weights": models[name][0].num_weights, "epochs": r["epochs"],
                     "train_nll_first": r["train_nll"][0], "train_nll_last": r["train_nll"][-1],
                     "test_nll": r["nll"], "best_test_nll": min(r["test_nll"]), "test_mse": r["mse"],
                     "seconds": r["seconds"]})

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    # reconstructions and samples for a few held-out digits
    im_te, p_te, v_te = images[1], pos[1], vel[1]
    lab_te = labels[1]
    show = []
    for digit in range(10):
        hits = np.flatnonzero(lab_te == digit)
        if hits.size:
            show.append(int(hits[0]))
        if len(show) == int(s["num_show"]):
            break
    mps = list(s["mps"])
    fig, axes = plt.subplots(len(show), 1 + len(mps), figsize=(2.3 * (1 + len(mps)), 2.3 * len(show)), squeeze=False)
    gen = torch.Generator().manual_seed(0)
    for row, i in enumerate(show):
        axes[row, 0].imshow(im_te[i, 0].numpy(), cmap="gray")
        axes[row, 0].set_axis_off()
        if row == 0:
            axes[row, 0].set_title("input image (held out)", fontsize=8)
        for col, name in enumerate(mps, start=1):
            mp, net = models[name]
            with torch.no_grad():
                mean, tril = net(im_te[i : i + 1])
                values = {"init_pos": p_te[i : i + 1, 0], "init_vel": v_te[i : i + 1, 0]}
                dist = mp.distribution(mean, tril, times, noise_std=float(s["noise_std"]),
                                       **{k: values[k] for k in mp.required_values})
                eps = torch.randn(int(s["num_samples_plot"]), mp.num_params, generator=gen)
                w = mean + (tril @ eps.unsqueeze(-1)).squeeze(-1)
                samples = dist.trajectory_of(w).pos  # [S, T, 2]
            ax = axes[row, col]
            for k in range(samples.shape[0]):
                ax.plot(samples[k, :, 0], samples[k, :, 1], color="C1", lw=0.5, alpha=0.5)
            ax.plot(p_te[i, :, 0], p_te[i, :, 1], "k-", lw=2.5, alpha=0.3)
            ax.plot(dist.mean[0, :, 0], dist.mean[0, :, 1], "C0-", lw=1.2)
            ax.set_aspect("equal")
            ax.set_xticks([]), ax.set_yticks([])
            if row == 0:
                ax.set_title(MP_NAMES.get(name, name), fontsize=9)
    fig.suptitle(f"Images to trajectory distributions: demonstration (grey), predicted mean (blue), "
                 f"{int(s['num_samples_plot'])} samples (orange)", fontsize=9)
    fig_path = save_figure(fig, out_dir / "imitation.png")
    fig, ax = plt.subplots(1, 1, figsize=(5, 3.5))
    for k, name in enumerate(mps):
        ax.plot(results[name]["train_nll"], f"C{k}-", label=f"{MP_NAMES.get(name, name)} train")
        ax.plot(results[name]["test_nll"], f"C{k}--", label=f"{MP_NAMES.get(name, name)} held-out")
    ax.set_xlabel("epoch")
    ax.set_ylabel("pairwise NLL (lower is better)")
    ax.set_title("NLL of consecutive point pairs, one seed")
    allv = np.concatenate([np.r_[results[n]["train_nll"], results[n]["test_nll"]] for n in mps])
    ax.set_ylim(allv.min() - 0.3, np.percentile(allv, 90) + 0.5)
    ax.legend(fontsize=7)
    curve_path = save_figure(fig, out_dir / "imitation_curves.png")
    table_path = save_table(out_dir / "imitation.csv", rows)
    json_path = save_json(out_dir / "imitation.json", {**results, "settings": s})
    results["paths"] = [str(fig_path), str(curve_path), str(table_path), str(json_path)]
    return results


@hydra.main(version_base="1.3", config_path=CONF_DIR, config_name=NAME)
def main(cfg) -> None:
    from hydra.core.hydra_config import HydraConfig

    out = run(cfg, HydraConfig.get().runtime.output_dir)
    for name in cfg.mps:
        r = out[name]
        print(f"[{NAME}] {name}: held-out NLL {r['test_nll_final']:.3f}, MSE {r['test_mse']:.4g} "
              f"({r['epochs']} epochs, {r['seconds']:.0f} s; train NLL {r['train_nll'][0]:.3f} -> {r['train_nll'][-1]:.3f})")
    report(NAME, out["paths"])


if __name__ == "__main__":
    main()
