"""The RPN <-> refiner contract dataclasses validate shapes, dtypes and devices by name."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from apro3d.box_ops.structures import (
    RPN,
    Detections,
    FeatureSpec,
    GroundTruth,
    PointFeatures,
    Proposals,
    Refiner,
    RefinerOutput,
    RPNOutput,
    check_feature_specs,
)


def padded(b=2, k=5, cols=7):
    return dict(boxes=torch.zeros(b, k, cols), scores=torch.zeros(b, k),
                labels=torch.zeros(b, k, dtype=torch.int64), valid=torch.ones(b, k, dtype=torch.bool))


def point_features(n=6, c=4):
    return dict(xyz=torch.zeros(n, 3), features=torch.zeros(n, c),
                batch_index=torch.zeros(n, dtype=torch.int64), stride=2)


def test_valid_structures_build_and_report_sizes():
    pf = PointFeatures(**point_features())
    assert len(pf) == 6 and pf.channels == 4
    props = Proposals(**padded())
    assert props.batch_size == 2
    RefinerOutput(**padded(cols=9))  # velocity columns allowed
    gt = padded(k=3)
    del gt["scores"]
    GroundTruth(**gt)
    det = Detections(boxes=torch.zeros(4, 7), scores=torch.zeros(4), labels=torch.zeros(4, dtype=torch.int64))
    assert len(det) == 4
    out = RPNOutput(proposals=props, features={"x_conv4": pf})
    assert out.losses == {}
    # K = 0 and N = 0 are legal
    Proposals(**padded(k=0))
    PointFeatures(**point_features(n=0))


def test_structures_are_frozen():
    props = Proposals(**padded())
    with pytest.raises(dataclasses.FrozenInstanceError):
        props.boxes = torch.zeros(2, 5, 7)


@pytest.mark.parametrize("cls", [Proposals, RefinerOutput])
@pytest.mark.parametrize("field,value,message", [
    ("boxes", torch.zeros(2, 5, 6), r"boxes: expected a float \(B, K, >=7\) tensor, got shape \(2, 5, 6\)"),
    ("boxes", torch.zeros(10, 7), r"boxes: expected a float \(B, K, >=7\) tensor"),
    ("boxes", torch.zeros(2, 5, 7, dtype=torch.int64), r"boxes: expected a float"),
    ("scores", torch.zeros(2, 4), r"scores: expected a float tensor of shape \(2, 5\)"),
    ("labels", torch.zeros(2, 5), r"labels: expected an int64 tensor of shape \(2, 5\)"),
    ("valid", torch.zeros(2, 5, dtype=torch.uint8), r"valid: expected a bool tensor of shape \(2, 5\)"),
])
def test_padded_structures_name_the_bad_field(cls, field, value, message):
    kwargs = padded()
    kwargs[field] = value
    with pytest.raises(ValueError, match=rf"{cls.__name__}\.{message}"):
        cls(**kwargs)


def test_ground_truth_checks():
    kwargs = padded(k=3)
    del kwargs["scores"]
    kwargs["labels"] = torch.zeros(2, 3, dtype=torch.int32)
    with pytest.raises(ValueError, match=r"GroundTruth\.labels: expected an int64 tensor"):
        GroundTruth(**kwargs)


@pytest.mark.parametrize("field,value,message", [
    ("xyz", torch.zeros(6, 2), r"xyz: expected a float \(N, 3\) tensor"),
    ("features", torch.zeros(5, 4), r"features: expected a float \(6, C\) tensor"),
    ("features", torch.zeros(6, 4, dtype=torch.int64), r"features: expected a float \(6, C\) tensor"),
    ("batch_index", torch.zeros(6), r"batch_index: expected an int64 \(6,\) tensor"),
    ("stride", 0, r"stride: expected a positive int, got 0"),
    ("stride", 1.0, r"stride: expected a positive int, got 1.0"),
])
def test_point_features_name_the_bad_field(field, value, message):
    kwargs = point_features()
    kwargs[field] = value
    with pytest.raises(ValueError, match=rf"PointFeatures\.{message}"):
        PointFeatures(**kwargs)


def test_detections_checks():
    with pytest.raises(ValueError, match=r"Detections\.boxes: expected a float \(n, >=7\)"):
        Detections(boxes=torch.zeros(4, 5), scores=torch.zeros(4), labels=torch.zeros(4, dtype=torch.int64))
    with pytest.raises(ValueError, match=r"Detections\.scores: expected a \(4,\) tensor"):
        Detections(boxes=torch.zeros(4, 7), scores=torch.zeros(3), labels=torch.zeros(4, dtype=torch.int64))
    with pytest.raises(ValueError, match=r"Detections\.labels: expected an int64 \(4,\) tensor"):
        Detections(boxes=torch.zeros(4, 7), scores=torch.zeros(4), labels=torch.zeros(4))


def test_feature_specs_fail_with_what_was_offered():
    check_feature_specs([FeatureSpec("x_conv4", 64)], {"x_conv4": 64, "x_conv3": 64})
    with pytest.raises(ValueError, match=r"needs feature map 'x_conv1' \(16 channels\); the RPN offers "
                                         r"\{'x_conv4': 64\}"):
        check_feature_specs([FeatureSpec("x_conv1", 16)], {"x_conv4": 64})
    with pytest.raises(ValueError, match=r"'x_conv4' with 128 channels; the RPN offers 64"):
        check_feature_specs([FeatureSpec("x_conv4", 128)], {"x_conv4": 64})


def test_protocols_are_structural():
    class DummyRPN:
        feature_channels = {"x_conv4": 64}
        config = None

        def __call__(self, points, batch_size, gt=None):
            raise NotImplementedError

        def predict(self, points, batch_size):
            raise NotImplementedError

    class NoPredict:
        feature_channels = {"x_conv4": 64}
        config = None

        def __call__(self, points, batch_size, gt=None):
            raise NotImplementedError

    class DummyRefiner:
        required_features = [FeatureSpec("x_conv4", 64)]

        def __call__(self, rpn_output, gt=None):
            raise NotImplementedError

    assert isinstance(DummyRPN(), RPN) and not isinstance(DummyRPN(), Refiner)
    assert not isinstance(NoPredict(), RPN)  # predict is part of the contract
    assert isinstance(DummyRefiner(), Refiner)


def test_mismatched_devices_are_named():
    # the "meta" device stands in for a second device without needing a GPU
    kwargs = padded()
    kwargs["valid"] = kwargs["valid"].to("meta")
    with pytest.raises(ValueError, match=r"Proposals\.valid: expected device cpu like boxes"):
        Proposals(**kwargs)
    pf = point_features()
    pf["batch_index"] = pf["batch_index"].to("meta")
    with pytest.raises(ValueError, match=r"PointFeatures\.batch_index: expected device cpu like xyz"):
        PointFeatures(**pf)


def test_eval_mode_restores_each_submodule_and_survives_errors():
    from apro3d.box_ops.structures import eval_mode

    model = torch.nn.Sequential(torch.nn.Linear(2, 2), torch.nn.Dropout(0.5), torch.nn.BatchNorm1d(2))
    model.train()
    model[2].eval()  # a frozen BN inside a training model keeps its mode
    with eval_mode(model) as m:
        assert m is model and not any(x.training for x in model.modules())
    assert [x.training for x in model.modules()] == [True, True, True, False]
    with pytest.raises(RuntimeError, match="boom"), eval_mode(model):
        raise RuntimeError("boom")
    assert [x.training for x in model.modules()] == [True, True, True, False]


def test_point_batch_is_typed_and_round_trips_the_packed_layout():
    from apro3d.box_ops.structures import PointBatch, packed_points

    pts = torch.tensor([[0.0, 1.0, 2.0, 3.0, 0.5], [1.0, 4.0, 5.0, 6.0, 0.1], [1.0, 7.0, 8.0, 9.0, 0.2]])
    pb = PointBatch.from_packed(pts, 2)
    assert pb.batch_index.tolist() == [0, 1, 1] and pb.batch_index.dtype == torch.int64
    assert pb.num_point_features == 4 and torch.equal(pb.packed(), pts)
    assert packed_points(pb, None)[1] == 2 and packed_points(pts, 2)[0] is pts
    with pytest.raises(ValueError, match=r"points\[:, 0\]: expected whole frame numbers"):
        PointBatch.from_packed(pts + torch.tensor([0.5, 0, 0, 0, 0]), 2)
    with pytest.raises(ValueError, match=r"batch_index: expected frame indices in \[0, 1\), got range \[0, 1\]"):
        PointBatch.from_packed(pts, 1)
    with pytest.raises(ValueError, match=r"PointBatch.batch_index: expected an int64 \(3,\) tensor"):
        PointBatch(pts[:, 1:], pts[:, 0], 2)
    with pytest.raises(ValueError, match="PointBatch.batch_size: expected a positive int, got True"):
        PointBatch(pts[:, 1:], pts[:, 0].long(), True)
    with pytest.raises(ValueError, match=r"PointBatch.points: expected a float \(N, >=3\) tensor"):
        PointBatch(pts[:, 1:3], pts[:, 0].long(), 2)
