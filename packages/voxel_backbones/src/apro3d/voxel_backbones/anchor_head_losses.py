"""The anchor head's three losses, written as plain functions of tensors (each tested against its formula).

* classification: sigmoid focal loss (Lin et al.), ``alpha`` for positives, ``1 - alpha`` for negatives;
* box regression: smooth-L1 on residuals with the heading replaced by the *sin-difference* pair
  ``(sin a cos b, cos a sin b)`` so that ``sin(a - b)``, not ``a - b``, is what is regressed
  (a box and its 180°-flipped twin cost the same; the direction classifier settles the sign);
* direction: 2-way (in general ``num_bins``) cross entropy on the heading's bin.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor

__all__ = ["sigmoid_focal_loss", "smooth_l1", "add_sin_difference", "direction_bins",
           "weighted_cross_entropy"]


def sigmoid_focal_loss(logits: Tensor, targets: Tensor, alpha: float = 0.25, gamma: float = 2.0) -> Tensor:
    """Element-wise focal loss; ``logits``, ``targets`` (..., C), targets in {0, 1}. Same shape out."""
    p = torch.sigmoid(logits)
    alpha_w = targets * alpha + (1 - targets) * (1 - alpha)
    pt = targets * (1 - p) + (1 - targets) * p  # 1 - probability of the true outcome
    # numerically stable BCE with logits: max(x, 0) - x t + log(1 + exp(-|x|))
    bce = torch.clamp(logits, min=0) - logits * targets + torch.log1p(torch.exp(-logits.abs()))
    return alpha_w * pt.pow(gamma) * bce


def smooth_l1(diff: Tensor, beta: float) -> Tensor:
    """``0.5 d^2 / beta`` for ``|d| < beta``, ``|d| - 0.5 beta`` beyond (``beta = 0``: plain L1)."""
    n = diff.abs()
    if beta <= 0:
        return n
    return torch.where(n < beta, 0.5 * n * n / beta, n - 0.5 * beta)


def add_sin_difference(preds: Tensor, targets: Tensor, dim: int = 6) -> tuple[Tensor, Tensor]:
    """Replace column ``dim`` of predictions / targets by ``sin(p) cos(t)`` / ``cos(p) sin(t)``.

    Their difference is ``sin(p - t)``.
    """
    p, t = preds[..., dim:dim + 1], targets[..., dim:dim + 1]
    p_enc = torch.sin(p) * torch.cos(t)
    t_enc = torch.cos(p) * torch.sin(t)
    return (torch.cat([preds[..., :dim], p_enc, preds[..., dim + 1:]], dim=-1),
            torch.cat([targets[..., :dim], t_enc, targets[..., dim + 1:]], dim=-1))


def direction_bins(headings: Tensor, offset: float, num_bins: int) -> Tensor:
    """The bin ``floor(((h - offset) mod 2 pi) / (2 pi / num_bins))`` of each heading, as int64."""
    period = 2 * math.pi
    shifted = headings - offset
    wrapped = shifted - torch.floor(shifted / period) * period
    return torch.clamp(torch.floor(wrapped / (period / num_bins)).long(), 0, num_bins - 1)


def weighted_cross_entropy(logits: Tensor, target_bins: Tensor, weights: Tensor) -> Tensor:
    """``logits`` (..., K), ``target_bins`` (...) int64, ``weights`` (...) -> per-element weighted CE (...)."""
    ce = F.cross_entropy(logits.reshape(-1, logits.shape[-1]), target_bins.reshape(-1), reduction="none")
    return ce.view(target_bins.shape) * weights
