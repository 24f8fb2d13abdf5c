"""How every numba.cuda kernel of the project meets torch: one launcher, and CUDA twins of CPU code.

``launch_torch(launcher, *args, **kwargs)`` runs a launcher written for numba device arrays (the
form the simulator tests call) on torch CUDA tensors:

- the device is the one the tensor arguments live on (all of them, or a ``ValueError`` naming the
  arguments), never whichever device happens to be current — under DDP each rank's tensors sit on
  their own GPU;
- the stream is torch's current stream *of that device*, so the kernel is queued after whatever
  produced the tensors and before whatever reads the outputs, with no synchronisation;
- tensors go over zero-copy through ``__cuda_array_interface__`` with ``sync=False`` (the
  interface's own stream sync would wait on the very stream the kernel joins).

``device_twin(cpu_function)`` compiles the Python source of an ``njit`` helper as a CUDA device
function; the ``njit`` helpers it calls are swapped for their own twins, so one source gives the
CPU and the GPU result (numba.cuda contracts no multiply-adds unless ``fastmath``: the same float64
formulas round the same way).

This module imports ``numba.cuda`` only inside its functions: it is loaded on a kernel's first CUDA
use, never by ``import apro3d.box_ops``.
"""

from __future__ import annotations

import functools
import types
from collections.abc import Callable
from typing import Any

__all__ = ["launch_device", "launch_torch", "device_twin"]


def _numba_cuda():
    from numba import cuda

    return cuda


def launch_device(args: tuple, kwargs: dict | None = None) -> int:
    """Index of the CUDA device that every torch tensor among ``args`` / ``kwargs`` lives on.

    A tensor on the bare ``cuda`` device (no index) means torch's current device. Raises
    ``ValueError`` when there is no tensor, a tensor is not on CUDA, or they are on different GPUs.
    """
    import torch

    named = [(f"args[{i}]", a) for i, a in enumerate(args)]
    named += [(k, v) for k, v in (kwargs or {}).items()]
    devices = {}
    for name, value in named:
        if isinstance(value, torch.Tensor):
            if value.device.type != "cuda":
                raise ValueError(f"{name}: expected a CUDA tensor, got one on {value.device}")
            index = value.device.index if value.device.index is not None else torch.cuda.current_device()
            devices.setdefault(index, name)
    if not devices:
        raise ValueError("args: expected at least one torch CUDA tensor to take the device from, got none")
    if len(devices) > 1:
        where = ", ".join(f"{name} on cuda:{index}" for index, name in sorted(devices.items()))
        raise ValueError(f"args: expected tensors on one CUDA device, got {where}")
    return next(iter(devices))


def launch_torch(launcher: Callable[..., None], *args: Any, **kwargs: Any) -> None:
    """``launcher(*args, **kwargs, stream=s)`` with every torch tensor passed as a numba device array.

    The kernel runs on the tensors' GPU and on torch's current stream of that GPU (see the module
    docstring). Inputs are made contiguous (a no-op when they are); outputs must be contiguous
    tensors, which the launcher writes in place.
    """
    import torch

    cuda = _numba_cuda()
    index = launch_device(args, kwargs)

    def convert(a):
        return cuda.as_cuda_array(a.detach().contiguous(), sync=False) if isinstance(a, torch.Tensor) else a

    with torch.cuda.device(index), cuda.gpus[index]:
        stream = cuda.external_stream(torch.cuda.current_stream(index).cuda_stream)
        launcher(*[convert(a) for a in args], **{k: convert(v) for k, v in kwargs.items()}, stream=stream)


def _is_cpu_dispatcher(obj: Any) -> bool:
    from numba.core.registry import CPUDispatcher

    return isinstance(obj, CPUDispatcher)


@functools.cache
def device_twin(cpu_function: Any, inline: bool = True):
    """The CUDA device function compiled from an ``njit`` function's Python source.

    Every global of that source that is itself an ``njit`` function is replaced by its twin (built
    the same way), so helpers shared by CPU kernels are shared by the CUDA kernels too.
    """
    if not _is_cpu_dispatcher(cpu_function):
        raise TypeError(f"cpu_function: expected a numba.njit function, got {type(cpu_function).__name__}")
    py = cpu_function.py_func
    names = py.__code__.co_names
    swapped = {n: device_twin(py.__globals__[n]) for n in names
               if n in py.__globals__ and _is_cpu_dispatcher(py.__globals__[n])}
    if swapped:
        py = types.FunctionType(py.__code__, {**py.__globals__, **swapped}, py.__name__, py.__defaults__,
                                py.__closure__)
    return _numba_cuda().jit(device=True, inline=inline)(py)
