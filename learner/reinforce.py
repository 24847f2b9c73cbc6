"""The REINFORCE loss and the learning-rate schedules (the algorithm, apart from the policy)."""

from __future__ import annotations

from torch import Tensor

from common.config import TrainConfig


def reinforce_loss(cost: Tensor, baseline_cost: Tensor, log_likelihood: Tensor,
                   weight: Tensor | None = None) -> Tensor:
    """mean((L - L_BL) * sum_t log p_t), optionally weighted per episode (importance ratios).

    cost is a tour length (lower is better): minimising this loss raises the likelihood of routes
    shorter than the baseline's.
    """
    adv = (cost - baseline_cost).detach()
    term = adv * log_likelihood
    if weight is not None:
        term = term * weight.detach()
    return term.mean()


def learning_rate(cfg: TrainConfig, epoch: int) -> float:
    """`constant`: lr. `paper`: lr * decay^epoch for the first `lr_decay_epochs` epochs, then constant."""
    if cfg.lr_schedule == "paper":
        return cfg.lr * cfg.lr_decay ** min(epoch, cfg.lr_decay_epochs)
    return cfg.lr


def importance_weights(log_likelihood: Tensor, behaviour_log_likelihood: Tensor) -> Tensor:
    """Truncated importance ratios min(1, p_theta / p_theta_v) of routes sampled under an older
    policy version (docs/design.md, Conventions); detached, in [0, 1]."""
    return (log_likelihood.detach() - behaviour_log_likelihood).clamp(max=0.0).exp()
