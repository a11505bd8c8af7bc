"""TCE: step-based (segment-wise) policy updates of an episodic MP policy [1].

Per iteration ``K + 1`` state times ``t_0 < … < t_K`` (fixed interval, random offset)
split every episode into ``K`` segments. The likelihood of segment ``k`` is the MP's
Gaussian marginal of the executed desired positions at its two boundary points (all
DoFs), from the trajectory distribution of the (projected) weight Gaussian with the
boundary conditions of the start state ([1], segment-wise likelihood). With a step value
network ``V(s)`` trained on GAE targets, the segment advantage is

.. math::
    A_k = \\sum_{t=t_k}^{t_{k+1}-1} r_t + V(s_{t_{k+1}}) - V(s_{t_k})

([1], segment advantage) and the objective is the mean over episodes and segments of
``ratio_k · A_k`` minus the trust-region regression loss.

The segment-wise ratio is written here by hand (TorchRL has no segment likelihoods);
the critic's targets come from TorchRL's ``generalized_advantage_estimate``.

Time indexing: states ``s_t = observation[:, t]``, ``t = 0..T`` (``s_0`` after reset);
reward ``r_t`` moves ``s_t`` to ``s_{t+1}`` while tracking the desired position at
``control_times[t]``. The MP point of state time ``t_k`` is ``control_times[t_k − 1]``,
so ``t_k ∈ [1, T]``.

References:
    [1] Li, G., Zhou, H., Roth, D., Thilges, S., Otto, F., Lioutikov, R. and Neumann, G.
        (2024). Open the Black Box: Step-based Policy Updates for Temporally-Correlated
        Episodic Reinforcement Learning. ICLR.
"""

from __future__ import annotations

import torch
from tensordict import TensorDict
from torch import Tensor
from torchrl.objectives.value.functional import generalized_advantage_estimate

from erl.bbrl import normalize
from erl.execution import boundary_values
from erl.policy import MEAN_KEY, SCALE_TRIL_KEY
from erl.value import VALUE_KEY
from mp.base import unexpand

__all__ = ["TCELoss", "segment_times", "segment_advantages", "alive_mask", "segment_log_prob"]


def segment_times(
    num_steps: int, num_points: int = 25, interval: int = 4, generator: torch.Generator | None = None
) -> Tensor:
    """State times ``t_k = offset + k · interval``, ``k < num_points``, offset uniform in ``[1, T − (num_points−1)·interval]``.

    Returns:
        ``[num_points]`` long tensor of state indices in ``[1, num_steps]``.
    """
    span = (num_points - 1) * interval
    if num_points < 2 or interval < 1 or span > num_steps - 1:
        raise ValueError(
            f"{num_points} points with interval {interval} span {span} steps but the task has {num_steps}; "
            f"lower algo.loss.num_points or algo.loss.interval"
        )
    offset = 1 + int(torch.randint(0, num_steps - span, (), generator=generator))
    return offset + interval * torch.arange(num_points)


def alive_mask(done: Tensor) -> Tensor:
    """``[N, T]`` done → ``[N, T+1]``: state ``t`` is alive iff no step before it was done (``s_T`` is not)."""
    ended = torch.cumsum(done.long(), dim=-1) > 0  # [N, T]: done at or before step t
    return torch.cat([torch.ones_like(ended[..., :1]), ~ended], dim=-1)


def segment_advantages(reward: Tensor, values: Tensor, times: Tensor, alive: Tensor | None = None) -> Tensor:
    """``A_k = Σ_{t=t_k}^{t_{k+1}−1} r_t + V(s_{t_{k+1}}) − V(s_{t_k})``, the segment advantage of [1].

    Args:
        reward: ``[N, T]``.
        values: ``[N, T+1]`` ``V(s_t)``.
        times: ``[K+1]`` state times (long).
        alive: ``[N, T+1]`` bool; values of states after the episode's end count as 0.

    Returns:
        ``[N, K]``.
    """
    if alive is not None:
        values = values * alive
    cum = torch.cat([torch.zeros_like(reward[..., :1]), torch.cumsum(reward, -1)], -1)  # [N, T+1]
    seg_return = cum[..., times[1:]] - cum[..., times[:-1]]
    return seg_return + values[..., times[1:]] - values[..., times[:-1]]


def segment_log_prob(dist, pos_des: Tensor, index: Tensor) -> Tensor:
    """Log-likelihood of each segment's boundary points under ``dist.marginal(index)``.

    Args:
        dist: :class:`mp.distribution.TrajectoryDistribution` on the control-time grid, batch ``[N]``.
        pos_des: ``[N, T, D]`` executed desired positions.
        index: ``[K, 2]`` control-time indices of each segment's two points.

    Returns:
        ``[N, K]``.
    """
    # factored and solved in float64 (mp.distribution): a float32 solve with ProDMP's
    # ill-conditioned segment factors is wrong by orders of magnitude
    return dist.marginal_log_prob(index, pos_des.to(dist.weight_mean.dtype))


class TCELoss:
    """Policy and critic losses of TCE; see the module docstring.

    Args:
        num_points: segment boundaries per episode (``K + 1``; 25 in [1]).
        interval: steps between consecutive points (4 in [1]).
        gamma: discount of the critic's GAE targets (1 in [1]).
        lmbda: GAE λ (0.95 in [1]).
        normalize_advantages: normalise segment advantages over the batch.
        noise_std: observation noise of the trajectory distribution (keeps marginals PD).
        entropy_coeff: coefficient of an entropy bonus.
        double: evaluate segment likelihoods in float64.
        append_phase: append the phase ``t / T`` to the step observations of the critic
            (episodic values depend on the time left; not every task observes it).
    """

    critic_in_key = "observation"

    def __init__(
        self,
        num_points: int = 25,
        interval: int = 4,
        gamma: float = 1.0,
        lmbda: float = 0.95,
        normalize_advantages: bool = True,
        noise_std: float = 1e-4,
        entropy_coeff: float = 0.0,
        double: bool = True,
        append_phase: bool = True,
    ):
        self.append_phase = append_phase
        self.critic_extra_dims = int(append_phase)
        self.num_points, self.interval = num_points, interval
        self.gamma, self.lmbda = gamma, lmbda
        self.normalize_advantages = normalize_advantages
        self.noise_std, self.entropy_coeff = noise_std, entropy_coeff
        self.dtype = torch.float64 if double else torch.float32

    # ------------------------------------------------------------------ helpers
    def distribution(self, mp, mean: Tensor, tril: Tensor, times: Tensor, batch: TensorDict):
        """Trajectory distribution of ``N(mean, tril)`` with the episodes' start-state boundary values."""
        bv = boundary_values(mp, batch["init_pos"].to(self.dtype), batch["init_vel"].to(self.dtype))
        # unexpand before the cast: a shared factor is cast, checked and factored once
        return mp.distribution(
            mean.to(self.dtype), unexpand(tril, 2).to(self.dtype), times.to(self.dtype), noise_std=self.noise_std, **bv
        )

    @staticmethod
    def _index(batch: TensorDict) -> Tensor:
        seg = batch["segment_times"]  # [N, K+1] state times (equal rows)
        t = seg[0] - 1  # control-time index of state time t_k
        return torch.stack([t[:-1], t[1:]], -1)  # [K, 2]

    def critic_observation(self, batch: TensorDict) -> Tensor:
        """Critic input ``[N, T+1, O (+1)]``: the step observations (and the phase ``t / T``)."""
        obs = batch["observation"]
        if not self.append_phase:
            return obs
        steps = obs.shape[-2]
        phase = torch.arange(steps, dtype=obs.dtype, device=obs.device) / (steps - 1)
        return torch.cat([obs, phase.view(1, steps, 1).expand(*obs.shape[:-1], 1)], -1)

    def values(self, critic, batch: TensorDict) -> Tensor:
        """``V(s_t)`` ``[N, T+1]``."""
        obs = self.critic_observation(batch)
        return critic(TensorDict({"observation": obs}, batch_size=obs.shape[:-1]))[VALUE_KEY][..., 0]

    # ------------------------------------------------------------------ API
    @torch.no_grad()
    def prepare(self, batch: TensorDict, critic, mp, times: Tensor, generator=None) -> TensorDict:
        """Add ``"segment_times"`` ``[N, K+1]``, ``"advantage"`` ``[N, K]``, ``"old_log_prob"`` ``[N, K]``,
        ``"value_target"`` ``[N, T]`` and ``"alive"`` ``[N, T+1]`` (critic before its update)."""
        n, t = batch["reward"].shape
        values = self.values(critic, batch)  # [N, T+1]
        alive = alive_mask(batch["done"])
        values = values * alive
        done = batch["done"].unsqueeze(-1)
        adv, target = generalized_advantage_estimate(
            self.gamma,
            self.lmbda,
            values[:, :-1].unsqueeze(-1),
            values[:, 1:].unsqueeze(-1),
            batch["reward"].unsqueeze(-1),
            done=done,
            terminated=done,
            time_dim=-2,
        )
        batch.set("value_target", target[..., 0])
        batch.set("alive", alive)
        seg = segment_times(t, self.num_points, self.interval, generator)  # [K+1]
        batch.set("segment_times", seg.expand(n, -1).clone())
        seg_adv = segment_advantages(batch["reward"], values, seg, alive)  # segment advantages [1]
        batch.set("advantage", normalize(seg_adv) if self.normalize_advantages else seg_adv)
        dist = self.distribution(mp, batch[MEAN_KEY], batch[SCALE_TRIL_KEY], times, batch)
        batch.set("old_log_prob", segment_log_prob(dist, batch["pos_des"], self._index(batch)))
        return batch

    def policy_loss(
        self, batch: TensorDict, policy, trust_region, step: int, mp=None, times=None, shared_cov: bool = False
    ) -> tuple[Tensor, dict[str, Tensor]]:
        """``−mean_{i,k}(ratio_ik · A_ik)`` + trust-region regression loss on (a minibatch of) episodes."""
        mean, tril, mean_p, tril_p = trust_region.project_policy(policy, batch, step, shared_cov)
        dist = self.distribution(mp, mean_p, tril_p, times, batch)
        log_prob = segment_log_prob(dist, batch["pos_des"], self._index(batch))  # [N, K]
        log_ratio = (log_prob - batch["old_log_prob"]).to(mean.dtype)  # segment-wise ratio [1]
        objective, stats = trust_region.surrogate(log_ratio, batch["advantage"])
        tr_loss = trust_region.regression_loss(mean, tril, mean_p, tril_p)
        loss = -objective + tr_loss
        if self.entropy_coeff:
            entropy = torch.distributions.MultivariateNormal(mean_p, scale_tril=tril_p).entropy().mean()
            loss = loss - self.entropy_coeff * entropy
        stats.update({"loss/policy": -objective.detach(), "loss/trust_region": tr_loss.detach()})
        return loss, stats

    def critic_inputs(self, batch: TensorDict) -> Tensor:
        """What the critic's input normaliser is updated with: the alive step observations."""
        return self.critic_observation(batch)[alive_mask(batch["done"])]

    def critic_batch(self, batch: TensorDict) -> TensorDict:
        """The critic's training set: one row per alive step ``s_0 … s_{T−1}``."""
        n, t = batch["reward"].shape
        rows = TensorDict(
            {"observation": self.critic_observation(batch)[:, :-1], "value_target": batch["value_target"]},
            batch_size=[n, t],
        )
        return rows[batch["alive"][:, :-1]]

    def critic_loss(self, batch: TensorDict, critic) -> tuple[Tensor, dict[str, Tensor]]:
        """MSE of ``V(s_t)`` to the GAE(γ, λ) targets (rows of :meth:`critic_batch`)."""
        value = critic(TensorDict({"observation": batch["observation"]}, batch_size=batch.batch_size))[VALUE_KEY][..., 0]
        loss = (value - batch["value_target"]).pow(2).mean()
        return loss, {"loss/critic": loss.detach()}
