"""`apro3d predict` on points files of the wrong layout: each used to be read as KITTI float32 points
and gave garbage detections with exit status 0; now each is one error line that says what layout was
expected and what the file holds. Real scans (a KITTI velodyne file, a nuScenes ``.pcd.bin``) pass."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest

from apro3d.app.cli import main
from apro3d.app.point_files import PointFileError, read_point_file

ROOT = Path(__file__).resolve().parents[1]
KITTI_PCR = (0.0, -40.0, -3.0, 70.4, 40.0, 1.0)
NUSC_PCR = (-51.2, -51.2, -5.0, 51.2, 51.2, 3.0)


@pytest.fixture(scope="module")
def kitti_scan(kitti_samples) -> np.ndarray:
    return np.fromfile(kitti_samples / "training" / "velodyne" / "000008.bin", dtype="<f4").reshape(-1, 4)


@pytest.fixture(scope="module")
def nuscenes_file(nuscenes_samples) -> Path:
    return next((nuscenes_samples / "samples" / "LIDAR_TOP").glob("*.pcd.bin"))


@pytest.fixture(scope="module")
def kitti_checkpoint(tmp_path_factory) -> Path:
    """An untrained SECOND of the KITTI recipe: the checks run before the model, so weights do not matter."""
    from apro3d.app.checkpoint import save_checkpoint
    from apro3d.app.detector import Detector
    from apro3d.app.experiment import load_config

    cfg = load_config(ROOT / "configs" / "kitti" / "second.yaml")
    path = tmp_path_factory.mktemp("ckpt") / "second.pt"
    save_checkpoint(path, Detector.from_config(cfg).state())
    return path


def _error_line(capsys) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    assert err[0].startswith("apro3d: error: ")
    return err[0]


def _write(path: Path, array: np.ndarray) -> Path:
    array.tofile(path)
    return path


@pytest.mark.slow
def test_a_real_kitti_scan_predicts(kitti_scan, kitti_checkpoint, tmp_path, capsys):
    scan = _write(tmp_path / "000000.bin", kitti_scan)
    out = tmp_path / "pred"
    assert main(["predict", "--checkpoint", str(kitti_checkpoint), str(scan), "--out", str(out)]) == 0
    assert json.loads((out / "000000.json").read_text())["frame"] == "000000"
    # the same file named with its format explicitly
    assert main(["predict", "--checkpoint", str(kitti_checkpoint), str(scan), "--point-format", "kitti",
                 "--out", str(out)]) == 0


@pytest.mark.parametrize(("variant", "message"), [
    # float64 x, y, z, intensity: 32 bytes a point, a multiple of 16; the halves of doubles read as floats
    ("float64", r"expected kitti points: float32 x, y, z, intensity \(16 bytes per point, intensity in \[0, 1\]\), "
                r"got intensity values in \[-"),
    # x, y, z only, N*3 divisible by 4: every 4th value read as an intensity is a coordinate
    ("three_columns", r"expected kitti points.*got intensity values in \[-"),
    # a nuScenes .pcd.bin (5 columns) read as KITTI: intensities up to 255, the ring index as x
    ("nuscenes", r"expected kitti points.*got intensity values in \[-"),
    ("nan", r"expected kitti points.*got 1 of \d+ points with NaN or inf values"),
    ("far_away", r"got 0\.0 % of the points inside it \(at least 5 % expected"),
    ("odd_size", r"16 bytes per point.*got 18 bytes \(not a multiple of 16\)"),
    ("empty", r"got 0 bytes \(empty\)"),
])
def test_a_file_of_another_layout_is_refused_by_name(variant, message, kitti_scan, nuscenes_file, kitti_checkpoint,
                                                     tmp_path, capsys):
    path = tmp_path / "scan.bin"
    if variant == "float64":
        _write(path, kitti_scan.astype(np.float64))
    elif variant == "three_columns":
        xyz = kitti_scan[: len(kitti_scan) // 4 * 4, :3]
        assert (xyz.size * 4) % 16 == 0
        _write(path, xyz)
    elif variant == "nuscenes":
        path.write_bytes(nuscenes_file.read_bytes())
        assert path.stat().st_size % 16 == 0
    elif variant == "nan":
        bad = kitti_scan.copy()
        bad[7, 1] = np.nan
        _write(path, bad)
    elif variant == "far_away":
        far = kitti_scan.copy()
        far[:, 0] += 500.0
        _write(path, far)
    elif variant == "odd_size":
        path.write_bytes(b"\x00" * 18)
    else:
        path.write_bytes(b"")
    assert main(["predict", "--checkpoint", str(kitti_checkpoint), str(path), "--out", str(tmp_path / "o")]) == 2
    line = _error_line(capsys)
    assert str(path) in line
    assert re.search(message, line), line
    assert not (tmp_path / "o").exists()


def test_the_nuscenes_format_reads_a_pcd_bin(nuscenes_file, kitti_scan, tmp_path):
    raw = np.fromfile(nuscenes_file, dtype="<f4").reshape(-1, 5)
    points = read_point_file(nuscenes_file, "nuscenes", 5, NUSC_PCR)
    # x, y, z, intensity as stored; the 5th model feature is the key frame's time lag, 0
    np.testing.assert_array_equal(points[:, :4], raw[:, :4])
    assert (points[:, 4] == 0).all() and raw[:, 4].max() > 0
    # a KITTI file named as nuScenes: 115384 x 16 bytes is a multiple of 20 only by chance; make it one
    k = kitti_scan[: len(kitti_scan) // 5 * 5]
    _write(tmp_path / "k.bin", k)
    with pytest.raises(PointFileError, match=r"expected nuscenes points: float32 x, y, z, intensity, ring"):
        read_point_file(tmp_path / "k.bin", "nuscenes", 5, NUSC_PCR)
    # a format whose width differs from the model's input is refused before reading
    with pytest.raises(PointFileError, match=r"--point-format nuscenes gives 5 features per point, but the model "
                                             r"takes 4"):
        read_point_file(nuscenes_file, "nuscenes", 4, KITTI_PCR)


def test_point_format_mismatch_with_the_model_through_the_cli(nuscenes_file, kitti_checkpoint, tmp_path, capsys):
    assert main(["predict", "--checkpoint", str(kitti_checkpoint), str(nuscenes_file), "--point-format", "nuscenes",
                 "--out", str(tmp_path / "o")]) == 2
    assert "gives 5 features per point, but the model takes 4" in _error_line(capsys)


def test_out_naming_an_existing_file_is_one_error_line(kitti_scan, kitti_checkpoint, tmp_path, capsys):
    """Before: a FileExistsError traceback after the whole prediction."""
    scan = _write(tmp_path / "000000.bin", kitti_scan)
    taken = tmp_path / "taken"
    taken.write_text("keep me")
    assert main(["predict", "--checkpoint", str(kitti_checkpoint), str(scan), "--out", str(taken)]) == 2
    assert f"--out: expected a folder (new or existing), got {taken} which is an existing file" in _error_line(capsys)
    assert main(["predict", "--checkpoint", str(kitti_checkpoint), str(scan), "--out", str(taken / "sub")]) == 2
    assert f"under the file {taken}" in _error_line(capsys)
    assert taken.read_text() == "keep me"
