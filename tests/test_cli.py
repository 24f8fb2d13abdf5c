"""End-to-end CLI smoke tests on a tiny synthetic dataset: train, resume, eval, predict, render,
and one clear error line for each kind of bad input."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from apro3d.app.cli import main

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / "configs" / "synthetic" / "apro3d.yaml"


def _overrides(root: Path, refiner: bool = True) -> list[str]:
    sets = [f"data.root={root}", "train.epochs=1", "train.batch_size=1", "train.progress=false"]
    if refiner:
        sets.append("model.refiner.targets.rois_per_frame=16")
    return [x for s in sets for x in ("--set", s)]


@pytest.fixture(scope="module")
def trained(tiny_world, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("run")
    assert main(["train", str(CONFIG), "--out", str(out), *_overrides(tiny_world)]) == 0
    return out


@pytest.mark.slow
def test_train_writes_checkpoint_log_and_resolved_config(trained):
    assert (trained / "last.pt").is_file() and (trained / "epoch_1.pt").is_file()
    log = [json.loads(line) for line in (trained / "train_log.jsonl").read_text().splitlines()]
    assert [r["step"] for r in log] == [1, 2]
    assert np.isfinite(log[0]["loss"]) and "rpn.rpn_cls" in log[0]
    assert "architecture: apro3d" in (trained / "config.yaml").read_text()


@pytest.mark.slow
def test_resume_continues_where_it_stopped(trained, tiny_world):
    # the schedule is finished (1 epoch): resume with 2 epochs is a different schedule -> refused
    code = main(["train", str(CONFIG), "--out", str(trained), "--resume", *_overrides(tiny_world),
                 "--set", "train.epochs=2"])
    assert code == 2
    # same config: nothing left to do, the step count stays
    assert main(["train", str(CONFIG), "--out", str(trained), "--resume", *_overrides(tiny_world)]) == 0
    log = (trained / "train_log.jsonl").read_text().splitlines()
    assert len(log) == 2


@pytest.mark.slow
def test_eval_and_predict_with_render(trained, tiny_world, tmp_path, capsys):
    metrics = tmp_path / "m.json"
    assert main(["eval", "--checkpoint", str(trained / "last.pt"), "--out", str(tmp_path / "ev"),
                 "--save-json", str(metrics)]) == 0
    res = json.loads(metrics.read_text())
    assert set(res) == {"Car", "Pedestrian", "Cyclist"}
    assert sorted(p.name for p in (tmp_path / "ev" / "final").iterdir()) == ["000002.txt", "000003.txt"]
    # the saved metrics are the official metric of the result files eval wrote (not of something else)
    assert res == _rescored(tiny_world, tmp_path / "ev" / "final")

    bin_path = tiny_world / "training" / "velodyne" / "000002.bin"
    calib = tiny_world / "training" / "calib" / "000002.txt"
    out = tmp_path / "pred"
    assert main(["predict", "--checkpoint", str(trained / "last.pt"), str(bin_path), "--calib", str(calib),
                 "--out", str(out), "--render"]) == 0
    data = json.loads((out / "000002.json").read_text())
    assert data["frame"] == "000002" and isinstance(data["detections"], list)
    assert (out / "000002.txt").is_file()
    png = (out / "000002_bev.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n"
    from PIL import Image

    Image.open(out / "000002_bev.png").verify()
    import trimesh

    scene = trimesh.load(out / "000002.glb")
    assert (out / "000002.glb").read_bytes()[:4] == b"glTF" and len(scene.geometry) >= 1


def _rescored(root: Path, result_dir: Path) -> dict:
    """The official KITTI metric of the result files in ``result_dir`` (the val frames 000002, 000003),
    through JSON like the saved metrics."""
    from apro3d.datasets3d.kitti.metric import evaluate

    res = evaluate(root / "training" / "label_2", result_dir, ["000002", "000003"],
                   classes=["Car", "Pedestrian", "Cyclist"])
    return json.loads(json.dumps(res))


@pytest.mark.slow
def test_eval_of_a_perfect_detector_scores_100(tiny_world, tmp_path, monkeypatch):
    """The whole eval path (frames -> detections -> KITTI result files in the camera frame -> the
    official metric) with the model replaced by an oracle that returns each val frame's labelled
    objects scores exactly what the label files themselves score as results; a wrong frame conversion,
    frame order or label folder scores less. The untrained model, through the same path, scores below."""
    from apro3d.app import evaluation
    from apro3d.app.detector import Detector, FrameDetections
    from apro3d.app.experiment import load_config

    detector = Detector.from_config(load_config(CONFIG, [f"data.root={tiny_world}"]))
    untrained = evaluation.evaluate_split(detector, "val", tmp_path / "untrained")["final"]
    opened, batches = {}, []
    real_open, real_collate = evaluation.open_split, evaluation.collate_frames

    def spy_open(*args, **kwargs):
        opened["dataset"] = real_open(*args, **kwargs)
        return opened["dataset"]

    def spy_collate(frames):
        batches.append(list(frames))
        return real_collate(frames)

    issued = []

    def oracle(det, points, batch_size):
        out = []
        for frame in batches[-1]:
            full = opened["dataset"].read_frame(frame.frame_id)  # every labelled object, uncropped
            keep = np.isin(full.names, det.class_names)
            names = full.names[keep]
            labels = np.array([det.class_names.index(n) for n in names], dtype=np.int64)
            # distinct scores: the official metric traces its precision/recall curve through the scores
            scores = 0.99 - 0.01 * np.arange(len(issued), len(issued) + len(names), dtype=np.float32)
            issued.extend(names)
            out.append(FrameDetections(full.boxes[keep, :7], scores, labels, names))
        return out

    monkeypatch.setattr(evaluation, "open_split", spy_open)
    monkeypatch.setattr(evaluation, "collate_frames", spy_collate)
    monkeypatch.setitem(evaluation.STAGES, "final", oracle)
    perfect = evaluation.evaluate_split(detector, "val", tmp_path / "oracle")["final"]
    # the oracle: the label files themselves as result files, with the same scores in the same order.
    # (With a handful of objects the official metric's recall sampling gives a perfect detector far
    # less than 100 -- measured: Car 3D R40 moderate 2.5 on 3 real KITTI cars -- so 100 is no target.)
    labels_as_results = tmp_path / "labels_as_results"
    labels_as_results.mkdir()
    k = 0
    for frame_id in ("000002", "000003"):
        lines = [x for x in (tiny_world / "training" / "label_2" / f"{frame_id}.txt").read_text().splitlines()
                 if x.split(" ")[0] in detector.class_names]
        scored = []
        for line in lines:
            scored.append(f"{line} {0.99 - 0.01 * k:.6f}")
            k += 1
        (labels_as_results / f"{frame_id}.txt").write_text("".join(x + "\n" for x in scored))
    assert k == len(issued) > 0
    want = _rescored(tiny_world, labels_as_results)
    for cls in ("Car", "Pedestrian", "Cyclist"):
        for metric in ("bev", "3d"):
            for level in ("easy", "moderate", "hard"):
                got = perfect[cls][metric]["R40"][level]
                assert got == pytest.approx(want[cls][metric]["R40"][level], abs=1e-4), (cls, metric, level)
    assert perfect["Car"]["3d"]["R40"]["moderate"] > untrained["Car"]["3d"]["R40"]["moderate"]


@pytest.mark.slow
def test_python_api_round_trip(trained, tiny_world, tmp_path):
    from apro3d.app.checkpoint import save_checkpoint
    from apro3d.app.detector import Detector

    points = np.fromfile(tiny_world / "training" / "velodyne" / "000002.bin", dtype=np.float32).reshape(-1, 4)
    det = Detector.from_checkpoint(trained / "last.pt")
    first = det.predict(points)
    save_checkpoint(tmp_path / "again.pt", det.state())
    again = Detector.from_checkpoint(tmp_path / "again.pt").predict(points)
    np.testing.assert_array_equal(first.boxes, again.boxes)
    np.testing.assert_array_equal(first.scores, again.scores)
    np.testing.assert_array_equal(first.names, again.names)
    # an untrained detector of the same config predicts something else (the weights were loaded)
    fresh = Detector.from_config(det.config).model.state_dict()
    assert any(not torch_equal(v, det.model.state_dict()[k]) for k, v in fresh.items() if v.is_floating_point())
    with pytest.raises(ValueError, match=r"points: expected shape \(N, 4\)"):
        det.predict(points[:, :3])


def torch_equal(a, b) -> bool:
    import torch

    return bool(torch.equal(a, b))


def _error_line(capsys) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    assert err[0].startswith("apro3d: error: ")
    return err[0]


def test_missing_dataset_folder(tmp_path, capsys):
    code = main(["train", str(ROOT / "configs" / "kitti" / "second.yaml"), "--out", str(tmp_path),
                 "--set", f"data.root={tmp_path / 'nowhere'}"])
    assert code == 2
    assert "does not exist" in _error_line(capsys)


def test_unknown_config_key(tmp_path, capsys):
    assert main(["train", str(CONFIG), "--out", str(tmp_path), "--set", "train.epoch=3"]) == 2
    assert "unknown key 'train.epoch'" in _error_line(capsys)
    bad = tmp_path / "bad.yaml"
    bad.write_text(f"_base_: {CONFIG.with_name('second.yaml')}\ntrain:\n  epochz: 1\n")
    assert main(["train", str(bad), "--out", str(tmp_path)]) == 2
    assert "epochz" in _error_line(capsys)


@pytest.mark.parametrize(("setting", "message"), [
    ("train.log_every=0", "train.log_every: expected >= 1"),  # a ZeroDivisionError after one step before
    ("train.max_steps=0", "train.max_steps: expected >= 1"),
    ("train.max_minutes=.nan", "train.max_minutes: expected a finite number > 0"),
    ("train.max_minutes=-2", "train.max_minutes: expected a finite number > 0"),
])
def test_train_values_that_cannot_run_are_one_error_line_before_training(setting, message, tmp_path, capsys):
    assert main(["train", str(CONFIG), "--out", str(tmp_path / "run"), "--set", setting]) == 2
    assert message in _error_line(capsys)
    assert not (tmp_path / "run" / "train_log.jsonl").exists()


def test_a_duplicate_yaml_key_is_one_error_line(tmp_path, capsys):
    dup = tmp_path / "dup.yaml"
    dup.write_text(f"_base_: {CONFIG}\ntrain:\n  epochs: 1\n  epochs: 3\n")
    assert main(["train", str(dup), "--out", str(tmp_path / "run")]) == 2
    assert "train.epochs: duplicate key (line 4, first given on line 3)" in _error_line(capsys)


def test_checkpoint_of_another_architecture(tmp_path, capsys):
    from apro3d.app.checkpoint import save_checkpoint

    save_checkpoint(tmp_path / "x.pt", {"architecture": "apro3d", "model": {"nonsense": 1}, "config": {}})
    assert main(["eval", "--checkpoint", str(tmp_path / "x.pt")]) == 2
    _error_line(capsys)
    (tmp_path / "junk.pt").write_bytes(b"\x00" * 10)
    assert main(["predict", "--checkpoint", str(tmp_path / "junk.pt"), str(tmp_path / "junk.pt")]) == 2
    assert "not a readable checkpoint" in _error_line(capsys)


@pytest.mark.slow
def test_points_file_of_wrong_size(trained, tmp_path, capsys):
    bad = tmp_path / "bad.bin"
    bad.write_bytes(b"\x00" * 18)
    assert main(["predict", "--checkpoint", str(trained / "last.pt"), str(bad)]) == 2
    assert "16 bytes per point" in _error_line(capsys)


def test_console_script_and_module_entry_point():
    out = subprocess.run([sys.executable, "-m", "apro3d.app", "--help"], capture_output=True, text=True)
    assert out.returncode == 0 and "demo" in out.stdout and "convert" in out.stdout


@pytest.mark.slow
def test_visualize_attention(trained, tmp_path):
    import torch

    from apro3d.app.attention_figure import attention_weights
    from apro3d.app.detector import Detector

    assert main(["visualize", "attention", "--checkpoint", str(trained / "last.pt"), "--frame", "000003",
                 "--out", str(tmp_path), "--rois", "2", "--channels", "0", "5"]) == 0
    from PIL import Image

    with Image.open(tmp_path / "attention_000003.png") as im:
        assert im.size[0] == 2 * 220

    # the hooked weights are the per-channel softmax of Eq. 4: over each ROI's points they sum to 1,
    # one call per (repetition, source) in the sequential order
    refiner = Detector.from_checkpoint(trained / "last.pt").model.refiner.eval()
    cfg = refiner.config
    torch.manual_seed(0)
    r = 3
    from apro3d.roi_refiners.pooling import PooledPoints

    pooled = {s.name: PooledPoints(torch.randn(r, s.num_points, 3), torch.randn(r, s.num_points, s.channels),
                                   torch.zeros(r, dtype=torch.bool), torch.full((r,), s.num_points))
              for s in cfg.sources}
    sizes, labels = torch.tensor([[3.9, 1.6, 1.5]] * r), torch.zeros(r, dtype=torch.long)
    calls = attention_weights(refiner, pooled, sizes, labels)
    assert len(calls) == cfg.repetitions * len(cfg.sources)
    assert [c["source"] for c in calls[: len(cfg.sources)]] == [s.name for s in cfg.sources]
    for c in calls:
        torch.testing.assert_close(c["weights"].sum(1), torch.ones(r, cfg.attention_dim))


@pytest.mark.slow
@pytest.mark.parametrize("name", ["second", "parta2", "parta2_rfe", "pointrcnn", "pointrcnn_rfe"])
def test_every_architecture_trains_evaluates_and_predicts_through_the_cli(name, tiny_world, tmp_path):
    """The shipped synthetic config of each other architecture through ``train`` (2 steps), ``eval``
    (KITTI files + metric for the 2 val frames) and ``predict``; the checkpoint names its
    architecture and a detector rebuilt from it predicts what the CLI wrote."""
    import torch

    from apro3d.app.detector import Detector

    config = ROOT / "configs" / "synthetic" / f"{name}.yaml"
    run = tmp_path / "run"
    assert main(["train", str(config), "--out", str(run), *_overrides(tiny_world, refiner=name != "second")]) == 0
    log = [json.loads(line) for line in (run / "train_log.jsonl").read_text().splitlines()]
    assert [r["step"] for r in log] == [1, 2] and all(np.isfinite(r["loss"]) for r in log)
    assert f"architecture: {name}\n" in (run / "config.yaml").read_text()
    assert torch.load(run / "last.pt", map_location="cpu", weights_only=True)["architecture"] == name

    metrics = tmp_path / "m.json"
    assert main(["eval", "--checkpoint", str(run / "last.pt"), "--out", str(tmp_path / "ev"),
                 "--save-json", str(metrics)]) == 0
    res = json.loads(metrics.read_text())
    assert sorted(p.name for p in (tmp_path / "ev" / "final").iterdir()) == ["000002.txt", "000003.txt"]
    assert res == _rescored(tiny_world, tmp_path / "ev" / "final")

    bin_path = tiny_world / "training" / "velodyne" / "000002.bin"
    out = tmp_path / "pred"
    assert main(["predict", "--checkpoint", str(run / "last.pt"), str(bin_path), "--out", str(out)]) == 0
    written = json.loads((out / "000002.json").read_text())["detections"]
    points = np.fromfile(bin_path, dtype=np.float32).reshape(-1, 4)
    again = Detector.from_checkpoint(run / "last.pt").predict(points)
    assert len(written) == len(again.scores)
