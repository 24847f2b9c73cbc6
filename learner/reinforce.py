"""The REINFORCE loss and the learning-rate schedules (the algorithm, apart from the policy)."""

from __future__ import annotations

from torch import Tensor

from common.config import TrainConfig


def reinforce_loss(cost: Tensor, baseline_cost: Tensor, log_likelihood: Tensor,
                   weight: Tensor | None = None) -> Tensor:
    """mean((L - L_BL) * sum_t log p_t), optionally weighted per episode (importance ratios).

    cost is a tour length (lower is better): minimising this loss raises the likelihood of routes
    shorter than the baseline's.

    Weighted (routes of an older policy version), each episode's advantage is taken relative to
    the mean advantage of the batch's other episodes (leave-one-out, so no episode's baseline
    depends on its own route). Truncated ratios do not average to one over the routes, so a
    common offset of the advantages (a policy behind or ahead of its frozen baseline) would
    otherwise push along sum_i w_i grad log p_i, which is not zero in expectation: it lowers most
    the routes the last steps already made less likely, a drift that feeds itself once the policy
    falls behind its baseline (docs/results/reliability.md, "The soaks' collapse").
    """
    adv = (cost - baseline_cost).detach()
    if weight is not None and adv.numel() > 1:
        adv = adv - (adv.sum() - adv) / (adv.numel() - 1)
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
