"""Command line: nuScenes detection metrics of a submission.

    python -m apro3d.datasets3d.nuscenes.eval GT.json PRED.json [--json OUT]
    python -m apro3d.datasets3d.nuscenes.eval --root DATA --version v1.0-trainval --split val PRED.json

GT.json maps sample tokens to box lists (or is ``{"results", "ego_positions", "bike_racks"}`` as
``ground_truth_from_tables`` writes it); PRED.json is a submission ``{"meta", "results"}`` or a plain
mapping. Prints mAP, the TP errors, NDS and a per-class table; ``--json`` writes the metrics
(``DetectionMetrics.serialize()`` layout) whole.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from .._io import write_text_atomic
from .metric import TP_METRICS, evaluate, evaluate_split, load_json_boxes

_SHORT = {"trans_err": "mATE", "scale_err": "mASE", "orient_err": "mAOE", "vel_err": "mAVE",
          "attr_err": "mAAE"}


def format_metrics(metrics: dict) -> str:
    lines = [f"mAP: {metrics['mean_ap']:.4f}"]
    lines += [f"{_SHORT[m]}: {metrics['tp_errors'][m]:.4f}" for m in TP_METRICS]
    lines.append(f"NDS: {metrics['nd_score']:.4f}")
    lines.append(f"Eval time: {metrics['eval_time']:.1f}s")
    lines.append("")
    lines.append(f"{'Object Class':<22}{'AP':>7}" + "".join(f"{k.split('_')[0]:>8}"
                                                          for k in TP_METRICS))
    for name, ap in metrics["mean_dist_aps"].items():
        errs = metrics["label_tp_errors"][name]
        lines.append(f"{name:<22}{ap:>7.3f}" + "".join(f"{errs[m]:>8.3f}" for m in TP_METRICS))
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m apro3d.datasets3d.nuscenes.eval",
                                     description="nuScenes detection metric (detection_cvpr_2019)")
    parser.add_argument("files", nargs="+", type=Path, help="GT.json PRED.json, or PRED.json with --root")
    parser.add_argument("--root", type=Path, help="dataset root: take the GT from its tables")
    parser.add_argument("--version", default="v1.0-trainval", help="table folder under --root")
    parser.add_argument("--split", default="val", help="official split evaluated with --root")
    parser.add_argument("--json", type=Path, dest="out", help="write the metrics to this JSON file")
    args = parser.parse_args(argv)
    try:
        if args.root is not None:
            if len(args.files) != 1:
                parser.error("with --root give exactly one file: PRED.json")
            metrics = evaluate_split(args.root, args.version, args.split, load_json_boxes(args.files[0]))
        else:
            if len(args.files) != 2:
                parser.error("give GT.json and PRED.json (or --root DATA PRED.json)")
            metrics = evaluate(load_json_boxes(args.files[0]), load_json_boxes(args.files[1]))
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(format_metrics(metrics))
    if args.out is not None:
        write_text_atomic(args.out, json.dumps(metrics, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
