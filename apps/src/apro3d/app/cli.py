"""``apro3d`` — the command line: demo, train, ablate, eval, predict, visualize, convert.

Every user error (missing folder, unknown config key, wrong checkpoint, malformed points file) ends
in one line ``apro3d: error: ...`` on stderr and exit status 2. ``train`` and ``ablate`` stopped by
SIGTERM write their checkpoint and exit with 143 (128 + 15); Ctrl-C exits with 130.
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys
from collections.abc import Sequence
from pathlib import Path

__all__ = ["main"]


class UserError(Exception):
    pass


def _write_json(path: Path, data) -> None:
    from ._io import write_text_atomic

    write_text_atomic(path, json.dumps(data, indent=2))


# --------------------------------------------------------------------------------------------------
def cmd_train(args) -> int:
    from .experiment import load_config
    from .trainer import TERMINATED_EXIT_CODE
    from .training import train

    cfg = load_config(args.config, args.set)
    out = Path(args.out or Path("out") / Path(args.config).stem)
    summary = train(cfg, out, resume=args.resume, overwrite=args.overwrite)
    if summary["terminated"]:
        print(f"apro3d: terminated (SIGTERM) after step {summary['global_step']}; checkpoint {out / 'last.pt'}; "
              f"continue with --resume", file=sys.stderr)
        return TERMINATED_EXIT_CODE
    print(f"trained {summary['global_step']} steps in {summary['seconds']:.0f} s; "
          f"checkpoint {out / 'last.pt'}, log {out / 'train_log.jsonl'}")
    return 0


def cmd_eval(args) -> int:
    from .detector import Detector
    from .evaluation import evaluate_split, format_table
    from .experiment import load_config

    detector = Detector.from_checkpoint(args.checkpoint)
    if args.config:
        cfg = load_config(args.config, args.set)
        if cfg.model != detector.config.model:
            raise UserError(f"{args.config}: its model section differs from the checkpoint's; "
                            f"evaluate with the config the checkpoint was trained with")
        detector.config = cfg
    split = args.split or detector.config.data.val_split
    out = Path(args.out or Path(args.checkpoint).parent / f"eval_{split}")
    results = evaluate_split(detector, split, out, stages=("final",))
    print(format_table(results))
    if args.save_json:
        _write_json(Path(args.save_json), results["final"])
        print(f"metrics written to {args.save_json}")
    print(f"result files in {out / 'final'}")
    return 0


def cmd_diagnose(args) -> int:
    from ._io import write_text_atomic
    from .detector import Detector
    from .diagnose import diagnose_refiner, format_diagnosis

    detector = Detector.from_checkpoint(args.checkpoint)
    split = args.split or detector.config.data.val_split
    out = Path(args.out or Path(args.checkpoint).parent / f"diagnose_{split}")
    result = diagnose_refiner(detector, split, out)
    text = format_diagnosis(result)
    write_text_atomic(out / "diagnosis.md", text)
    _write_json(out / "diagnosis.json", result)
    print(text)
    print(f"written: {out / 'diagnosis.md'}, {out / 'diagnosis.json'}; result files under {out}")
    return 0


def _output_folder(value: str | None, default: str) -> Path:
    out = Path(value or default)
    for parent in (out, *out.parents):
        if parent.exists() and not parent.is_dir():
            raise UserError(f"--out: expected a folder (new or existing), got {out}"
                            + (" which is an existing file" if parent == out else f" under the file {parent}"))
    return out


def cmd_predict(args) -> int:
    import numpy as np

    from .detector import Detector
    from .point_files import read_point_file

    out = _output_folder(args.out, "out/predict")
    detector = Detector.from_checkpoint(args.checkpoint)
    rpn = detector.config.model.rpn
    point_format = args.point_format or ("nuscenes" if detector.config.data.kind == "nuscenes" else "kitti")
    points = read_point_file(args.points, point_format, rpn.num_point_features, rpn.point_cloud_range)
    calib = None
    if args.calib:
        from apro3d.datasets3d.kitti.calibration import Calibration

        calib = Calibration.from_file(args.calib)
        shape = tuple(args.image_shape)
        points = points[calib.fov_mask(points, shape)]
    dets = detector.predict(points)
    out.mkdir(parents=True, exist_ok=True)
    stem = Path(args.points).stem.removesuffix(".pcd")
    _write_json(out / f"{stem}.json", {"frame": stem, "detections": dets.to_json()})
    written = [out / f"{stem}.json"]
    if calib is not None:
        from apro3d.datasets3d.kitti.writer import write_results

        written.append(write_results(out, stem, dets.boxes, dets.scores, dets.names, calib, tuple(args.image_shape)))
    if args.render:
        from .render import render_bev, render_glb

        pcr = detector.config.model.rpn.point_cloud_range
        written.append(render_bev(out / f"{stem}_bev.png", points, pred_boxes=dets.boxes, pred_scores=dets.scores,
                                  extent=(pcr[0], pcr[1], pcr[3], pcr[4])))
        written.append(render_glb(out / f"{stem}.glb", points, pred_boxes=dets.boxes))
    names, counts = np.unique(dets.names, return_counts=True)
    summary = ", ".join(f"{n}: {c}" for n, c in zip(names, counts, strict=True)) or "none"
    print(f"{len(dets)} detections ({summary})")
    for w in written:
        print(f"  {w}")
    return 0


def cmd_convert(args) -> int:
    import warnings

    from .convert import convert_checkpoint

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", UserWarning)
        try:
            out = convert_checkpoint(args.source, Path(args.checkpoint), Path(args.output), config=args.config,
                                     trust_pickle=args.trust_pickle)
        finally:
            for w in caught:
                print(f"apro3d: warning: {w.message}", file=sys.stderr)
    print(f"converted checkpoint written to {out}")
    return 0


def cmd_visualize(args) -> int:
    from .attention_figure import render_attention

    paths = render_attention(Path(args.checkpoint), args.frame, Path(args.out or "out/attention"),
                             split=args.split, num_rois=args.rois, channels=args.channels)
    for p in paths:
        print(f"  {p}")
    return 0


def cmd_ablate(args) -> int:
    from .ablation import run_experiment
    from .ablation_report import format_markdown

    out = Path(args.out or Path("out") / "ablation" / args.dataset)
    if args.protocol == "converged":
        from .ablation_converged import run_converged

        if args.epochs is not None or args.budget_minutes is not None:
            raise ValueError("--protocol converged: the budget comes from the learning curves; "
                             "drop --epochs / --budget-minutes")
        if not args.curve_steps:
            raise ValueError("--protocol converged: expected --curve-steps (the curves' budgets, e.g. "
                             "600 1200 2400 4800 9600), got none")
        report = run_converged(args.experiment, curve_steps=args.curve_steps, curve_seeds=args.curve_seeds,
                               seeds=args.seeds, dataset=args.dataset, root=args.root, out=out,
                               resume=args.resume, overrides=args.set, bn_batches=args.bn_batches)
    else:
        if args.curve_steps or args.curve_seeds != [0, 1]:
            raise ValueError("--curve-steps / --curve-seeds: only with --protocol converged")
        report = run_experiment(args.experiment, dataset=args.dataset, root=args.root,
                                budget_minutes=args.budget_minutes, epochs=args.epochs, seeds=args.seeds,
                                out=out, resume=args.resume, overrides=args.set, bn_batches=args.bn_batches)
    if report is not None:  # rank 0 (or the only process)
        print(format_markdown(report))
        folder = out / args.experiment
        print(f"report: {folder / 'report.md'}, {folder / 'report.json'}, {folder / 'report.png'}; "
              f"runs under {folder}")
        failed = sum(len(r["failed"]) for r in report["rows"])
        if failed:
            print(f"apro3d: {failed} run(s) failed; see error.json in their folders", file=sys.stderr)
            return 1
    return 0


def cmd_curves(args) -> int:
    from .learning_curves import format_curves_markdown, run_curves

    configs: dict[str, Path] = {}
    for value in args.configs:
        path = Path(value)
        if path.stem in configs:
            raise UserError(f"configs: two configs share the name {path.stem!r} ({configs[path.stem]}, {path}); "
                            "a curve is named by its file's stem")
        configs[path.stem] = path
    command = "apro3d curves " + " ".join(shlex.quote(a) for a in (args.argv or []))
    out = Path(args.out)
    report = run_curves(configs, args.steps, seeds=args.seeds, out=out, resume=args.resume, root=args.root,
                        overrides=args.set, bn_batches=args.bn_batches, command=command)
    print(format_curves_markdown(report))
    print(f"report: {out / 'curves.md'}, {out / 'curves.json'}, {out / 'curves.png'}; runs under {out}")
    failed = sum(r["status"] == "failed" for c in report["curves"] for r in c["runs"])
    if failed:
        print(f"apro3d: {failed} run(s) failed; see error.json in their folders", file=sys.stderr)
        return 1
    return 0


def cmd_demo(args) -> int:
    from .demo import run_demo

    run_demo(Path(args.out), args.steps, minutes=args.minutes)
    return 0


# --------------------------------------------------------------------------------------------------
def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="apro3d", description="APRO3D-Net: train, evaluate and run "
                                     "two-stage 3D object detectors on LiDAR point clouds.")
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("demo", help="train SECOND + RFE on the synthetic world for a fixed number of seeded "
                       "steps, evaluate, draw")
    p.add_argument("--out", default="out/demo", help="output folder (default: out/demo)")
    length = p.add_mutually_exclusive_group()
    length.add_argument("--steps", type=int, default=None,
                        help="training steps: the same result on every machine (default: the demo's "
                        "DEMO_STEPS, printed when it starts)")
    length.add_argument("--minutes", type=float, default=None,
                        help="instead of --steps, a wall-clock training budget (the result then depends on "
                        "the machine's speed)")
    p.set_defaults(func=cmd_demo)

    from .ablation import DATASETS, EXPERIMENTS

    p = sub.add_parser("ablate", help="an ablation experiment: a grid of configs/ablation/ runs over seeds, one table",
                       description="Train and evaluate every method of an ablation experiment "
                       "(configs/ablation/DATASET/EXPERIMENT/*.yaml) with the same budget over several seeds; "
                       "write OUT/EXPERIMENT/report.{md,json,png}. Works under torchrun like train.")
    p.add_argument("experiment", choices=list(EXPERIMENTS))
    p.add_argument("--dataset", choices=list(DATASETS), default="synthetic")
    p.add_argument("--root", help="dataset folder (sets data.root of every run)")
    budget = p.add_mutually_exclusive_group()
    budget.add_argument("--budget-minutes", type=float, help="wall-clock training minutes per run")
    budget.add_argument("--epochs", type=int, help="training epochs per run")
    p.add_argument("--protocol", choices=["fixed", "converged"], default="fixed",
                   help="fixed: every run the recipe's schedule (or --epochs / --budget-minutes); converged: "
                   "learning curves of every row first (--curve-steps, --curve-seeds), then every row at the "
                   "budget from which the slowest row's Car 3D curve is flat (the paper's protocol)")
    p.add_argument("--curve-steps", type=int, nargs="+", default=None,
                   help="converged protocol: the curves' budgets in steps (three at least)")
    p.add_argument("--curve-seeds", type=int, nargs="+", default=[0, 1],
                   help="converged protocol: the curves' seeds (default: 0 1)")
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2], help="train.seed of the runs (default: 0 1 2)")
    p.add_argument("--out", help="output folder (default: out/ablation/DATASET)")
    p.add_argument("--resume", action="store_true", help="skip finished runs, continue interrupted ones, "
                   "retry failed ones")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override a config key in every run")
    p.add_argument("--bn-batches", type=int, default=16,
                   help="training batches to re-estimate BatchNorm statistics on before evaluation (0: off)")
    p.set_defaults(func=cmd_ablate)

    p = sub.add_parser("curves", help="learning curves: AP against the training budget, a whole schedule per point",
                       description="Train every config for each budget of --steps (a whole one-cycle schedule of "
                       "that many steps, from scratch) and seed, score each on val; write OUT/curves.{md,json,png}.")
    p.add_argument("configs", nargs="+", help="config files (a curve is named by the file's stem)")
    p.add_argument("--steps", type=int, nargs="+", required=True, help="the budgets, in optimiser steps")
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1], help="train.seed of the runs (default: 0 1)")
    p.add_argument("--out", default="out/curves", help="output folder (default: out/curves)")
    p.add_argument("--resume", action="store_true", help="skip finished runs, continue interrupted ones, "
                   "retry failed ones")
    p.add_argument("--root", help="dataset folder (sets data.root of every run)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override a config key in every run")
    p.add_argument("--bn-batches", type=int, default=24,
                   help="training batches to re-estimate BatchNorm statistics on before scoring (0: off)")
    p.set_defaults(func=cmd_curves)

    p = sub.add_parser("train", help="train a config (works under torchrun for several GPUs/nodes)")
    p.add_argument("config")
    p.add_argument("--out")
    again = p.add_mutually_exclusive_group()
    again.add_argument("--resume", action="store_true", help="continue from OUT/last.pt")
    again.add_argument("--overwrite", action="store_true", help="OUT holds a previous run: delete its checkpoints, "
                       "log and config first (other files stay)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a config key")
    p.set_defaults(func=cmd_train)

    p = sub.add_parser("eval", help="evaluate a checkpoint on a split with the KITTI metric")
    p.add_argument("config", nargs="?", help="optional config (defaults to the checkpoint's own)")
    p.add_argument("--checkpoint", required=True)
    p.add_argument("--split", help="default: the config's data.val_split")
    p.add_argument("--out")
    p.add_argument("--save-json")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    p.set_defaults(func=cmd_eval)

    p = sub.add_parser("diagnose", help="a two-stage checkpoint: its refiner's boxes against its scores",
                       description="Score the four combinations of {RPN proposals, refined boxes} x {RPN scores, "
                       "refined scores} through the refiner's post-processing with the KITTI metric, and compare "
                       "the proposals' 3D IoU before and after refinement: is a refiner's gain (or loss) in its "
                       "boxes or in its scores? Writes OUT/diagnosis.{md,json} and the result files.")
    p.add_argument("--checkpoint", required=True)
    p.add_argument("--split", help="default: the checkpoint config's data.val_split")
    p.add_argument("--out", help="default: diagnose_SPLIT beside the checkpoint")
    p.set_defaults(func=cmd_diagnose)

    p = sub.add_parser("predict", help="detect objects in one point-cloud file (.bin float32)",
                       description="Detect objects in one raw LiDAR scan. The file is checked against "
                       "--point-format (record size, finite values, intensity range, share of points in the "
                       "model's point-cloud range) and refused when it does not look like one.")
    p.add_argument("--checkpoint", required=True)
    p.add_argument("points")
    p.add_argument("--calib", help="KITTI calib file: FOV crop and KITTI result lines")
    p.add_argument("--image-shape", type=int, nargs=2, default=(375, 1242), metavar=("H", "W"))
    p.add_argument("--point-format", choices=["kitti", "nuscenes"],
                   help="layout of the points file: kitti = float32 x, y, z, intensity in [0, 1]; nuscenes = "
                   "float32 x, y, z, intensity in [0, 255], ring (.pcd.bin). Default: that of the model's "
                   "training data")
    p.add_argument("--out", help="output folder (default: out/predict)")
    p.add_argument("--render", action="store_true", help="also write a BEV PNG and a .glb scene")
    p.set_defaults(func=cmd_predict)

    p = sub.add_parser("visualize", help="figures; 'attention': the paper's Fig. 4")
    p.add_argument("what", choices=["attention"])
    p.add_argument("--checkpoint", required=True)
    p.add_argument("--frame", required=True, help="frame id of the config's val split (e.g. 000123)")
    p.add_argument("--split", default="val")
    p.add_argument("--rois", type=int, default=4)
    p.add_argument("--channels", type=int, nargs="+", default=[0, 1, 2])
    p.add_argument("--out")
    p.set_defaults(func=cmd_visualize)

    p = sub.add_parser("convert", help="convert an official / OpenPCDet checkpoint")
    p.add_argument("--from", dest="source", required=True, choices=["apro3d-official", "openpcdet"])
    p.add_argument("--config", required=True, help="the apro3d config describing the model")
    p.add_argument("checkpoint")
    p.add_argument("output")
    p.add_argument("--trust-pickle", action="store_true",
                   help="allow a full unpickle of CHECKPOINT when it holds more than tensors and plain data "
                   "(it can run code from the file: only for files from a source you trust)")
    p.set_defaults(func=cmd_convert)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    args = build_parser().parse_args(argv)
    args.argv = argv[1:]  # after the command's name: what `curves` records in its report
    from .checkpoint import CheckpointError
    from .config import ConfigError
    from .trainer import TERMINATED_EXIT_CODE, TrainingTerminated

    try:
        return args.func(args)
    except (UserError, ConfigError, CheckpointError, ValueError, FileNotFoundError, FileExistsError,
            NotADirectoryError) as exc:
        message = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        print(f"apro3d: error: {message}", file=sys.stderr)
        return 2
    except TrainingTerminated as exc:
        print(f"apro3d: terminated (SIGTERM){f': {exc}' if str(exc) else ''}; continue with --resume",
              file=sys.stderr)
        return TERMINATED_EXIT_CODE
    except KeyboardInterrupt:
        print("apro3d: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
