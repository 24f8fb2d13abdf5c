"""``SharedMLP``'s channel-last forward against the layers it holds run as torch runs them
(``nn.Sequential.forward``: 1x1 ``Conv2d``, ``BatchNorm2d`` over (B, C, S, K), ReLU): outputs,
gradients of input and every parameter, and the BatchNorm running statistics, in training and eval."""

from __future__ import annotations

import copy

import pytest

torch = pytest.importorskip("torch")

from torch import nn  # noqa: E402

from apro3d.box_ops.pointnet import SharedMLP  # noqa: E402


def _as_convolutions(mlp: SharedMLP, x):
    return nn.Sequential.forward(mlp, x)


@pytest.mark.parametrize("norm", [True, False])
@pytest.mark.parametrize("shape", [(2, 6, 5, 7), (3, 4, 1, 16), (1, 9, 8, 1)])
def test_channel_last_forward_equals_the_convolutions(norm, shape):
    torch.manual_seed(0)
    mlp = SharedMLP([shape[1], 16, 8], norm=norm)
    ref = copy.deepcopy(mlp)
    for m in (mlp, ref):
        for p in m.parameters():  # BatchNorm's affine away from (1, 0), so that a wrong axis shows
            nn.init.normal_(p)
    ref.load_state_dict(mlp.state_dict())
    for step in range(3):  # training: batch statistics and running-stat updates, three times
        x = torch.randn(*shape, dtype=torch.float64) * 3 + 1
        xa, xb = x.clone().requires_grad_(), x.clone().requires_grad_()
        mlp.double().train()
        ref.double().train()
        out, want = mlp(xa), _as_convolutions(ref, xb)
        assert out.shape == want.shape == (shape[0], 8, shape[2], shape[3])
        torch.testing.assert_close(out, want, rtol=1e-10, atol=1e-10)
        g = torch.randn_like(want)
        out.backward(g)
        want.backward(g)
        torch.testing.assert_close(xa.grad, xb.grad, rtol=1e-10, atol=1e-10)
        for (name, p), (_, q) in zip(mlp.named_parameters(), ref.named_parameters(), strict=True):
            torch.testing.assert_close(p.grad, q.grad, rtol=1e-10, atol=1e-10, msg=f"{name} at step {step}")
            p.grad = q.grad = None
    for (name, a), (_, b) in zip(mlp.state_dict().items(), ref.state_dict().items(), strict=True):
        torch.testing.assert_close(a, b, rtol=1e-12, atol=0, msg=name)
    mlp.eval()
    ref.eval()
    x = torch.randn(*shape, dtype=torch.float64)
    torch.testing.assert_close(mlp(x), _as_convolutions(ref, x), rtol=1e-10, atol=1e-10)


def test_state_dict_keys_stay_openpcdets():
    assert list(SharedMLP([4, 8, 8]).state_dict()) == [
        "0.weight", "1.weight", "1.bias", "1.running_mean", "1.running_var", "1.num_batches_tracked",
        "3.weight", "4.weight", "4.bias", "4.running_mean", "4.running_var", "4.num_batches_tracked"]
