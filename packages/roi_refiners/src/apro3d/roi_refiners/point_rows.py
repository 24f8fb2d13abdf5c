"""Pooled points as a flat list of distinct rows, and the per-point operators of the Attention Module.

Pooling repeats the points of an ROI cyclically when fewer than M are inside (and an empty ROI's M
points are all zero), so a (R, M) pooled tensor often holds each distinct point several times. Every
per-point computation of the Attention Module gives the same values for copies of one point, and
every reduction over points (softmax over an ROI's points, BatchNorm statistics over all rows) is a
sum, so the module can run on the distinct rows alone, each weighted by its multiplicity: the same
function of the same inputs, with fewer multiply-adds.

:class:`PointRows` holds such rows; :func:`bn_act_linear` is ``Linear(act(BatchNorm(y)))`` with
multiplicity-weighted batch statistics, saving only its input ``y`` for backward (the normalised and
activated tensors are recomputed there); :func:`segment_softmax_sum` is the softmax over each ROI's
rows followed by the weighted sum of values.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor, nn

__all__ = ["PointRows", "dense_rows", "bn_act_linear", "narrow_bn_act_linear", "moments_bn_act_linear",
           "position_mlp", "segment_softmax_sum", "row_moments", "linear_moments", "CHUNK_BYTES"]


@dataclass(frozen=True)
class PointRows:
    """Points of R ROIs as U rows.

    features: (U, C); position: (U, D) or None; roi: (U,) int64 ROI of each row; weight: (U,) float
    multiplicity of each row (None: every row once); num_rois: R; num_dense: number of rows the dense
    (R, M) layout has (= Σ weight); uniform: M when the rows are exactly the dense (R, M) layout in
    order (row r * M + j is point j of ROI r), else None; projection: (d, C) weight applied to the
    features before the attention's own projections (None: ``features`` already have width d).
    """

    features: Tensor
    position: Tensor | None
    roi: Tensor
    weight: Tensor | None
    num_rois: int
    num_dense: int
    uniform: int | None
    projection: Tensor | None = None
    position_tile: int = 1
    position_roi: Tensor | None = None


def dense_rows(points: Tensor, position: Tensor | None, projection: Tensor | None = None) -> PointRows:
    """Every point of ``points`` (R, M, C) a row of its own (position (R, M, D) or None)."""
    r, m, c = points.shape
    return PointRows(
        features=points.reshape(r * m, c),
        position=None if position is None else position.reshape(r * m, position.shape[-1]),
        roi=torch.arange(r, device=points.device).repeat_interleave(m),
        weight=None,
        num_rois=r,
        num_dense=r * m,
        uniform=m,
        projection=projection,
    )


# --------------------------------------------------------------------------------------------------
def _act_forward(pre: Tensor, act: str) -> Tensor:
    return torch.relu_(pre) if act == "relu" else torch.nn.functional.gelu(pre)


def _weighted_mean_var(y: Tensor, weight: Tensor | None, n: int) -> tuple[Tensor, Tensor]:
    """Per-column mean and biased variance of the dense rows (two passes, as BatchNorm)."""
    if weight is None:
        var, mean = torch.var_mean(y, dim=0, correction=0)
        return mean, var
    mean = (weight @ y) / n
    yc = y - mean
    var = (weight @ yc.square_()) / n
    return mean, var


def _act_linear_backward(grad_out: Tensor, w2: Tensor, pre: Tensor, act: str, need_w2: bool):
    """Backward of ``act(pre) @ w2.T``: (d pre, d w2 or None). ``pre`` is overwritten (relu in place)."""
    dg = grad_out @ w2
    if act == "relu":
        dpre = torch.ops.aten.threshold_backward(dg, pre, 0.0)
        g = pre.relu_()
    else:
        dpre = torch.ops.aten.gelu_backward(dg, pre)
        g = torch.nn.functional.gelu(pre)
    del dg
    return dpre, (grad_out.T @ g if need_w2 else None)


class _BatchNormActLinear(torch.autograd.Function):
    """``act(BatchNorm_train(y)) @ w2.T`` with weighted batch statistics; saves y, not its images.

    Every (U, H) pass is written out so that backward reads and writes as few of them as it can:
    BatchNorm in train mode is ``pre = y·s + t`` with per-column s = γ·rstd, t = β - mean·s.
    """

    @staticmethod
    def forward(ctx, y, weight, n, gamma, beta, w2, eps, act):
        mean, var = _weighted_mean_var(y, weight, n)
        rstd = torch.rsqrt(var + eps)
        scale = gamma * rstd
        pre = torch.addcmul(beta - mean * scale, y, scale)
        out = _act_forward(pre, act) @ w2.T
        ctx.save_for_backward(y, weight, mean, rstd, gamma, beta, w2)
        ctx.n, ctx.act = n, act
        ctx.mark_non_differentiable(mean, var)
        return out, mean, var

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad_out, _gm, _gv):
        y, weight, mean, rstd, gamma, beta, w2 = ctx.saved_tensors
        n, act = ctx.n, ctx.act
        scale = gamma * rstd
        pre = torch.addcmul(beta - mean * scale, y, scale)
        dpre, grad_w2 = _act_linear_backward(grad_out, w2, pre, act, ctx.needs_input_grad[5])
        del pre
        grad_beta = dpre.sum(0)
        # Σ dpre·x̂ with x̂ = (y - mean)·rstd, without forming x̂
        grad_gamma = ((dpre * y).sum(0) - mean * grad_beta) * rstd
        grad_y = None
        if ctx.needs_input_grad[0]:
            # dense rows: dy_j = s·(g_j - mean(g) - x̂_j·mean(g·x̂)) with s = γ·rstd; a row standing for
            # w copies receives the sum over its copies (its upstream grad already is that sum):
            # dy = s·dpre - w·(c1 + c2·y), c2 = s·rstd·mean(g·x̂), c1 = s·mean(g) - c2·mean.
            c2 = scale * rstd * (grad_gamma / n)
            c1 = scale * (grad_beta / n) - c2 * mean
            t = torch.addcmul(c1, y, c2)
            if weight is not None:
                t.mul_(weight.unsqueeze(1))
            grad_y = torch.addcmul(t.neg_(), dpre, scale)
        return (
            grad_y,
            None,
            None,
            grad_gamma if ctx.needs_input_grad[3] else None,
            grad_beta if ctx.needs_input_grad[4] else None,
            grad_w2,
            None,
            None,
        )


def bn_act_linear(
    x: Tensor,
    w1: Tensor,
    bn: nn.BatchNorm1d,
    act: str,
    w2: Tensor,
    rows: PointRows,
) -> Tensor:
    """``act(bn(x @ w1.T)) @ w2.T`` over the dense rows that ``rows`` stands for.

    x: (U, C_in); w1: (H, C_in); bn: BatchNorm1d(H); act: ``relu`` or ``gelu``; w2: (C_out, H).
    In training (or without running statistics) the statistics are those of the dense rows, and the
    running statistics are updated as ``nn.BatchNorm1d`` updates them; in eval the BatchNorm is
    folded into ``w1``.
    """
    if not uses_batch_stats(bn):
        return _folded_bn_act_linear(x, w1, bn, act, w2)
    n = _check_batch(rows)
    y = x @ w1.T
    out, mean, var = _BatchNormActLinear.apply(y, rows.weight, n, bn.weight, bn.bias, w2, bn.eps, act)
    update_running_stats(bn, mean, var, n)
    return out


def uses_batch_stats(bn: nn.BatchNorm1d) -> bool:
    """Whether ``bn`` normalises with the batch's statistics (training, or no running statistics)."""
    return bn.training or bn.running_mean is None


def update_running_stats(bn: nn.BatchNorm1d, mean: Tensor, var: Tensor, n: int) -> None:
    """``nn.BatchNorm1d``'s update of its running statistics from a batch of n rows with per-column
    ``mean`` and biased ``var`` (nothing in eval or without running statistics)."""
    if bn.training and bn.track_running_stats:
        with torch.no_grad():
            bn.num_batches_tracked.add_(1)
            f = bn.momentum if bn.momentum is not None else 1.0 / float(bn.num_batches_tracked)
            bn.running_mean.mul_(1.0 - f).add_(mean.detach(), alpha=f)
            bn.running_var.mul_(1.0 - f).add_(var.detach() * (n / (n - 1)), alpha=f)


def _check_batch(rows: PointRows) -> int:
    n = rows.num_dense
    if n <= 1:
        raise ValueError(f"Expected more than 1 value per channel when training, got input size {n}")
    return n


def row_moments(x: Tensor, weight: Tensor | None = None, n: int | None = None) -> tuple[Tensor, Tensor]:
    """Per-column mean (K,) and biased covariance (K, K) of the dense rows that x (U, K) stands for
    (row u ``weight[u]`` times, n = Σ weight; every row once without weight), from the centred rows."""
    n = x.shape[0] if n is None else n
    mean = (x.sum(0) if weight is None else weight @ x) / n
    xc = x - mean
    xw = xc if weight is None else xc * weight.unsqueeze(1)
    return mean, (xw.T @ xc) / n


def linear_moments(w: Tensor, mean_x: Tensor, cov_x: Tensor) -> tuple[Tensor, Tensor]:
    """Mean (H,) and biased variance (H,) of y = x @ w.T from x's mean and covariance:
    ``w mean_x`` and ``diag(w Σ wᵀ)`` (>= 0 up to rounding, clamped)."""
    return w @ mean_x, ((w @ cov_x) * w).sum(1).clamp_min_(0.0)


def _folded_bn_act_linear(x: Tensor, w1: Tensor, bn: nn.BatchNorm1d, act: str, w2: Tensor) -> Tensor:
    """Eval (running statistics): the BatchNorm folded into the first matmul."""
    scale = bn.weight * torch.rsqrt(bn.running_var + bn.eps)
    shift = bn.bias - bn.running_mean * scale
    return _act_forward(torch.addmm(shift, x, (w1 * scale.unsqueeze(1)).T), act) @ w2.T


#: bytes of one chunk's (rows, H) tensors in the moment-based operator: small enough to stay in a CPU
#: core's L2 cache, so that no (U, H) tensor is formed, allocated or streamed through memory
CHUNK_BYTES = 1 << 20


def _chunk_rows(x: Tensor, h: int, chunk: int | None) -> int:
    if chunk is not None:
        if chunk < 1:
            raise ValueError(f"chunk: expected a row count >= 1 (or None), got {chunk}")
        return chunk
    if x.device.type != "cpu":  # one launch per operation on an accelerator
        return max(1, x.shape[0])
    return max(64, CHUNK_BYTES // (x.element_size() * h))


class _MomentsBatchNormActLinear(torch.autograd.Function):
    """``act(BatchNorm_train(x @ w1.T)) @ w2.T`` with the batch statistics of y = x @ w1.T taken from
    x's moments (``mean_x`` (K,), biased covariance ``cov_x`` (K, K), both inputs: their gradients
    flow back through whatever computed them, e.g. :func:`row_moments` over weighted rows), in
    chunks of rows: no (U, H) tensor is formed in forward or backward.

    y is linear in x, so mean_y = w1 mean_x and var_y = diag(w1 Σ_x w1ᵀ); BatchNorm's affine map folds
    into the first matmul, ``pre = x @ (s·w1)ᵀ + (β - mean_y·s)`` with s = γ·rstd. Backward recomputes
    each chunk's ``pre`` and reduces its (chunk, H) products to (H, K) and (H,) sums: with
    P = Σ dpre xᵀ and b = Σ dpre, d s = rowsum(P∘w1) - b·mean_y, and from s, mean_y and var_y the
    gradients of γ, β, w1, mean_x and cov_x. A row's upstream gradient already sums over the dense
    copies it stands for, so the rows' multiplicities enter through the moments alone.
    """

    @staticmethod
    def forward(ctx, x, mean_x, cov_x, w1, gamma, beta, w2, eps, act, chunk):
        mean, var = linear_moments(w1, mean_x, cov_x)
        rstd = torch.rsqrt(var + eps)
        scale = gamma * rstd
        shift = beta - mean * scale
        ws = w1 * scale.unsqueeze(1)
        out = x.new_empty((x.shape[0], w2.shape[0]))
        for a in range(0, x.shape[0], chunk):
            pre = torch.addmm(shift, x[a:a + chunk], ws.T)
            torch.mm(_act_forward(pre, act), w2.T, out=out[a:a + chunk])
        ctx.save_for_backward(x, mean_x, cov_x, w1, gamma, beta, w2)
        ctx.eps, ctx.act, ctx.chunk = eps, act, chunk
        ctx.mark_non_differentiable(mean, var)
        return out, mean, var

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad_out, _gm, _gv):
        x, mean_x, cov_x, w1, gamma, beta, w2 = ctx.saved_tensors
        act, chunk = ctx.act, ctx.chunk
        need = ctx.needs_input_grad
        mean, var = linear_moments(w1, mean_x, cov_x)
        rstd = torch.rsqrt(var + ctx.eps)
        scale = gamma * rstd
        shift = beta - mean * scale
        ws = w1 * scale.unsqueeze(1)
        p_sum = w1.new_zeros(w1.shape)  # Σ dpre xᵀ (H, K)
        b_sum = w1.new_zeros(w1.shape[0])  # Σ dpre (H,)
        grad_w2 = torch.zeros_like(w2) if need[6] else None
        grad_x = torch.empty_like(x) if need[0] else None
        for a in range(0, x.shape[0], chunk):
            xa = x[a:a + chunk]
            pre = torch.addmm(shift, xa, ws.T)
            dpre, gw2 = _act_linear_backward(grad_out[a:a + chunk], w2, pre, act, need[6])
            del pre
            if gw2 is not None:
                grad_w2 += gw2
            b_sum += dpre.sum(0)
            p_sum.addmm_(dpre.T, xa)
            if grad_x is not None:
                torch.mm(dpre, ws, out=grad_x[a:a + chunk])
        d_scale = (p_sum * w1).sum(1) - b_sum * mean  # Σ dpre (y - mean_y)
        d_mean = -scale * b_sum
        d_var = -0.5 * d_scale * scale * rstd * rstd  # ds/dvar = -s / (2 (var + eps))
        grad_w1 = None
        if need[3]:
            grad_w1 = (p_sum * scale.unsqueeze(1) + torch.outer(d_mean, mean_x)
                       + (w1 @ cov_x) * (2.0 * d_var).unsqueeze(1))
        grad_mean_x = w1.T @ d_mean if need[1] else None
        grad_cov = (w1.T * d_var) @ w1 if need[2] else None
        return (grad_x, grad_mean_x, grad_cov, grad_w1, d_scale * rstd if need[4] else None,
                b_sum if need[5] else None, grad_w2, None, None, None)


def moments_bn_act_linear(x: Tensor, moments: tuple[Tensor, Tensor], n: int, w1: Tensor, bn: nn.BatchNorm1d,
                          act: str, w2: Tensor, chunk: int | None = None) -> Tensor:
    """``act(bn(x @ w1.T)) @ w2.T`` for rows x (U, K) whose dense batch (n rows) has the column moments
    ``moments = (mean, biased covariance)`` of :func:`row_moments` (shared by every branch on the same
    x); in training the BatchNorm's statistics come from them and its running statistics are updated
    as ``nn.BatchNorm1d`` updates them, computed ``chunk`` rows at a time (default: a CPU cache's
    worth, all rows on an accelerator; see ``_MomentsBatchNormActLinear``). In eval the BatchNorm is
    folded into ``w1``."""
    if not uses_batch_stats(bn):
        return _folded_bn_act_linear(x, w1, bn, act, w2)
    if n <= 1:
        raise ValueError(f"Expected more than 1 value per channel when training, got input size {n}")
    out, mean, var = _MomentsBatchNormActLinear.apply(
        x, moments[0], moments[1], w1, bn.weight, bn.bias, w2, bn.eps, act, _chunk_rows(x, w1.shape[0], chunk)
    )
    update_running_stats(bn, mean, var, n)
    return out


def narrow_bn_act_linear(x: Tensor, w1: Tensor, bn: nn.BatchNorm1d, act: str, w2: Tensor, rows: PointRows,
                         chunk: int | None = None) -> Tensor:
    """:func:`bn_act_linear` for an input of few columns (x: (U, K), K much smaller than H): the same
    function, with the statistics from x's (K, K) moments over the rows' multiplicities and no (U, H)
    tensor formed (:func:`moments_bn_act_linear`)."""
    if not uses_batch_stats(bn):
        return _folded_bn_act_linear(x, w1, bn, act, w2)
    n = _check_batch(rows)
    return moments_bn_act_linear(x, row_moments(x, rows.weight, n), n, w1, bn, act, w2, chunk)


def position_mlp(mlp: nn.Sequential, rows: PointRows) -> Tensor:
    """ζ of every row: the position MLP ``Linear (no bias), BatchNorm1d, GELU, Linear (no bias)`` on the
    input that ``rows.position`` (with its tile and per-ROI term) stands for. Returns (U, d)."""
    l1, bn, _, l2 = mlp
    w1 = l1.weight
    x, w = rows.position, w1
    if rows.position_tile > 1:  # W·tile(p) = (Σ of W's column blocks)·p
        w = w1.view(w1.shape[0], rows.position_tile, -1).sum(1)
    if rows.position_roi is not None:  # W·(tile(p) + q_roi) = [W_tile, W]·[p, q_roi]
        x = torch.cat([x, rows.position_roi.index_select(0, rows.roi)], 1)
        w = torch.cat([w, w1], 1)
    return narrow_bn_act_linear(x, w, bn, "gelu", l2.weight, rows)


class _SegmentSoftmaxSum(torch.autograd.Function):
    """Softmax over each ROI's rows (weighted by multiplicity) and the weighted sum of the values;
    saves the softmax weights and the values only."""

    @staticmethod
    def forward(ctx, logits, values, roi, weight, r):
        u, h = logits.shape
        # softmax does not depend on the shift; it only keeps exp() finite
        top = logits.new_full((r, h), float("-inf"))
        top.scatter_reduce_(0, roi.unsqueeze(1).expand(u, h), logits, "amax")
        e = (logits - top.index_select(0, roi)).exp_()
        if weight is not None:
            e.mul_(weight.unsqueeze(1))
        den = logits.new_zeros((r, h)).index_add_(0, roi, e)
        s = e.div_(den.index_select(0, roi))
        out = values.new_zeros((r, h, values.shape[-1])).index_add_(0, roi, s.unsqueeze(-1) * values)
        ctx.save_for_backward(s, values, roi, out)
        return out

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad_out):
        s, values, roi, out = ctx.saved_tensors
        g_rows = grad_out.index_select(0, roi)  # (U, H, E)
        grad_values = s.unsqueeze(-1) * g_rows if ctx.needs_input_grad[1] else None
        grad_logits = None
        if ctx.needs_input_grad[0]:
            # d out / d logit_i = s_i (v_i - out): Σ_E g·v per row minus Σ_E g·out per ROI
            per_roi = (grad_out * out).sum(-1)
            grad_logits = (g_rows.mul_(values).sum(-1) - per_roi.index_select(0, roi)).mul_(s)
        return grad_logits, grad_values, None, None, None


def segment_softmax_sum(logits: Tensor, values: Tensor, rows: PointRows) -> Tensor:
    """Per ROI and column, ``Σ_j softmax_j(logits) · values_j`` over the ROI's dense points.

    logits: (U, H); values: (U, H, E) (column h of the logits weighs the E values of group h).
    Returns (R, H, E).
    """
    u, h = logits.shape
    r = rows.num_rois
    if rows.uniform is not None:
        m = rows.uniform
        s = torch.softmax(logits.view(r, m, h), dim=1)
        return (s.unsqueeze(-1) * values.view(r, m, h, -1)).sum(1)
    return _SegmentSoftmaxSum.apply(logits, values, rows.roi, rows.weight, r)
