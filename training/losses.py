"""Losses: focal loss for the score, plain smooth-L1 (phase 1), loss attenuation (paper Eq. 1) and the
calibration loss (paper Eq. 5) for the regressors. Regression terms average over positive pixels."""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F

from detector.decode import LOGVAR_RANGE


@dataclass
class LossParts:
    total: torch.Tensor
    cls: torch.Tensor
    reg: torch.Tensor
    calib: torch.Tensor


def focal_loss(
    logit: torch.Tensor, target: torch.Tensor, valid: torch.Tensor, alpha: float = 0.25, gamma: float = 2.0
) -> torch.Tensor:
    p = torch.sigmoid(logit)
    ce = F.binary_cross_entropy_with_logits(logit, target, reduction="none")
    p_t = p * target + (1 - p) * (1 - target)
    a_t = alpha * target + (1 - alpha) * (1 - target)
    loss = a_t * (1 - p_t) ** gamma * ce * valid
    return loss.sum() / target.sum().clamp(min=1.0)


def attenuated_loss(mean: torch.Tensor, logvar: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Eq. 1: 1/2 (y - u)^2 / sigma^2 + 1/2 log sigma^2, per regressor; inputs (P, 6)."""
    return (0.5 * torch.exp(-logvar) * (target - mean) ** 2 + 0.5 * logvar).sum(1).mean()


def calibration_loss(mean: torch.Tensor, logvar: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Eq. 5: |sigma^2 - (y - u)^2|, the residual held fixed so only the variance is pulled."""
    return (torch.exp(logvar) - (target - mean).detach() ** 2).abs().sum(1).mean()


def detection_loss(
    score_logit: torch.Tensor,  # (B, 1, H, W)
    reg: torch.Tensor,  # (B, 6, H, W) normalised
    logvar: torch.Tensor,  # (B, 6, H, W)
    cls_t: torch.Tensor,  # (B, H, W)
    ignore: torch.Tensor,  # (B, H, W) bool
    reg_t: torch.Tensor,  # (B, 6, H, W) normalised
    phase: int,
    calib_weight: float = 0.0,
) -> LossParts:
    cls = focal_loss(score_logit[:, 0], cls_t, (~ignore).float())
    pos = cls_t > 0
    zero = score_logit.sum() * 0.0
    if pos.any():
        m = reg.permute(0, 2, 3, 1)[pos]
        t = reg_t.permute(0, 2, 3, 1)[pos]
        lv = logvar.permute(0, 2, 3, 1)[pos].clamp(*LOGVAR_RANGE)
        if phase == 1:
            reg_loss = F.smooth_l1_loss(m, t, reduction="none").sum(1).mean() + 0.0 * lv.sum()
            cal = zero
        else:
            reg_loss = attenuated_loss(m, lv, t)
            cal = calibration_loss(m, lv, t) if calib_weight > 0 else zero
    else:
        reg_loss, cal = zero, zero
    total = cls + reg_loss + calib_weight * cal
    return LossParts(total, cls.detach(), reg_loss.detach(), cal.detach())
