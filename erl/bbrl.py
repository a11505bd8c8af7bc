"""BBRL: black-box (episode-level) policy updates of MP weights with trust regions [1].

One episode is one "action", the weight vector ``w ~ π(·|c)``. With a context value
network ``V(c)`` the advantage is ``A = R − V(c)`` (normalised over the batch) and the
policy maximises

.. math::
    J(θ) = \\frac{1}{N} \\sum_i \\frac{\\tilde π_θ(w_i | c_i)}{π_{old}(w_i | c_i)} A_i
           - \\text{coeff} \\cdot d(π_θ, \\tilde π_θ)

where ``π̃`` is the trust-region projection of ``π_θ`` around ``π_old`` ([1], with the
projection layers of [2]); ``V`` regresses the return (MSE).

References:
    [1] Otto, F., Celik, O., Zhou, H., Ziesche, H., Ngo, V. A. and Neumann, G. (2022).
        Deep Black-Box Reinforcement Learning with Movement Primitives. CoRL.
    [2] Otto, F. et al. (2021). Differentiable Trust Region Layers for Deep RL. ICLR.
"""

from __future__ import annotations

import torch
from tensordict import TensorDict
from torch import Tensor
from torch.distributions import MultivariateNormal

from erl.execution import WEIGHTS_KEY
from erl.policy import MEAN_KEY, SCALE_TRIL_KEY
from erl.value import VALUE_KEY

__all__ = ["BBRLLoss", "normalize"]


def normalize(x: Tensor, eps: float = 1e-8) -> Tensor:
    """``(x − mean) / (std + eps)`` over all entries (unchanged for a single entry)."""
    if x.numel() < 2:
        return x - x.mean()
    return (x - x.mean()) / (x.std() + eps)


class BBRLLoss:
    """Policy and critic losses of BBRL.

    Args:
        normalize_advantages: normalise ``A = R − V(c)`` over the batch.
        entropy_coeff: coefficient of an entropy bonus (0 in [1]).

    The batch is the output of :meth:`erl.execution.EpisodeRunner.collect`; :meth:`prepare`
    adds ``"advantage"`` ``[N]``, ``"value_target"`` ``[N]`` and ``"old_log_prob"`` ``[N]``.
    """

    critic_in_key = "context"
    critic_extra_dims = 0

    def __init__(self, normalize_advantages: bool = True, entropy_coeff: float = 0.0):
        self.normalize_advantages = normalize_advantages
        self.entropy_coeff = entropy_coeff

    @torch.no_grad()
    def prepare(self, batch: TensorDict, critic, mp=None, times=None, generator=None) -> TensorDict:
        """Advantages with the critic before its update, and the behaviour policy's log-likelihoods."""
        ret = batch["episode_return"]
        value = critic(TensorDict({"context": batch["context"]}, batch_size=batch.batch_size))[VALUE_KEY][..., 0]
        adv = ret - value  # A = R − V(c) [1]
        batch.set("advantage", normalize(adv) if self.normalize_advantages else adv)
        batch.set("value_target", ret)
        old = MultivariateNormal(batch[MEAN_KEY], scale_tril=batch[SCALE_TRIL_KEY])
        batch.set("old_log_prob", old.log_prob(batch[WEIGHTS_KEY]))
        return batch

    def policy_loss(
        self, batch: TensorDict, policy, trust_region, step: int, mp=None, times=None, shared_cov: bool = False
    ) -> tuple[Tensor, dict[str, Tensor]]:
        """``−J(θ)`` on (a minibatch of) prepared episodes; returns the loss and detached stats."""
        mean, tril, mean_p, tril_p = trust_region.project_policy(policy, batch, step, shared_cov)
        new = MultivariateNormal(mean_p, scale_tril=tril_p)
        log_ratio = new.log_prob(batch[WEIGHTS_KEY]) - batch["old_log_prob"]  # whole weight vectors
        objective, stats = trust_region.surrogate(log_ratio, batch["advantage"])
        tr_loss = trust_region.regression_loss(mean, tril, mean_p, tril_p)
        entropy = new.entropy().mean()
        loss = -objective + tr_loss - self.entropy_coeff * entropy
        stats.update({"loss/policy": -objective.detach(), "loss/trust_region": tr_loss.detach()})
        return loss, stats

    def critic_loss(self, batch: TensorDict, critic) -> tuple[Tensor, dict[str, Tensor]]:
        """MSE of ``V(c)`` to the episode return."""
        value = critic(TensorDict({"context": batch["context"]}, batch_size=batch.batch_size))[VALUE_KEY][..., 0]
        loss = (value - batch["value_target"]).pow(2).mean()
        return loss, {"loss/critic": loss.detach()}

    def critic_inputs(self, batch: TensorDict) -> Tensor:
        """What the critic's input normaliser is updated with."""
        return batch["context"]

    def critic_batch(self, batch: TensorDict) -> TensorDict:
        """The critic's training set: one row per episode."""
        return batch.select("context", "value_target")
