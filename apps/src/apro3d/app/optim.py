"""The paper's optimiser: Adam with decoupled weight decay under the one-cycle policy.

OpenPCDet's ``adam_onecycle`` = Adam + "true" (decoupled) weight decay, learning rate rising from
``lr / div_factor`` to ``lr`` over ``pct_start`` of the steps then cosine-annealing to
``lr / div_factor / 1e4``, while beta1 moves 0.95 -> 0.85 and back. torch's ``AdamW`` and
``OneCycleLR`` (with ``cycle_momentum``, which drives Adam's beta1) implement exactly that.

The step is torch's fused AdamW kernel where every parameter lives on a device that has one (CPU,
CUDA): the same update as the per-tensor loop to float32 rounding, measured ~6x cheaper on this
project's CPU models (SECOND + RFE, 3.3 M parameters in 229 tensors: 16 ms against 94 ms a step on one
thread), where the loop's per-tensor overhead was a visible share of a training step.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

import torch

__all__ = ["OptimConfig", "build_optimizer"]


@dataclass(frozen=True)
class OptimConfig:
    lr: float = 0.01  # peak learning rate of the cycle
    weight_decay: float = 0.01
    momentums: tuple[float, float] = (0.95, 0.85)  # (max, base) beta1
    pct_start: float = 0.4
    div_factor: float = 10.0
    final_div_factor: float = 1e4
    grad_norm_clip: float = 10.0

    def __post_init__(self) -> None:
        if self.lr <= 0:
            raise ValueError(f"lr: expected > 0, got {self.lr}")
        if not 0 < self.pct_start < 1:
            raise ValueError(f"pct_start: expected in (0, 1), got {self.pct_start}")


_FUSED_DEVICES = ("cpu", "cuda")


def _fused_supported(params: list) -> bool | None:
    """True when torch's fused AdamW takes every parameter (floating point, on a CPU or CUDA device);
    else None (torch's default loop). ``params``: tensors or param-group dicts."""
    flat: list[torch.Tensor] = []
    for p in params:
        group = p["params"] if isinstance(p, dict) else p
        flat += [group] if isinstance(group, torch.Tensor) else list(group)
    if flat and all(t.device.type in _FUSED_DEVICES and t.is_floating_point() for t in flat):
        return True
    return None


def build_optimizer(params: Iterable[torch.nn.Parameter], cfg: OptimConfig, total_steps: int):
    """``(optimizer, scheduler)``; call ``scheduler.step()`` once per optimiser step."""
    if total_steps < 1:
        raise ValueError(f"total_steps: expected >= 1, got {total_steps}")
    params = list(params)
    optimizer = torch.optim.AdamW(params, lr=cfg.lr / cfg.div_factor, betas=(cfg.momentums[0], 0.99),
                                  weight_decay=cfg.weight_decay, fused=_fused_supported(params))
    scheduler = torch.optim.lr_scheduler.OneCycleLR(
        optimizer, max_lr=cfg.lr, total_steps=total_steps, pct_start=cfg.pct_start,
        anneal_strategy="cos", cycle_momentum=True, base_momentum=cfg.momentums[1],
        max_momentum=cfg.momentums[0], div_factor=cfg.div_factor, final_div_factor=cfg.final_div_factor)
    return optimizer, scheduler
