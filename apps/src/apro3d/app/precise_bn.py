"""Re-estimate BatchNorm running statistics after training ("precise BN").

The backbones use BatchNorm with momentum 0.01 (OpenPCDet's value): after a short schedule, as in
the CPU demo, the running statistics still remember their initial (0, 1) values and the model in
eval mode is far off the one that was trained. Recomputing them as a plain average over a few
training batches, with the weights fixed, removes that gap; on long schedules it changes little.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from typing import Any

import torch
from torch import nn

__all__ = ["recalibrate_batchnorm"]


@torch.no_grad()
def recalibrate_batchnorm(model: nn.Module, batches: Iterable[Any], forward: Callable[[nn.Module, Any], Any]) -> int:
    """Reset the running statistics of every BatchNorm that ``model.train()`` puts in training mode and
    re-estimate them as the cumulative average over ``batches`` (``forward(model, batch)`` runs the
    model in training mode). Returns the batch count.

    Dropout and other train-time randomness run as in training; weights are not touched.
    """
    was_training = model.training
    model.train()
    # a BatchNorm that stays in eval mode in training (a frozen part, see TwoStageDetector.freeze_rpn)
    # keeps its statistics
    norms = [m for m in model.modules() if isinstance(m, nn.modules.batchnorm._BatchNorm) and m.training]
    saved = [(m, m.momentum) for m in norms]
    for m in norms:
        m.reset_running_stats()
        m.momentum = None  # cumulative moving average: the plain mean over the batches seen
    count = 0
    try:
        for batch in batches:
            forward(model, batch)
            count += 1
    finally:
        for m, momentum in saved:
            m.momentum = momentum
        model.train(was_training)
    if count == 0:
        raise ValueError("batches: expected at least one batch to estimate BatchNorm statistics, got none")
    return count
