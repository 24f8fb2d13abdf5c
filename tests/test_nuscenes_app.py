"""The nuScenes recipe: the official model's exact size, its checkpoint layout, and the whole
train -> predict -> submission -> metric path on a small synthetic nuScenes-layout dataset."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from apro3d.app.cli import main
from apro3d.app.convert import convert_state_dict
from apro3d.app.experiment import build_model, load_config

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / "configs" / "nuscenes" / "apro3d.yaml"


def test_official_parameter_count_and_checkpoint_layout(reference_dir):
    import re

    cfg = load_config(CONFIG)
    model = build_model(cfg.model)
    assert sum(p.numel() for p in model.parameters()) == 9_210_299
    state = {}
    for line in (reference_dir / "official_apro3d_nuscenes_state_dict_shapes.txt").read_text().splitlines():
        if line and not line.startswith("#"):
            key, shape = line.split("\t")
            dims = [int(d) for d in re.findall(r"\d+", shape)]
            state[key] = torch.zeros(dims) if dims else torch.tensor(0)
    model.load_state_dict(convert_state_dict("apro3d-official", state, cfg), strict=True)


@pytest.mark.slow
def test_train_and_evaluate_on_synthetic_nuscenes(tmp_path):
    from apro3d.datasets3d.nuscenes.synthetic import generate_nuscenes

    root = tmp_path / "nusc"
    generate_nuscenes(root, scenes=2, keyframes=2, sweeps_between=2, seed=3)
    # a CPU-sized variant of the recipe: smaller range and grid, few ROIs; the structure is unchanged
    small = ["data.nuscenes.version=v1.0-mini", "data.train_split=mini_train", "data.val_split=mini_val",
             "data.nuscenes.sweeps=3", f"data.root={root}",
             "model.rpn.voxelizer.point_cloud_range=[-25.6, -25.6, -5.0, 25.6, 25.6, 3.0]",
             "model.rpn.voxelizer.voxel_size=[0.2, 0.2, 0.2]", "model.refiner.targets.rois_per_frame=16",
             "train.batch_size=1", "train.epochs=1", "train.progress=false"]
    args = [x for s in small for x in ("--set", s)]
    out = tmp_path / "run"
    assert main(["train", str(CONFIG), "--out", str(out), *args]) == 0
    assert main(["eval", "--checkpoint", str(out / "last.pt"), "--out", str(tmp_path / "ev"),
                 "--save-json", str(tmp_path / "m.json")]) == 0
    metrics = json.loads((tmp_path / "m.json").read_text())
    submission_file = tmp_path / "ev" / "final" / "results_nusc.json"
    submission = json.loads(submission_file.read_text())
    assert set(submission) == {"meta", "results"} and len(submission["results"]) == 2

    from apro3d.datasets3d.nuscenes.ground_truth import ground_truth_from_tables
    from apro3d.datasets3d.nuscenes.metric import evaluate_split, load_json_boxes
    from apro3d.datasets3d.nuscenes.splits import split_scenes
    from apro3d.datasets3d.nuscenes.tables import NuScenesTables

    # the saved metrics are the metric of the submission eval wrote, re-read from its file
    again = evaluate_split(root, "v1.0-mini", "mini_val", load_json_boxes(submission_file))
    for key in ("mean_ap", "nd_score", "mean_dist_aps", "tp_errors"):
        assert json.dumps(again[key], sort_keys=True) == json.dumps(metrics[key], sort_keys=True), key
    # and the same metric, on the same split, gives a perfect submission (the ground truth) AP 1
    tables = NuScenesTables(root, "v1.0-mini")
    gt = ground_truth_from_tables(tables, tables.samples_in_scenes(split_scenes("mini_val")))
    # (GT boxes without LiDAR points are not scored by the metric, so a prediction there would be an FP)
    perfect = {token: [dict(b, detection_score=1.0) for b in boxes if b.get("num_pts", 1) > 0]
               for token, boxes in gt["results"].items()}
    present = {b["detection_name"] for boxes in perfect.values() for b in boxes}
    assert present
    scored = evaluate_split(root, "v1.0-mini", "mini_val", {"results": perfect})
    for name in present:
        assert scored["mean_dist_aps"][name] == pytest.approx(1.0, abs=1e-9), name
    assert all(metrics["mean_dist_aps"][name] <= scored["mean_dist_aps"][name] for name in present)
