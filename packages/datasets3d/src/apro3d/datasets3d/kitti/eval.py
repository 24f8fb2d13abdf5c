"""Command line: the official KITTI metric on a folder of result files.

    python -m apro3d.datasets3d.kitti.eval GT_LABEL_DIR RESULT_DIR [--ids FILE] [--json OUT]
                                           [--classes Car,Pedestrian,Cyclist]

Prints the table OpenPCDet prints (per class and overlap set: bbox / bev / 3d / aos at 11, then at
40 recall positions) and optionally writes the results as JSON: the structure of
:func:`apro3d.datasets3d.kitti.evaluate` with ``loose=True`` (strict values at the top of each
class, the loose set under its ``"loose"`` key).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from collections.abc import Sequence
from pathlib import Path

from .._io import open_temp_beside
from .metric import MIN_OVERLAPS, evaluate

__all__ = ["format_results", "main"]

_ROWS = (("bbox", "bbox AP", 4), ("bev", "bev  AP", 4), ("3d", "3d   AP", 4), ("aos", "aos  AP", 2))


def format_results(results: dict) -> str:
    """The familiar text table for a result of :func:`evaluate` (with or without ``"loose"``)."""
    lines = []
    for cls, res in results.items():
        sets = [("strict", res)] + ([("loose", res["loose"])] if "loose" in res else [])
        for set_name, values in sets:
            overlaps = ", ".join(f"{v:.2f}" for v in MIN_OVERLAPS[set_name][cls])
            for recall, tag in (("R11", "AP"), ("R40", "AP_R40")):
                lines.append(f"{cls} {tag}@{overlaps}:")
                for key, label, digits in _ROWS:
                    row = values[key][recall]
                    if row["easy"] is None:
                        continue  # no orientation in the detections: no aos row, as OpenPCDet
                    lines.append(f"{label}:" + ", ".join(f"{row[lv]:.{digits}f}"
                                                         for lv in ("easy", "moderate", "hard")))
    return "\n".join(lines) + "\n"


def _write_json_atomic(path: Path, data: dict) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = open_temp_beside(path)
    try:
        with os.fdopen(fd, "w") as f:
            json.dump(data, f, indent=2)
            f.write("\n")
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m apro3d.datasets3d.kitti.eval",
        description="Official KITTI 3D object detection metric (AP R11/R40 for bbox, bev, 3d, aos).")
    parser.add_argument("gt_label_dir", type=Path, help="folder of ground-truth <id>.txt label files")
    parser.add_argument("result_dir", type=Path,
                        help="folder of <id>.txt result files (missing or empty: no detections)")
    parser.add_argument("--ids", type=Path, default=None,
                        help="ImageSets-style file of frame ids (default: every label file)")
    parser.add_argument("--json", type=Path, default=None, dest="json_out",
                        help="also write the results to this JSON file")
    parser.add_argument("--classes", default="Car,Pedestrian,Cyclist",
                        help="comma-separated class names (default: Car,Pedestrian,Cyclist)")
    args = parser.parse_args(argv)
    classes = tuple(c.strip() for c in args.classes.split(",") if c.strip())
    try:
        results = evaluate(args.gt_label_dir, args.result_dir, frame_ids=args.ids, classes=classes,
                           loose=True)
    except (ValueError, FileNotFoundError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    sys.stdout.write(format_results(results))
    if args.json_out is not None:
        _write_json_atomic(args.json_out, results)
    return 0


if __name__ == "__main__":
    sys.exit(main())
