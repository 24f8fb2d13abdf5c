"""``ensure_synthetic``: the world appears whole or not at all (generated beside its folder, renamed
into place), with the umask's mode, and a run that loses a race to another process uses the winner's."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from apro3d.app import experiment
from apro3d.app.experiment import DataConfig, SyntheticDataConfig, ensure_synthetic


def _cfg(root: Path) -> DataConfig:
    return DataConfig(kind="synthetic", root=str(root), synthetic=SyntheticDataConfig(frames=2, val_frames=1, seed=3))


def _fast_frames(monkeypatch, fail_at: int | None = None):
    """The real writer with a cheap frame generator (a real frame of another, small world)."""
    from apro3d.datasets3d.synthetic import dataset as ds

    real = ds.generate_frame
    calls = []

    def frame(seed, index, scene_config=None, lidar_config=None):
        calls.append(index)
        if fail_at is not None and index == fail_at:
            raise RuntimeError("killed mid-way")
        return real(seed, index, scene_config, ds.LidarConfig.hdl64e(azimuth_step_deg=2.0))

    monkeypatch.setattr(ds, "generate_frame", frame)
    return calls


def test_a_failed_generation_leaves_neither_the_folder_nor_its_partial_copy(tmp_path, monkeypatch):
    _fast_frames(monkeypatch, fail_at=1)
    root = tmp_path / "world"
    with pytest.raises(RuntimeError, match="killed mid-way"):
        ensure_synthetic(_cfg(root), log=lambda *_: None)
    assert not root.exists()
    assert list(tmp_path.iterdir()) == []  # the partial copy is gone too


def test_a_whole_world_with_the_umasks_mode(tmp_path, monkeypatch):
    calls = _fast_frames(monkeypatch)
    root = tmp_path / "world"
    old = os.umask(0o022)
    try:
        assert ensure_synthetic(_cfg(root), log=lambda *_: None) == root
    finally:
        os.umask(old)
    assert calls == [0, 1]
    assert (root / "ImageSets" / "val.txt").read_text() == "000001\n"
    assert sorted(p.name for p in (root / "training" / "velodyne").iterdir()) == ["000000.bin", "000001.bin"]
    assert (root.stat().st_mode & 0o777) == 0o755
    assert [p.name for p in tmp_path.iterdir()] == ["world"]
    # present: nothing is generated again
    assert ensure_synthetic(_cfg(root), log=lambda *_: None) == root and calls == [0, 1]


def test_an_empty_folder_is_filled_and_a_race_lost_uses_the_winners_world(tmp_path, monkeypatch):
    _fast_frames(monkeypatch)
    root = tmp_path / "world"
    root.mkdir()
    ensure_synthetic(_cfg(root), log=lambda *_: None)
    assert (root / "training" / "label_2" / "000000.txt").is_file()

    # another process completes the folder while this one generates: this one's copy is dropped
    other = tmp_path / "raced"
    real = experiment.os.rename

    def rename(src, dst):
        (Path(dst) / "training").mkdir(parents=True)
        (Path(dst) / "winner").write_text("other process\n")
        return real(src, dst)

    monkeypatch.setattr(experiment.os, "rename", rename)
    said = []
    ensure_synthetic(_cfg(other), log=said.append)
    assert (other / "winner").read_text() == "other process\n"
    assert any("completed by another process" in s for s in said)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["raced", "world"]
