"""The spconv boundary: lazy import, version check, conv algorithm per device, CPU-backward shim, layouts."""

from __future__ import annotations

import subprocess
import sys
import types

import pytest
import torch

from apro3d.voxel_backbones import spconv_backend as sb


def test_package_import_does_not_import_spconv_or_numba_cuda():
    code = ("import sys, apro3d.voxel_backbones as vb, apro3d.voxel_backbones.presets; "
            "print(sorted(m for m in sys.modules if m.split('.')[0] == 'spconv' or m == 'numba.cuda'))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


@pytest.mark.parametrize("version", ["2.3.6", "2.3.0", "2.3.99+cu120"])
def test_version_check_accepts_2_3(version):
    sb.check_spconv_version(version)


@pytest.mark.parametrize("version", ["1.2.1", "2.2.6", "2.4.0", "3.0.0"])
def test_version_check_rejects_others(version):
    with pytest.raises(ValueError, match="spconv version"):
        sb.check_spconv_version(version)


def _tiny_net():
    return sb.SparseSequential(sb.subm_conv3d(4, 8, 3, padding=1, indice_key="a"), torch.nn.BatchNorm1d(8),
                               torch.nn.ReLU(), sb.sparse_conv3d(8, 6, 3, stride=2, padding=1))


def _grads(seed=0):
    torch.manual_seed(seed)
    idx = torch.tensor([[0, 1, 1, 1], [0, 2, 2, 2], [0, 1, 2, 1], [1, 3, 0, 4]], dtype=torch.int32)
    feats = torch.randn(4, 4, requires_grad=True)
    net = _tiny_net()
    sb.use_conv_algo_for(net, feats.device)
    y = net(sb.sparse_tensor(feats, idx, [5, 5, 5], 2))
    (y.features * torch.arange(y.features.numel()).view_as(y.features)).sum().backward()
    return feats.grad.clone(), net[0].weight.grad.clone(), net[3].weight.grad.clone()


def _python_backward_path(monkeypatch):
    """Force spconv's pure-python backward (the one CPU-only spconv builds always take)."""
    sb.spconv_module()
    from spconv.pytorch import ops

    monkeypatch.setattr(ops, "GEMM_CPP", None)
    return ops


@pytest.mark.skipif(torch.cuda.is_available(), reason="the unshimmed failure only exists where torch has no CUDA")
def test_cpu_backward_fails_without_shim_on_python_path(monkeypatch):
    ops = _python_backward_path(monkeypatch)
    monkeypatch.setattr(ops, "indice_conv_backward", ops.indice_conv_backward.original)
    # torch's CPU build asserts "Torch not compiled with CUDA enabled"; its CUDA build (PyPI's default wheel)
    # on a machine without a GPU raises RuntimeError "Found no NVIDIA driver"
    with pytest.raises((AssertionError, RuntimeError), match="CUDA|NVIDIA driver"):
        _grads()


def test_cpu_backward_with_shim_matches_cpp_path(monkeypatch):
    reference = _grads()  # C++ GEMM path of the cu120 wheel
    _python_backward_path(monkeypatch)
    shimmed = _grads()
    for a, b in zip(reference, shimmed, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6)
    assert any(g.abs().sum() > 0 for g in shimmed)


def test_shim_dispatches_cuda_tensors_to_the_original(monkeypatch):
    sb.spconv_module()
    from spconv.pytorch import ops

    shim = ops.indice_conv_backward
    assert shim._apro3d_cpu_shim
    calls = []
    monkeypatch.setattr(shim, "original", lambda *a, **k: calls.append("original"))
    monkeypatch.setattr(shim, "cpu_variant", lambda *a, **k: calls.append("cpu"))
    shim(types.SimpleNamespace(is_cuda=True), None)
    shim(torch.zeros(1), None)
    assert calls == ["original", "cpu"]


def test_shim_is_installed_once():
    sb.spconv_module()
    from spconv.pytorch import ops

    before = ops.indice_conv_backward
    sb.install_cpu_backward_shim()
    assert ops.indice_conv_backward is before
    assert not getattr(before.original, "_apro3d_cpu_shim", False)


def test_cpu_variant_reads_module_globals_live(monkeypatch):
    sb.spconv_module()
    from spconv.pytorch import ops

    g = ops.indice_conv_backward.cpu_variant.__globals__
    assert g["get_current_stream"]() == 0
    monkeypatch.setattr(ops, "GEMM_CPP", "sentinel")
    assert g["GEMM_CPP"] == "sentinel"


def test_conv_algo_per_device():
    from spconv.core import ConvAlgo

    net = _tiny_net()
    sb.use_conv_algo_for(net, torch.device("cpu"))
    assert {m.algo for m in net.modules() if sb.is_sparse_conv(m)} == {ConvAlgo.Native}
    # setting the algorithm needs no GPU: it is an attribute read when indices are built
    sb.use_conv_algo_for(net, torch.device("cuda"))
    assert {m.algo for m in net.modules() if sb.is_sparse_conv(m)} == {ConvAlgo.MaskImplicitGemm}
    assert sb.conv_algo_for("cpu") == ConvAlgo.Native


@pytest.mark.needs_cuda
def test_cuda_forward_backward_uses_original_backward():
    idx = torch.tensor([[0, 1, 1, 1], [0, 2, 2, 2]], dtype=torch.int32, device="cuda")
    feats = torch.randn(2, 4, device="cuda", requires_grad=True)
    net = _tiny_net().cuda()
    sb.use_conv_algo_for(net, feats.device)
    net(sb.sparse_tensor(feats, idx, [5, 5, 5], 1)).features.sum().backward()
    assert feats.grad is not None and feats.grad.is_cuda


def test_weight_layout_round_trip_and_index_map():
    w2 = torch.arange(2 * 3 * 1 * 1 * 5, dtype=torch.float32).reshape(2, 3, 1, 1, 5)  # (out, k0, k1, k2, in)
    w1 = sb.spconv2_to_spconv1(w2)
    assert w1.shape == (3, 1, 1, 5, 2)
    for o in range(2):
        for k in range(3):
            for i in range(5):
                assert w1[k, 0, 0, i, o] == w2[o, k, 0, 0, i]
    torch.testing.assert_close(sb.spconv1_to_spconv2(w1), w2)
    with pytest.raises(ValueError, match="5-D"):
        sb.spconv1_to_spconv2(torch.zeros(3, 3))


@pytest.mark.parametrize("factory", ["subm", "spconv"])
def test_conv_bias_on_cpu_in_eval_mode_equals_conv_plus_bias(factory):
    torch.manual_seed(1)
    make = (lambda bias: sb.subm_conv3d(4, 6, 3, padding=1, bias=bias)) if factory == "subm" else \
        (lambda bias: sb.sparse_conv3d(4, 6, 3, stride=2, padding=1, bias=bias))
    with_bias, without = make(True), make(False)
    without.weight.data.copy_(with_bias.weight.data)
    with torch.no_grad():
        with_bias.bias.uniform_(-1, 1)
    idx = torch.tensor([[0, 1, 1, 1], [0, 2, 2, 2], [0, 3, 1, 2]], dtype=torch.int32)
    feats = torch.randn(3, 4)
    for m in (with_bias, without):
        sb.use_conv_algo_for(m, feats.device)
        m.eval()
    with torch.no_grad():
        a = with_bias(sb.sparse_tensor(feats, idx, [5, 5, 5], 1))
        b = without(sb.sparse_tensor(feats, idx, [5, 5, 5], 1))
    torch.testing.assert_close(a.features, b.features + with_bias.bias)
    assert torch.equal(a.indices, b.indices)
