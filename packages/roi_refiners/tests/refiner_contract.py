"""``RefinerContract``: the behaviour every ``Refiner`` must show (DESIGN.md §6).

Subclass it and provide ``make_refiner()`` and ``make_rpn_output(gt, num_proposals, seed)``; the
RPN output must offer the refiner's required feature maps, with proposals near the GT boxes.
"""

from __future__ import annotations

import io

import torch

from apro3d.box_ops.structures import GroundTruth, Proposals, RefinerOutput, RPNOutput

from .conftest import make_gt


def _replace_proposals(out: RPNOutput, boxes, scores, labels, valid) -> RPNOutput:
    return RPNOutput(Proposals(boxes, scores, labels, valid), out.features, out.losses)


class RefinerContract:
    num_proposals = 6

    def make_refiner(self) -> torch.nn.Module:
        raise NotImplementedError

    def make_rpn_output(self, gt: GroundTruth, num_proposals: int, seed: int = 0) -> RPNOutput:
        raise NotImplementedError

    # ------------------------------------------------------------------------------------------
    def _setup(self, train: bool, k: int | None = None, seed: int = 0):
        torch.manual_seed(seed)
        refiner = self.make_refiner().train(train)
        gt = make_gt()
        return refiner, gt, self.make_rpn_output(gt, self.num_proposals if k is None else k, seed)

    def test_shapes_eval(self):
        refiner, gt, rpn_out = self._setup(False)
        with torch.no_grad():
            out = refiner(rpn_out)
        assert isinstance(out, RefinerOutput)
        b, k = rpn_out.proposals.valid.shape
        assert out.boxes.shape[:2] == (b, k) and out.boxes.shape[2] >= 7
        assert out.scores.shape == (b, k) and out.labels.shape == (b, k)
        assert torch.equal(out.valid, rpn_out.proposals.valid)
        assert torch.equal(out.labels[out.valid], rpn_out.proposals.labels[out.valid])
        assert bool(((out.scores >= 0) & (out.scores <= 1)).all())
        assert bool(torch.isfinite(out.boxes).all())
        assert out.losses == {}

    def test_shapes_train_and_losses(self):
        refiner, gt, rpn_out = self._setup(True)
        out = refiner(rpn_out, gt)
        assert out.boxes.shape[0] == 2 and out.valid.any()
        assert out.losses and all(v.ndim == 0 and torch.isfinite(v) for v in out.losses.values())

    def test_zero_proposals(self):
        refiner, gt, rpn_out = self._setup(False, k=0)
        with torch.no_grad():
            out = refiner(rpn_out)
        assert out.boxes.shape[:2] == (2, 0) and out.valid.shape == (2, 0)
        refiner.train()
        out = refiner(rpn_out, gt)  # ROIs then come from the GT boxes only
        assert all(torch.isfinite(v) for v in out.losses.values())

    def test_all_invalid_proposals(self):
        refiner, gt, rpn_out = self._setup(False)
        p = rpn_out.proposals
        rpn_out = _replace_proposals(rpn_out, p.boxes, p.scores, p.labels, torch.zeros_like(p.valid))
        with torch.no_grad():
            out = refiner(rpn_out)
        assert not out.valid.any() and float(out.scores.abs().sum()) == 0.0
        refiner.train()
        no_gt = GroundTruth(gt.boxes, gt.labels, torch.zeros_like(gt.valid))
        out = refiner(rpn_out, no_gt)  # no ROI at all: finite losses that autograd can go through
        assert not out.valid.any()
        total = sum(out.losses.values())
        assert bool(torch.isfinite(total))
        total.backward()

    def test_rois_without_points(self):
        refiner, gt, rpn_out = self._setup(False)
        p = rpn_out.proposals
        far = p.boxes.clone()
        far[..., 0] += 1000.0  # no feature point anywhere near
        rpn_out = _replace_proposals(rpn_out, far, p.scores, p.labels, p.valid)
        with torch.no_grad():
            out = refiner(rpn_out)
        assert torch.equal(out.valid, p.valid)
        assert bool(torch.isfinite(out.boxes).all()) and bool(torch.isfinite(out.scores).all())

    def test_padding_invariance(self):
        for train in (False, True):
            refiner, gt, rpn_out = self._setup(train)
            p = rpn_out.proposals
            b, k, c = p.boxes.shape
            junk = torch.full((b, 3, c), float("nan"))
            junk[..., 3:6] = -5.0  # garbage in padded slots must not matter
            boxes = torch.cat([p.boxes[:, :2], junk, p.boxes[:, 2:]], dim=1)
            scores = torch.cat([p.scores[:, :2], torch.full((b, 3), 7.0), p.scores[:, 2:]], dim=1)
            labels = torch.cat([p.labels[:, :2], torch.full((b, 3), 99), p.labels[:, 2:]], dim=1)
            valid = torch.cat([p.valid[:, :2], torch.zeros(b, 3, dtype=torch.bool), p.valid[:, 2:]], dim=1)
            padded = _replace_proposals(rpn_out, boxes, scores, labels, valid)
            torch.manual_seed(1)
            a = refiner(rpn_out, gt if train else None)
            torch.manual_seed(1)
            z = refiner(padded, gt if train else None)
            if train:
                for name in a.losses:
                    torch.testing.assert_close(a.losses[name], z.losses[name])
                torch.testing.assert_close(a.boxes, z.boxes)
            else:
                keep = torch.cat([torch.arange(2), torch.arange(5, k + 3)])
                torch.testing.assert_close(z.boxes[:, keep], a.boxes)
                torch.testing.assert_close(z.scores[:, keep], a.scores)
                assert not z.valid[:, 2:5].any()

    def test_gradients_reach_parameters(self):
        refiner, gt, rpn_out = self._setup(True)
        out = refiner(rpn_out, gt)
        sum(out.losses.values()).backward()
        for name, prm in refiner.named_parameters():
            assert prm.grad is not None, name
            assert bool(torch.isfinite(prm.grad).all()), name
            assert float(prm.grad.abs().sum()) > 0, name

    def test_state_dict_round_trip(self):
        refiner, gt, rpn_out = self._setup(False)
        buf = io.BytesIO()
        torch.save(refiner.state_dict(), buf)
        buf.seek(0)
        torch.manual_seed(123)  # a different initialisation
        other = self.make_refiner().eval()
        other.load_state_dict(torch.load(buf, weights_only=True))
        with torch.no_grad():
            a, b = refiner(rpn_out), other(rpn_out)
        torch.testing.assert_close(a.boxes, b.boxes)
        torch.testing.assert_close(a.scores, b.scores)
