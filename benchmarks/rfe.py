"""CPU cost of the ROI Feature Encoder (KITTI config): pooling, attention, heads.

* test: 1 frame, 100 ROIs, eval mode, no grad;
* train step: 2 frames x 128 sampled ROIs, forward + backward (targets, losses, auxiliary head on).
For every position encoding and both attention types (sequential scheme, 3 sweeps). Memory: the
bytes autograd saves for backward in the train step (the activations a training step must hold).
Synthetic scene: 30 objects per frame, feature-map point counts of a KITTI frame (F1 20k, F3 5k,
F4 2k points). Prints a Markdown table. Usage: python benchmarks/rfe.py [--repeats N] [--threads T]
[--attention vector multihead] [--position-encoding ...]

Rates: the model's multiply-adds (``roi_refiners.flops.rfe_forward_macs``: encode + heads, dense
layout; 2 FLOP each) over the measured time — for the train step 3x the forward's (backward ~ 2x
forward), of the 2 x 128 sampled ROIs — and that as a fraction of this machine's float32 matmul
rate, measured here with a 2048^3 matmul at the same thread count.
"""

from __future__ import annotations

import argparse
import math
import os
import statistics
import time

import torch

from apro3d.box_ops.structures import GroundTruth, PointFeatures, Proposals, RPNOutput
from apro3d.roi_refiners import RoiFeatureEncoder, RoiFeatureEncoderConfig
from apro3d.roi_refiners.flops import rfe_forward_macs

ATTENTIONS = ("vector", "multihead")
ENCODINGS = ("none", "center", "center_and_vertices", "vertices")

N_POINTS = {"x_conv1": 20000, "x_conv3": 5000, "x_conv4": 2000}
CHANNELS = {"x_conv1": 16, "x_conv3": 64, "x_conv4": 64}
STRIDES = {"x_conv1": 1, "x_conv3": 4, "x_conv4": 8}


def scene(batch: int, n_props: int, g: torch.Generator):
    centres = torch.rand(batch, 30, 3, generator=g) * torch.tensor([60.0, 60.0, 0.5]) + torch.tensor(
        [2.0, -30.0, -1.5]
    )
    gt_boxes = torch.cat(
        [
            centres,
            torch.tensor([3.9, 1.6, 1.56]).expand(batch, 30, 3),
            (torch.rand(batch, 30, 1, generator=g) - 0.5) * 2 * math.pi,
        ],
        -1,
    )
    feats = {}
    for name, n in N_POINTS.items():
        xyz, bi = [], []
        for b in range(batch):
            obj = (
                centres[b][torch.randint(0, 30, (n // 2,), generator=g)]
                + torch.randn(n // 2, 3, generator=g) * 1.0
            )
            bg = torch.rand(n - n // 2, 3, generator=g) * torch.tensor([70.0, 80.0, 4.0]) + torch.tensor(
                [0.0, -40.0, -3.0]
            )
            xyz.append(torch.cat([obj, bg]))
            bi.append(torch.full((n,), b, dtype=torch.int64))
        xyz = torch.cat(xyz)
        feats[name] = PointFeatures(
            xyz, torch.randn(xyz.shape[0], CHANNELS[name], generator=g), torch.cat(bi), STRIDES[name]
        )
    pick = torch.randint(0, 30, (batch, n_props), generator=g)
    boxes = torch.gather(gt_boxes, 1, pick.unsqueeze(-1).expand(-1, -1, 7)).clone()
    boxes[..., :3] += torch.randn(batch, n_props, 3, generator=g) * 0.4
    props = Proposals(
        boxes,
        torch.rand(batch, n_props, generator=g),
        torch.zeros(batch, n_props, dtype=torch.int64),
        torch.ones(batch, n_props, dtype=torch.bool),
    )
    gt = GroundTruth(
        gt_boxes, torch.zeros(batch, 30, dtype=torch.int64), torch.ones(batch, 30, dtype=torch.bool)
    )
    return RPNOutput(props, feats), gt


def timed(fn, repeats):
    fn()  # warm-up (numba compile, allocator)
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return statistics.median(times) * 1e3


def bench_test(model, rpn_out, repeats):
    model.eval()
    valid = rpn_out.proposals.valid
    frame, slot = valid.nonzero(as_tuple=True)
    rois = rpn_out.proposals.boxes[frame, slot]
    labels = rpn_out.proposals.labels[frame, slot]
    out = {}
    with torch.no_grad():
        out["pool"] = timed(lambda: model.pool(rpn_out.features, rois, frame, valid.shape[0]), repeats)
        pooled = model.pool(rpn_out.features, rois, frame, valid.shape[0])
        out["attention"] = timed(lambda: model.encode(pooled, rois[:, 3:6], labels), repeats)
        feat = model.encode(pooled, rois[:, 3:6], labels)
        out["heads"] = timed(lambda: model.heads(feat), repeats)
        out["total"] = timed(lambda: model(rpn_out), repeats)
    return out


def bench_train(model, rpn_out, gt, repeats):
    model.train()

    def step():
        model.zero_grad(set_to_none=True)
        res = model(rpn_out, gt)
        sum(res.losses.values()).backward()

    saved = [0]

    def pack(t):
        saved[0] += t.numel() * t.element_size()
        return t

    with torch.autograd.graph.saved_tensors_hooks(pack, lambda t: t):
        res = model(rpn_out, gt)
    mem = saved[0] / 2**20
    del res
    return timed(step, repeats), mem


def matmul_gflops(repeats: int = 5, n: int = 2048) -> float:
    """This machine's float32 matmul rate (GFLOP/s) at the current thread count."""
    a = torch.randn(n, n)
    b = torch.randn(n, n)
    return 2 * n**3 / (timed(lambda: a @ b, repeats) * 1e-3) / 1e9


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    ap.add_argument("--attention", nargs="+", default=list(ATTENTIONS), choices=ATTENTIONS)
    ap.add_argument("--position-encoding", nargs="+", default=list(ENCODINGS), choices=ENCODINGS)
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    g = torch.Generator().manual_seed(0)
    test_out, _ = scene(1, 100, g)
    train_out, train_gt = scene(2, 512, g)
    peak = matmul_gflops()
    print(
        f"torch {torch.__version__}, {torch.get_num_threads()} threads, median of {args.repeats} runs (ms); "
        f"float32 matmul {peak:.0f} GFLOP/s; load average {os.getloadavg()[0]:.1f}\n"
    )
    print(
        "| attention | position encoding | params | test pool | test attention | test heads | test total "
        "(100 ROIs) | test GFLOP/s (of matmul) | train step fwd+bwd (2x128 ROIs) | train GFLOP/s (of matmul) "
        "| train saved activations (MiB) |"
    )
    print("|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    for attention in args.attention:
        for pe in args.position_encoding:
            torch.manual_seed(0)
            cfg = RoiFeatureEncoderConfig(attention=attention, position_encoding=pe)
            model = RoiFeatureEncoder(cfg)
            n_params = sum(p.numel() for n, p in model.named_parameters() if not n.startswith("auxiliary."))
            t = bench_test(model, test_out, args.repeats)
            train_ms, mem = bench_train(model, train_out, train_gt, args.repeats)
            test_rate = 2 * rfe_forward_macs(cfg, 100)["total"] / (t["total"] * 1e-3) / 1e9
            n_train = 2 * cfg.targets.rois_per_frame
            train_rate = 3 * 2 * rfe_forward_macs(cfg, n_train)["total"] / (train_ms * 1e-3) / 1e9
            print(
                f"| {attention} | {pe} | {n_params:,} | {t['pool']:.1f} | {t['attention']:.1f} "
                f"| {t['heads']:.2f} | {t['total']:.1f} | {test_rate:.1f} ({test_rate / peak:.0%}) "
                f"| {train_ms:.0f} | {train_rate:.1f} ({train_rate / peak:.0%}) | {mem:.0f} |",
                flush=True,
            )


if __name__ == "__main__":
    main()
