"""``cuda_launch``: the device and stream every CUDA kernel is launched on, and CPU-source twins.

The numba simulator offers one device only, so the device/stream choice is tested with recording
stand-ins for torch's and numba's CUDA calls (tensors that report a chosen CUDA device); the
kernels themselves run under the simulator in the ``*_cuda_sim`` tests, through the same twins.
"""

from __future__ import annotations

import contextlib
import os
import subprocess
import sys
import textwrap
from types import SimpleNamespace

import pytest
import torch

from apro3d.box_ops import cuda_launch


class _OnDevice(torch.Tensor):
    """A CPU tensor that reports a CUDA device (the launcher reads ``.device`` only)."""

    reported: torch.device

    @property
    def device(self):  # noqa: D401 - mirrors torch.Tensor.device
        return self.reported


def on(device: str, n: int = 3) -> torch.Tensor:
    t = torch.Tensor._make_subclass(_OnDevice, torch.arange(float(n)))
    t.reported = torch.device(device)
    return t


class Recorder:
    """Stand-ins for ``numba.cuda`` and torch's CUDA device/stream calls, logging each use."""

    def __init__(self, current_device: int = 0):
        self.log: list[tuple] = []
        self.current = current_device
        rec = self

        class Gpus:
            def __getitem__(self, index):
                @contextlib.contextmanager
                def ctx():
                    rec.log.append(("numba_gpu", index))
                    yield

                return ctx()

        self.numba = SimpleNamespace(
            gpus=Gpus(),
            external_stream=lambda handle: rec.log.append(("external_stream", handle)) or ("stream", handle),
            as_cuda_array=lambda t, sync=True: rec.log.append(("as_cuda_array", t.data_ptr(), sync))
            or ("array", t.data_ptr()),
        )

    def install(self, monkeypatch):
        rec = self
        monkeypatch.setattr(cuda_launch, "_numba_cuda", lambda: rec.numba)

        @contextlib.contextmanager
        def torch_device(index):
            rec.log.append(("torch_device", index))
            yield

        monkeypatch.setattr(torch.cuda, "device", torch_device)
        monkeypatch.setattr(torch.cuda, "current_device", lambda: rec.current)

        def current_stream(device=None):
            rec.log.append(("current_stream", device))
            return SimpleNamespace(cuda_stream=1000 + int(device))

        monkeypatch.setattr(torch.cuda, "current_stream", current_stream)
        return self


def test_device_comes_from_the_tensors_not_the_current_device(monkeypatch):
    rec = Recorder(current_device=0).install(monkeypatch)
    a, out = on("cuda:1"), on("cuda:1", 2)
    calls = []
    cuda_launch.launch_torch(lambda *args, stream, **kw: calls.append((args, kw, stream)), a, 0.5, out, flag=True)
    # torch and numba both switch to GPU 1; the stream is GPU 1's current torch stream
    assert ("torch_device", 1) in rec.log and ("numba_gpu", 1) in rec.log
    assert ("current_stream", 1) in rec.log and ("external_stream", 1001) in rec.log
    assert not any(e[0] in ("torch_device", "numba_gpu") and e[1] == 0 for e in rec.log)
    # zero-copy and no synchronisation: every tensor handed over with sync=False, in place
    assert [e for e in rec.log if e[0] == "as_cuda_array"] == [
        ("as_cuda_array", a.data_ptr(), False), ("as_cuda_array", out.data_ptr(), False)]
    (args, kw, stream), = calls
    assert args == (("array", a.data_ptr()), 0.5, ("array", out.data_ptr())) and kw == {"flag": True}
    assert stream == ("stream", 1001)


def test_keyword_tensors_are_converted_and_decide_the_device_too(monkeypatch):
    rec = Recorder(current_device=0).install(monkeypatch)
    out = on("cuda:2")
    got = {}
    cuda_launch.launch_torch(lambda n, *, out, stream: got.update(n=n, out=out, stream=stream), 4, out=out)
    assert got == {"n": 4, "out": ("array", out.data_ptr()), "stream": ("stream", 1002)}
    assert ("numba_gpu", 2) in rec.log


def test_bare_cuda_device_means_the_current_one(monkeypatch):
    Recorder(current_device=3).install(monkeypatch)
    assert cuda_launch.launch_device((on("cuda"), on("cuda:3"))) == 3


def test_launch_device_errors_name_the_arguments(monkeypatch):
    Recorder().install(monkeypatch)
    with pytest.raises(ValueError, match=r"one CUDA device, got args\[0\] on cuda:0, args\[2\] on cuda:1"):
        cuda_launch.launch_device((on("cuda:0"), 1, on("cuda:1")))
    with pytest.raises(ValueError, match=r"out: expected a CUDA tensor, got one on cpu"):
        cuda_launch.launch_device((on("cuda:0"),), {"out": torch.zeros(2)})
    with pytest.raises(ValueError, match="at least one torch CUDA tensor"):
        cuda_launch.launch_device((1, 2.0))


def test_device_twin_rejects_a_plain_function():
    with pytest.raises(TypeError, match="cpu_function: expected a numba.njit function, got function"):
        cuda_launch.device_twin(lambda x: x)


TWIN_SCRIPT = textwrap.dedent(
    """
    import numpy as np
    from numba import config, cuda
    assert config.ENABLE_CUDASIM
    from apro3d.box_ops.cuda_launch import device_twin
    from apro3d.box_ops.inside import in_box_frame
    from apro3d.box_ops.points import _box_params_numpy, _inside

    twin = device_twin(_inside)
    # the helper _inside calls was swapped for its twin, not left as the CPU function
    assert twin.py_func.__globals__["in_box_frame"] is device_twin(in_box_frame)
    assert device_twin(_inside) is twin  # built once

    @cuda.jit
    def kernel(xyz, params, out):
        i = cuda.grid(1)
        if i < xyz.shape[0]:
            out[i] = 1 if twin(xyz[i, 0], xyz[i, 1], xyz[i, 2], params, 0) else 0

    rng = np.random.default_rng(0)
    xyz = rng.uniform([-0.5, -0.5, -1.0], [2.5, 1.5, 1.0], (64, 3))
    params = _box_params_numpy(np.array([[1.0, 0.5, 0.0, 2.0, 1.0, 1.0, 0.6]]), np.zeros(3))
    out = np.zeros(64, np.int64)
    kernel[1, 64](xyz, params, out)
    cpu = np.array([_inside(x, y, z, params, 0) for x, y, z in xyz], np.int64)
    assert (out == cpu).all() and cpu.sum() >= 5 and (cpu == 0).sum() >= 5, (out, cpu)
    print("OK")
    """
)


def test_device_twin_under_the_simulator_equals_the_cpu_function():
    env = dict(os.environ, NUMBA_ENABLE_CUDASIM="1")
    res = subprocess.run([sys.executable, "-c", TWIN_SCRIPT], env=env, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0 and res.stdout.strip().endswith("OK"), res.stdout + res.stderr
