"""nms_bev / multiclass_nms against the brute-force greedy NMS of ``apro3d.box_ops.testing`` over full
IoU matrices (ours, and the float64 reference's)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from apro3d.box_ops import iou_bev, multiclass_nms, nms_bev
from apro3d.box_ops.testing import boxes as box_strategy
from apro3d.box_ops.testing import reference_iou_bev, reference_multiclass_nms, reference_nms

SETTINGS = settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def brute_nms(iou: np.ndarray, scores, thr, pre=None, post=None) -> np.ndarray:
    """Textbook greedy NMS over a full IoU matrix, scores descending, ties by lower index."""
    return reference_nms(np.zeros((len(scores), 7)), scores, thr, pre, post, iou=iou)


def scene(rng, n, spread=10.0, n_clusters=6):
    centres = rng.uniform(-spread, spread, (n_clusters, 2))
    b = np.zeros((n, 7))
    b[:, 0:2] = centres[rng.integers(0, n_clusters, n)] + rng.normal(scale=0.7, size=(n, 2))
    b[:, 2] = rng.normal(size=n) * 0.2
    b[:, 3] = rng.uniform(3.2, 4.6, n)
    b[:, 4] = rng.uniform(1.4, 2.0, n)
    b[:, 5] = rng.uniform(1.3, 1.8, n)
    b[:, 6] = rng.normal(scale=0.4, size=n) + rng.integers(0, 2, n) * math.pi
    return b


def as_kind(x, kind):
    return torch.from_numpy(np.ascontiguousarray(x)) if kind == "torch" else x


def to_np(x):
    return x.numpy() if isinstance(x, torch.Tensor) else x


@st.composite
def nms_problems(draw):
    layout = draw(st.sampled_from(["clustered", "scattered"]))
    boxes = draw(box_strategy(count=(0, 60), layout=layout, size=(1.3, 4.6), centre=(-15.0, 15.0),
                              z=(-0.5, 0.5), degenerate=True))
    n = len(boxes)
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    # coarse scores make ties common
    scores = rng.integers(0, draw(st.integers(1, 20)), n).astype(np.float64)
    thr = draw(st.sampled_from([0.0, 0.1, 0.3, 0.5, 0.7, 0.8, 1.0]) | st.floats(0, 1))
    pre = draw(st.none() | st.integers(0, 70))
    post = draw(st.none() | st.integers(0, 30))
    return boxes, scores, thr, pre, post


@SETTINGS
@given(problem=nms_problems(), kind=st.sampled_from(["numpy", "torch"]))
def test_nms_equals_brute_force(problem, kind):
    boxes, scores, thr, pre, post = problem
    kept = nms_bev(as_kind(boxes, kind), as_kind(scores, kind), thr, pre_max_size=pre, post_max_size=post)
    assert type(kept) is (torch.Tensor if kind == "torch" else np.ndarray)
    assert str(kept.dtype).endswith("int64")
    ref = brute_nms(iou_bev(boxes, boxes), scores, thr, pre, post)
    np.testing.assert_array_equal(to_np(kept), ref)
    # the independent (float64 reference) matrix agrees except for IoUs within rounding of the threshold
    sh = reference_iou_bev(boxes, boxes)
    if not np.any(np.abs(sh - thr) < 1e-9):
        np.testing.assert_array_equal(to_np(kept), reference_nms(boxes, scores, thr, pre, post, iou=sh))


@SETTINGS
@given(problem=nms_problems())
def test_nms_kept_boxes_do_not_overlap_above_threshold(problem):
    boxes, scores, thr, pre, post = problem
    kept = nms_bev(boxes, scores, thr, pre_max_size=pre, post_max_size=post)
    if len(kept) > 1:
        iou = reference_iou_bev(boxes[kept], boxes[kept])
        np.fill_diagonal(iou, 0)
        assert iou.max() <= thr + 1e-9
    # kept in descending score, ties by lower index
    s = scores[kept]
    for i in range(len(kept) - 1):
        assert s[i] > s[i + 1] or (s[i] == s[i + 1] and kept[i] < kept[i + 1])


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
@pytest.mark.parametrize("kind", ["numpy", "torch"])
def test_nms_realistic_scene_equals_brute_force(dtype, kind):
    # Large enough that the grid of kept boxes and the area bound prune most pairs.
    rng = np.random.default_rng(0)
    boxes = scene(rng, 1500, spread=35.0, n_clusters=30).astype(dtype)
    scores = rng.uniform(size=1500).astype(dtype)
    iou = iou_bev(boxes.astype(np.float64), boxes.astype(np.float64))
    for thr, post in ((0.8, None), (0.7, 100), (0.1, None), (0.0, None)):
        kept = nms_bev(as_kind(boxes, kind), as_kind(scores, kind), thr, post_max_size=post)
        np.testing.assert_array_equal(to_np(kept), brute_nms(iou, scores, thr, None, post))


def test_nms_far_outlier_coarsens_grid():
    rng = np.random.default_rng(1)
    boxes = scene(rng, 200, spread=5.0)
    boxes[0, :2] = (1e6, -1e6)  # the grid must not try to cover 1e6 m with 5 m cells
    boxes[1, 3:5] = (0.01, 0.01)
    scores = rng.uniform(size=200)
    kept = nms_bev(boxes, scores, 0.3)
    np.testing.assert_array_equal(kept, brute_nms(iou_bev(boxes, boxes), scores, 0.3))


def test_nms_strictly_greater_and_ties():
    a = [0, 0, 0, 3, 1, 1, 0]
    b = [1, 0, 0, 3, 1, 1, 0]  # IoU exactly 0.5 with a
    boxes = np.array([a, b, a], dtype=np.float64)
    scores = np.array([0.5, 0.9, 0.5])
    assert iou_bev(boxes[:1], boxes[1:2])[0, 0] == 0.5
    # 0.5 is not > 0.5, so 0 survives 1; index 2, a copy of 0 with the same score, goes
    np.testing.assert_array_equal(nms_bev(boxes, scores, 0.5), [1, 0])
    np.testing.assert_array_equal(nms_bev(boxes, scores, 0.49), [1])
    np.testing.assert_array_equal(nms_bev(boxes, scores, 1.0), [1, 0, 2])  # nothing exceeds IoU 1
    # pre_max_size keeps the best scores before suppression; ties by lower index
    np.testing.assert_array_equal(nms_bev(boxes, scores, 1.0, pre_max_size=2), [1, 0])
    np.testing.assert_array_equal(nms_bev(boxes, scores, 1.0, post_max_size=1), [1])
    np.testing.assert_array_equal(nms_bev(boxes, scores, 1.0, pre_max_size=0), np.zeros(0, np.int64))


@pytest.mark.parametrize("kind", ["numpy", "torch"])
def test_nms_empty(kind):
    out = nms_bev(as_kind(np.zeros((0, 7)), kind), as_kind(np.zeros(0), kind), 0.5)
    assert tuple(out.shape) == (0,) and str(out.dtype).endswith("int64")
    out = multiclass_nms(as_kind(np.zeros((0, 7)), kind), as_kind(np.zeros(0), kind),
                         as_kind(np.zeros(0, np.int64), kind), 0.5)
    assert tuple(out.shape) == (0,) and str(out.dtype).endswith("int64")


def test_nms_extra_columns_and_torch_result_on_cpu():
    rng = np.random.default_rng(2)
    boxes = scene(rng, 80)
    scores = rng.uniform(size=80)
    wide = np.c_[boxes, rng.normal(size=(80, 2))]
    ref = nms_bev(boxes, scores, 0.4)
    np.testing.assert_array_equal(nms_bev(wide, scores, 0.4), ref)
    out = nms_bev(torch.from_numpy(wide), torch.from_numpy(scores), 0.4)
    assert out.device.type == "cpu" and out.dtype == torch.int64
    np.testing.assert_array_equal(out.numpy(), ref)


GOOD_B = np.array([[0, 0, 0, 1, 1, 1, 0.0]])
GOOD_S = np.array([1.0])


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"boxes": np.zeros((1, 6))}, r"boxes: expected shape \(\*, >=7\)"),
        ({"boxes": np.array([[0, 0, 0, 0, 1, 1, 0.0]])}, "boxes: expected positive sizes"),
        ({"boxes": np.array([[np.nan, 0, 0, 1, 1, 1, 0.0]])}, "boxes: expected finite values"),
        ({"scores": np.array([1.0, 2.0])}, r"scores: expected shape \(1,\)"),
        ({"scores": np.array([np.inf])}, "scores: expected finite values"),
        ({"scores": np.array([1])}, "scores: expected dtype float32 or float64"),
        ({"scores": torch.tensor([1.0], dtype=torch.float64)},
         "scores: expected the same array kind as boxes"),
        ({"iou_threshold": 1.5}, r"iou_threshold: expected a float in \[0, 1\]"),
        ({"iou_threshold": -0.1}, r"iou_threshold: expected a float in \[0, 1\]"),
        ({"iou_threshold": float("nan")}, r"iou_threshold: expected a float in \[0, 1\]"),
        ({"iou_threshold": "0.5"}, r"iou_threshold: expected a float in \[0, 1\]"),
        ({"pre_max_size": -1}, "pre_max_size: expected None or a non-negative int"),
        ({"post_max_size": 2.5}, "post_max_size: expected None or a non-negative int"),
    ],
)
def test_nms_bad_input_raises(kwargs, match):
    args = {"boxes": GOOD_B, "scores": GOOD_S, "iou_threshold": 0.5} | kwargs
    with pytest.raises(ValueError, match=match):
        nms_bev(**args)


# ------------------------------------------------------------------------------------------------
# multiclass
# ------------------------------------------------------------------------------------------------
def brute_multiclass(boxes, scores, labels, thr, pre=None, post=None, score_thr=None):
    return reference_multiclass_nms(boxes, scores, labels, thr, pre, post, score_thr, iou=iou_bev(boxes, boxes))


@SETTINGS
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(0, 80), n_classes=st.integers(1, 4),
       per_class=st.booleans(), pre=st.none() | st.integers(0, 30), post=st.none() | st.integers(0, 15),
       score_thr=st.none() | st.floats(0, 1), kind=st.sampled_from(["numpy", "torch"]))
def test_multiclass_nms_equals_per_class_brute_force(
    seed, n, n_classes, per_class, pre, post, score_thr, kind
):
    rng = np.random.default_rng(seed)
    boxes = scene(rng, n, spread=4.0)
    scores = rng.integers(0, 10, n) / 10.0
    labels = rng.integers(0, n_classes, n)
    thr = rng.uniform(0, 1, n_classes).tolist() if per_class else float(rng.uniform())
    kept = multiclass_nms(as_kind(boxes, kind), as_kind(scores, kind), as_kind(labels, kind), thr,
                          pre_max_size=pre, post_max_size=post, score_threshold=score_thr)
    assert type(kept) is (torch.Tensor if kind == "torch" else np.ndarray)
    assert str(kept.dtype).endswith("int64")
    ref = brute_multiclass(boxes, scores, labels, thr, pre, post, score_thr)
    np.testing.assert_array_equal(to_np(kept), ref)


def test_multiclass_nms_classes_do_not_suppress_each_other():
    box = [0, 0, 0, 4, 2, 1.5, 0.0]
    boxes = np.array([box, box, box, box])
    scores = np.array([0.9, 0.8, 0.7, 0.95])
    labels = np.array([0, 0, 1, 2])
    np.testing.assert_array_equal(multiclass_nms(boxes, scores, labels, 0.5), [3, 0, 2])
    # per-class thresholds indexed by label: class 0 at 1.0 keeps both copies
    np.testing.assert_array_equal(multiclass_nms(boxes, scores, labels, [1.0, 0.5, 0.5]), [3, 0, 1, 2])
    np.testing.assert_array_equal(multiclass_nms(boxes, scores, labels, 0.5, score_threshold=0.8), [3, 0])


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"labels": np.array([0.0])}, "labels: expected an integer dtype"),
        ({"labels": np.array([-1])}, "labels: expected non-negative class ids"),
        ({"labels": np.array([0, 1])}, r"labels: expected shape \(1,\)"),
        ({"labels": np.array([2]), "iou_threshold": [0.5, 0.5]}, "labels: expected class ids < 2"),
        ({"labels": torch.tensor([0])}, "labels: expected the same array kind as boxes"),
        ({"iou_threshold": [0.5, 2.0]}, r"iou_threshold\[1\]: expected a float in \[0, 1\]"),
        ({"iou_threshold": None}, "iou_threshold: expected a float or a sequence of floats"),
        ({"score_threshold": float("nan")}, "score_threshold: expected None or a finite float"),
        ({"pre_max_size": True}, "pre_max_size: expected None or a non-negative int"),
    ],
)
def test_multiclass_nms_bad_input_raises(kwargs, match):
    args = {"boxes": GOOD_B, "scores": GOOD_S, "labels": np.array([0]), "iou_threshold": 0.5} | kwargs
    with pytest.raises(ValueError, match=match):
        multiclass_nms(**args)


# ------------------------------------------------------------------------------------------------
# CUDA tensors (skipped without a GPU)
# ------------------------------------------------------------------------------------------------
@pytest.mark.needs_cuda
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_nms_cuda_matches_cpu(dtype):
    rng = np.random.default_rng(3)
    boxes = torch.from_numpy(scene(rng, 3000, spread=35.0, n_clusters=30)).to(dtype)
    scores = torch.from_numpy(rng.uniform(size=3000)).to(dtype)
    labels = torch.from_numpy(rng.integers(0, 3, 3000))
    for thr, pre, post in ((0.8, None, 512), (0.7, 1024, 100), (0.1, None, None)):
        out = nms_bev(boxes.cuda(), scores.cuda(), thr, pre_max_size=pre, post_max_size=post)
        assert out.is_cuda and out.dtype == torch.int64
        np.testing.assert_array_equal(out.cpu().numpy(), nms_bev(boxes, scores, thr, pre, post).numpy())
    out = multiclass_nms(boxes.cuda(), scores.cuda(), labels.cuda(), [0.5, 0.6, 0.7], post_max_size=50)
    assert out.is_cuda
    ref = multiclass_nms(boxes, scores, labels, [0.5, 0.6, 0.7], post_max_size=50)
    np.testing.assert_array_equal(out.cpu().numpy(), ref.numpy())


def test_tensors_requiring_grad_are_accepted():
    rng = np.random.default_rng(4)
    boxes = scene(rng, 40)
    scores = rng.uniform(size=40)
    labels = rng.integers(0, 2, 40)
    tb = torch.tensor(boxes, requires_grad=True)
    ts = torch.tensor(scores, requires_grad=True)
    np.testing.assert_array_equal(nms_bev(tb, ts, 0.3).numpy(), nms_bev(boxes, scores, 0.3))
    np.testing.assert_array_equal(
        multiclass_nms(tb, ts, torch.from_numpy(labels), 0.3, score_threshold=0.2).numpy(),
        multiclass_nms(boxes, scores, labels, 0.3, score_threshold=0.2),
    )


@pytest.mark.needs_cuda
def test_nms_cuda_empty_and_post_zero():
    e = torch.zeros((0, 7), device="cuda")
    out = nms_bev(e, torch.zeros(0, device="cuda"), 0.5)
    assert out.shape == (0,) and out.is_cuda and out.dtype == torch.int64
    b = torch.tensor([[0, 0, 0, 1, 1, 1, 0.0]], device="cuda")
    assert nms_bev(b, torch.ones(1, device="cuda"), 0.5, post_max_size=0).shape == (0,)
