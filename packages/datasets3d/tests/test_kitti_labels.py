"""KITTI label/result file parsing and formatting."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from apro3d.datasets3d.kitti.labels import (
    KittiLabels,
    format_label_line,
    format_label_lines,
    parse_label_line,
    parse_label_lines,
    read_label_file,
    read_result_file,
)

LINE = "Car 0.52 0 -2.07 835.06 166.73 1241.00 374.00 1.57 1.54 3.22 2.86 1.56 5.12 -1.59"


def test_parse_one_line_by_hand():
    t, trunc, occ, alpha, bbox, dims, loc, ry, score = parse_label_line(LINE)
    assert t == "Car" and trunc == 0.52 and occ == 0 and alpha == -2.07
    assert bbox == [835.06, 166.73, 1241.00, 374.00]
    assert dims == [1.57, 1.54, 3.22] and loc == [2.86, 1.56, 5.12] and ry == -1.59
    assert math.isnan(score)
    assert parse_label_line(LINE + " 0.875")[-1] == 0.875


def test_real_label_files_round_trip(kitti_samples):
    files = sorted((kitti_samples / "training" / "label_2").glob("*.txt"))
    assert len(files) >= 17
    for path in files:
        labels = read_label_file(path)
        raw = [ln for ln in path.read_text().splitlines() if ln.strip()]
        assert len(labels) == len(raw)
        # The official files are written with %.2f, so formatting reproduces every token's value.
        for ours, theirs in zip(format_label_lines(labels), raw, strict=True):
            a, b = ours.split(), theirs.split()
            assert a[0] == b[0]
            np.testing.assert_array_equal(np.array(a[1:], float), np.array(b[1:], float))
        assert not labels.has_score.any()


def test_dontcare_and_masking(kitti_samples):
    labels = read_label_file(kitti_samples / "training" / "label_2" / "000008.txt")
    cars = labels[labels.type == "Car"]
    assert len(cars) == 6 and set(cars.type) == {"Car"}
    assert cars.bbox.shape == (6, 4) and cars.dimensions.shape == (6, 3)
    one = labels[0]
    assert isinstance(one, KittiLabels) and len(one) == 1


@pytest.mark.parametrize("bad, needle", [
    ("Car 0 0 1 2 3 4 5 6 7 8 9 10 11", "expected 15 or 16 fields"),  # 14 fields
    ("Car 0 0 1 2 3 4 5 6 7 8 9 10 11 12 13 14", "got 17"),
    ("Car 0 0 x 2 3 4 5 6 7 8 9 10 11 12", "alpha: expected a number, got 'x'"),
    ("Car 0 0.5 1 2 3 4 5 6 7 8 9 10 11 12", "occluded: expected an integer"),
    ("Car 0 0 1 2 3 4 5 6 nan 8 9 10 11 12", "width: expected a finite number"),
])
def test_corrupt_lines_name_file_and_line(tmp_path, bad, needle):
    path = tmp_path / "000042.txt"
    path.write_text(LINE + "\n\n" + bad + "\n")
    with pytest.raises(ValueError) as err:
        read_label_file(path)
    assert needle in str(err.value)
    assert f"{path}, line 3" in str(err.value)


def test_result_files(tmp_path):
    assert len(read_result_file(tmp_path / "missing.txt")) == 0
    (tmp_path / "empty.txt").write_text("")
    assert len(read_result_file(tmp_path / "empty.txt")) == 0
    (tmp_path / "blank.txt").write_text("\n  \n")
    assert len(read_result_file(tmp_path / "blank.txt")) == 0
    (tmp_path / "r.txt").write_text(LINE + " 0.5\n" + LINE + " 0.25\n")
    res = read_result_file(tmp_path / "r.txt")
    np.testing.assert_array_equal(res.score, [0.5, 0.25])
    (tmp_path / "noscore.txt").write_text(LINE + " 0.5\n" + LINE + "\n")
    with pytest.raises(ValueError, match=r"noscore.txt, line 2: expected 16 fields"):
        read_result_file(tmp_path / "noscore.txt")
    with pytest.raises(FileNotFoundError, match="missing.txt"):
        read_label_file(tmp_path / "missing.txt")


def test_format_rejects_bad_input():
    with pytest.raises(ValueError, match="type_"):
        format_label_line("Big Car", 0, 0, 0, [0] * 4, [1] * 3, [0] * 3, 0)
    with pytest.raises(ValueError, match="bbox: expected 4 values"):
        format_label_line("Car", 0, 0, 0, [0] * 3, [1] * 3, [0] * 3, 0)
    with pytest.raises(ValueError, match="finite"):
        format_label_line("Car", 0, 0, float("nan"), [0] * 4, [1] * 3, [0] * 3, 0)


finite = st.floats(-1e4, 1e4, allow_nan=False)


@settings(max_examples=60, deadline=None)
@given(vals=st.lists(finite, min_size=13, max_size=13), occ=st.integers(-1, 3),
       score=st.one_of(st.none(), st.floats(0, 1)))
def test_format_parse_round_trip(vals, occ, score):
    line = format_label_line("Pedestrian", vals[0], occ, vals[1], vals[2:6], vals[6:9], vals[9:12],
                             vals[12], score)
    t, trunc, o, alpha, bbox, dims, loc, ry, s = parse_label_line(line)
    got = [trunc, alpha, *bbox, *dims, *loc, ry]
    assert t == "Pedestrian" and o == occ
    np.testing.assert_allclose(got, vals, atol=0.005 + 1e-9)
    if score is None:
        assert math.isnan(s)
    else:
        assert abs(s - score) <= 0.00005 + 1e-12


def test_parse_lines_empty_and_concatenate():
    assert len(parse_label_lines([])) == 0
    a = parse_label_lines([LINE, LINE])
    both = KittiLabels.concatenate([a, KittiLabels.empty(), a])
    assert len(both) == 4 and both.location.shape == (4, 3)


def test_fast_and_line_by_line_parsers_agree(kitti_samples):
    # well-formed files take a vectorised path; it must give exactly what the line parser gives
    for path in sorted((kitti_samples / "training" / "label_2").glob("*.txt")):
        lines = path.read_text().splitlines()
        fast = parse_label_lines(lines)
        rows = [parse_label_line(ln) for ln in lines if ln.strip()]
        assert list(fast.type) == [r[0] for r in rows]
        np.testing.assert_array_equal(fast.truncated, [r[1] for r in rows])
        np.testing.assert_array_equal(fast.occluded, [r[2] for r in rows])
        np.testing.assert_array_equal(fast.alpha, [r[3] for r in rows])
        np.testing.assert_array_equal(fast.bbox, [r[4] for r in rows])
        np.testing.assert_array_equal(fast.dimensions, [r[5] for r in rows])
        np.testing.assert_array_equal(fast.location, [r[6] for r in rows])
        np.testing.assert_array_equal(fast.rotation_y, [r[7] for r in rows])
        assert fast.occluded.dtype == np.int64 and np.isnan(fast.score).all()
    mixed = parse_label_lines([LINE, LINE + " 0.5"])  # 15 and 16 fields: line by line, score where given
    assert np.isnan(mixed.score[0]) and mixed.score[1] == 0.5
