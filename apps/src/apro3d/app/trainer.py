"""The training engine: one-cycle AdamW, grad-norm clipping, JSONL log, checkpoints, exact resume,
and PyTorch's own DistributedDataParallel when launched under ``torchrun``.

Determinism: the sample order of every epoch is a seeded permutation (``DistributedSampler`` with
``seed``; one process is the 1-replica case of the same sampler), so ``torchrun`` with P processes and
a per-process batch of B sees, step by step, the same samples as one process with batch P·B.
Per-sample randomness (augmentation) must come from the ``rng`` the dataset receives, seeded by
(seed, epoch, index), so that resuming and multi-process runs draw identical augmentations; the
model's own randomness (ROI sampling, dropout) uses torch's generator, whose state is checkpointed.

Faults: ``last.pt`` and ``epoch_<k>.pt`` are written whole and fsynced; only the newest
``keep_checkpoints`` epoch checkpoints stay (older ones are removed after a successful save); temporary
files of a save that a kill interrupted are removed when the next trainer starts in the folder; on
resume, ``train_log.jsonl`` is cut back to the checkpoint's step, and its ``time`` goes on from the
checkpoint's, so that a run killed and resumed logs each step once, in order. SIGTERM finishes the
current step, writes ``last.pt`` and returns with ``terminated`` set; ``apro3d train`` then exits with
``TERMINATED_EXIT_CODE`` (128 + 15 = 143, what a shell reports for a process SIGTERM killed).
"""

from __future__ import annotations

import importlib
import json
import math
import os
import re
import signal
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.distributed as dist
from torch.utils.data import DistributedSampler

from ._io import remove_stale_temps, write_text_atomic
from .checkpoint import load_checkpoint, save_checkpoint
from .optim import OptimConfig, build_optimizer

__all__ = ["TrainConfig", "Trainer", "EpochDataset", "distributed_context", "finish_distributed",
           "TrainingTerminated", "TERMINATED_EXIT_CODE", "RUN_FILES", "is_run_file"]

#: the exit status of ``apro3d train`` / ``ablate`` stopped by SIGTERM after writing their checkpoint
TERMINATED_EXIT_CODE = 128 + int(signal.SIGTERM)

#: what a training run writes into its folder (``epoch_<k>.pt`` besides), and nothing else
RUN_FILES = ("last.pt", "train_log.jsonl", "config.yaml")
_EPOCH_CHECKPOINT = re.compile(r"^epoch_(\d+)\.pt$")


def is_run_file(name: str) -> bool:
    """Whether ``name`` is a file a training run writes into its folder."""
    return name in RUN_FILES or _EPOCH_CHECKPOINT.match(name) is not None


class TrainingTerminated(KeyboardInterrupt):
    """Raised where a SIGTERM'd run must stop a larger job (an ablation) after its checkpoint."""


@dataclass(frozen=True)
class TrainConfig:
    epochs: int = 1
    batch_size: int = 2  # total over all processes
    seed: int = 0
    max_minutes: float | None = None  # stop (and checkpoint) once this wall-clock budget is spent
    max_steps: int | None = None  # total optimiser steps of the schedule (default: epochs x steps/epoch)
    log_every: int = 1
    tensorboard: bool = False
    progress: bool = True
    keep_checkpoints: int = 5  # newest epoch_<k>.pt kept besides last.pt (0: only last.pt)
    #: an apro3d checkpoint whose RPN (a one-stage model, or the ``rpn.`` part of a two-stage one, of
    #: the same RPN config) initialises this model's RPN before training
    init_rpn_from: str | None = None
    #: two-stage models: keep the RPN fixed (no gradients, BatchNorm statistics frozen), train the refiner
    freeze_rpn: bool = False

    def __post_init__(self) -> None:
        if type(self.keep_checkpoints) is not int or self.keep_checkpoints < 0:
            raise ValueError(f"keep_checkpoints: expected an integer >= 0, got {self.keep_checkpoints!r}")
        if self.epochs < 1:
            raise ValueError(f"epochs: expected >= 1, got {self.epochs}")
        if self.batch_size < 1:
            raise ValueError(f"batch_size: expected >= 1, got {self.batch_size}")
        if self.max_steps is not None and self.max_steps < 1:
            raise ValueError(f"max_steps: expected >= 1 (or null for epochs x steps per epoch), got {self.max_steps}")
        if self.max_minutes is not None and not (math.isfinite(self.max_minutes) and self.max_minutes > 0):
            raise ValueError(f"max_minutes: expected a finite number > 0 (or null for no budget), "
                             f"got {self.max_minutes}")
        if self.log_every < 1:
            raise ValueError(f"log_every: expected >= 1 (log every N-th step), got {self.log_every}")


class EpochDataset:
    """What the trainer needs from a dataset: ``len`` and ``get(index, rng)`` → one sample."""

    def __len__(self) -> int:  # pragma: no cover - protocol
        raise NotImplementedError

    def get(self, index: int, rng: np.random.Generator) -> Any:  # pragma: no cover - protocol
        raise NotImplementedError


@dataclass
class _Dist:
    rank: int = 0
    world_size: int = 1
    device: torch.device = torch.device("cpu")

    @property
    def is_main(self) -> bool:
        return self.rank == 0


def distributed_context() -> _Dist:
    """Join the process group when launched by ``torchrun`` (NCCL on GPU, gloo on CPU)."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return _Dist(device=torch.device("cuda" if torch.cuda.is_available() else "cpu"))
    use_cuda = torch.cuda.is_available()
    if not dist.is_initialized():
        dist.init_process_group(backend="nccl" if use_cuda else "gloo")
    rank = dist.get_rank()
    if use_cuda:
        local = int(os.environ.get("LOCAL_RANK", "0"))
        torch.cuda.set_device(local)
        device = torch.device("cuda", local)
    else:
        device = torch.device("cpu")
    return _Dist(rank=rank, world_size=dist.get_world_size(), device=device)


def finish_distributed() -> None:
    """Leave the process group cleanly (all ranks meet first); a no-op in a single process.

    Without it gloo's threads can still be alive at interpreter exit and abort the process
    ("terminate called without an active exception") after a successful run.
    """
    if dist.is_available() and dist.is_initialized():
        dist.barrier()
        dist.destroy_process_group()


class Trainer:
    """Train ``model`` on ``dataset`` with ``loss_fn(model, batch) -> {name: scalar tensor}``.

    ``collate(samples, device)`` turns a list of samples into the model's batch. The total loss is the
    sum of the returned terms. Checkpoints (``last.pt`` and ``epoch_<k>.pt``) go to ``out_dir``.
    """

    def __init__(
        self,
        model: torch.nn.Module,
        dataset: EpochDataset,
        collate: Callable[[list[Any], torch.device], Any],
        loss_fn: Callable[[torch.nn.Module, Any], Mapping[str, torch.Tensor]],
        *,
        train: TrainConfig,
        optim: OptimConfig,
        out_dir: str | os.PathLike,
        architecture: str,
        extra_state: Mapping[str, Any] | None = None,
    ) -> None:
        self.ctx = distributed_context()
        if train.batch_size % self.ctx.world_size:
            raise ValueError(f"batch_size: expected a multiple of the {self.ctx.world_size} processes, "
                             f"got {train.batch_size}")
        if len(dataset) == 0:
            raise ValueError("dataset: expected at least one sample, got an empty dataset")
        if train.tensorboard:
            try:
                importlib.import_module("torch.utils.tensorboard")  # needs the optional tensorboard package
            except ImportError:
                raise ValueError("train.tensorboard: true needs the tensorboard package "
                                 "(pip install tensorboard); set it to false or install it") from None
        self.cfg, self.optim_cfg = train, optim
        self.local_batch = train.batch_size // self.ctx.world_size
        self.dataset, self.collate, self.loss_fn = dataset, collate, loss_fn
        self.out_dir = Path(out_dir)
        self.architecture = architecture
        self.extra_state = dict(extra_state or {})
        torch.manual_seed(train.seed)
        self.model = model.to(self.ctx.device)
        self.module = self.model
        if self.ctx.world_size > 1:
            self.model = torch.nn.parallel.DistributedDataParallel(
                self.model, device_ids=[self.ctx.device.index] if self.ctx.device.type == "cuda" else None,
                find_unused_parameters=True)
        self.sampler = DistributedSampler(_Len(len(dataset)), num_replicas=self.ctx.world_size,
                                          rank=self.ctx.rank, shuffle=True, seed=train.seed, drop_last=True)
        self.steps_per_epoch = len(self.sampler) // self.local_batch
        if self.steps_per_epoch < 1:
            raise ValueError(f"batch_size: {train.batch_size} exceeds the {len(dataset)} training samples")
        self.total_steps = train.max_steps or train.epochs * self.steps_per_epoch
        self.optimizer, self.scheduler = build_optimizer(self.model.parameters(), optim, self.total_steps)
        self.epoch = 0
        self.step_in_epoch = 0
        self.global_step = 0
        self._writer = None
        self._stop_requested = False
        self._elapsed_before = 0.0  # seconds spent in fit() by this run before the current fit()
        self._started: float | None = None  # when the current fit() began
        if self.ctx.is_main:
            remove_stale_temps(self.out_dir, is_run_file)

    # ----------------------------------------------------------------------------------------------
    def state(self) -> dict[str, Any]:
        return {
            "architecture": self.architecture,
            "model": self.module.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "scheduler": self.scheduler.state_dict(),
            "epoch": self.epoch,
            "step_in_epoch": self.step_in_epoch,
            "global_step": self.global_step,
            "total_steps": self.total_steps,
            "torch_rng": torch.get_rng_state(),
            "elapsed_seconds": self._elapsed(),
            **self.extra_state,
        }

    def _elapsed(self) -> float:
        running = 0.0 if self._started is None else time.monotonic() - self._started
        return self._elapsed_before + running

    def save(self, name: str = "last.pt") -> Path | None:
        if not self.ctx.is_main:
            return None
        path = self.out_dir / name
        save_checkpoint(path, self.state())
        return path

    def _remove_old_checkpoints(self) -> None:
        """Keep the newest ``keep_checkpoints`` ``epoch_<k>.pt`` (called after a successful save)."""
        if not self.ctx.is_main:
            return
        found = sorted((int(m.group(1)), p) for p in self.out_dir.glob("epoch_*.pt")
                       if (m := _EPOCH_CHECKPOINT.match(p.name)))
        for _, path in found[:max(len(found) - self.cfg.keep_checkpoints, 0)]:
            path.unlink(missing_ok=True)

    def _trim_log(self) -> float | None:
        """Cut ``train_log.jsonl`` back to the resumed step: the killed process logged steps after its
        last checkpoint, which this one trains again. Returns the ``time`` of the last kept record."""
        log = self.out_dir / "train_log.jsonl"
        if not log.is_file():
            return None
        lines = log.read_text().splitlines()
        kept, last_time = [], None
        for line in lines:
            try:
                record = json.loads(line)
            except json.JSONDecodeError:
                continue  # a line the kill cut short
            if isinstance(record, dict) and record.get("step", 0) <= self.global_step:
                kept.append(line)
                last_time = record.get("time", last_time)
        if kept != lines:
            write_text_atomic(log, "".join(line + "\n" for line in kept))
        return last_time

    def resume(self, path: str | os.PathLike) -> None:
        data = load_checkpoint(path, architecture=self.architecture)
        if data.get("total_steps") != self.total_steps:
            raise ValueError(f"{path}: its schedule has {data.get('total_steps')} steps, this run "
                             f"{self.total_steps}; resume with the same config")
        self.module.load_state_dict(data["model"])
        self.optimizer.load_state_dict(data["optimizer"])
        self.scheduler.load_state_dict(data["scheduler"])
        self.epoch, self.step_in_epoch = data["epoch"], data["step_in_epoch"]
        self.global_step = data["global_step"]
        torch.set_rng_state(data["torch_rng"])
        last_logged = self._trim_log() if self.ctx.is_main else None
        # checkpoints written before elapsed_seconds existed: go on from the log's last time
        self._elapsed_before = float(data.get("elapsed_seconds", last_logged or 0.0))

    # ----------------------------------------------------------------------------------------------
    def _log(self, record: dict[str, Any]) -> None:
        if not self.ctx.is_main:
            return
        self.out_dir.mkdir(parents=True, exist_ok=True)
        with open(self.out_dir / "train_log.jsonl", "a") as fh:
            fh.write(json.dumps(record) + "\n")
        if self.cfg.tensorboard:
            if self._writer is None:
                from torch.utils.tensorboard import SummaryWriter  # optional dependency

                self._writer = SummaryWriter(self.out_dir / "tensorboard")
            for key, value in record.items():
                if isinstance(value, float):
                    self._writer.add_scalar(key, value, record["step"])

    def _progress(self, losses: Mapping[str, float], speed: float) -> None:
        if not (self.cfg.progress and self.ctx.is_main):
            return
        done = min(self.global_step / max(self.total_steps, 1), 1.0)  # the whole schedule
        bar = "#" * int(24 * done) + "-" * (24 - int(24 * done))
        loss = losses.get("loss", float("nan"))
        eta = (self.total_steps - self.global_step) / max(speed, 1e-9)
        print(f"\repoch {self.epoch + 1}/{self.cfg.epochs} [{bar}] step {self.global_step}/{self.total_steps}"
              f" loss {loss:.4f} {speed:.2f} it/s ETA {int(eta // 60)}:{int(eta % 60):02d}", end="",
              file=sys.stderr, flush=True)

    def _batches(self, epoch: int, start: int) -> Sequence[list[int]]:
        self.sampler.set_epoch(epoch)
        order = list(self.sampler)
        n = self.steps_per_epoch * self.local_batch
        chunks = [order[i:i + self.local_batch] for i in range(0, n, self.local_batch)]
        return chunks[start:]

    def fit(self) -> dict[str, Any]:
        """Run (or continue) the schedule; returns a summary. Checkpoints on interrupt too."""
        previous = signal.getsignal(signal.SIGTERM)
        if self.ctx.is_main and previous is not None:
            signal.signal(signal.SIGTERM, self._on_sigterm)
        start_time = self._started = time.monotonic()
        budget = None if self.cfg.max_minutes is None else self.cfg.max_minutes * 60.0
        stopped_early = False
        self.model.train()
        try:
            while self.epoch < self.cfg.epochs and self.global_step < self.total_steps:
                tick = time.monotonic()
                for indices in self._batches(self.epoch, self.step_in_epoch):
                    samples = [self.dataset.get(i, np.random.default_rng([self.cfg.seed, self.epoch, i]))
                               for i in indices]
                    batch = self.collate(samples, self.ctx.device)
                    losses = self.loss_fn(self.model, batch)
                    total = sum(losses.values())
                    self.optimizer.zero_grad(set_to_none=True)
                    total.backward()
                    grad_norm = torch.nn.utils.clip_grad_norm_(self.model.parameters(),
                                                               self.optim_cfg.grad_norm_clip)
                    self.optimizer.step()
                    self.scheduler.step()
                    self.step_in_epoch += 1
                    self.global_step += 1
                    now = time.monotonic()
                    values = {k: float(v.detach()) for k, v in losses.items()}
                    values["loss"] = float(total.detach())
                    if self.global_step % self.cfg.log_every == 0:
                        self._log({"step": self.global_step, "epoch": self.epoch, **values,
                                   "grad_norm": float(grad_norm), "lr": self.optimizer.param_groups[0]["lr"],
                                   "time": self._elapsed_before + now - start_time})
                    self._progress(values, self.step_in_epoch / max(now - tick, 1e-9))
                    out_of_time = budget is not None and now - start_time >= budget
                    if self._stop_requested or out_of_time or self.global_step >= self.total_steps:
                        stopped_early = self.step_in_epoch < self.steps_per_epoch or self._stop_requested
                        break
                if stopped_early:
                    break
                self.epoch += 1
                self.step_in_epoch = 0
                self.save(f"epoch_{self.epoch}.pt")
                self.save()
                self._remove_old_checkpoints()
        except KeyboardInterrupt:
            self.save()
            raise
        finally:
            self._elapsed_before, self._started = self._elapsed(), None
            if self.ctx.is_main and previous is not None:
                signal.signal(signal.SIGTERM, previous)
            if self.cfg.progress and self.ctx.is_main:
                print(file=sys.stderr)
        self.save()
        return {"global_step": self.global_step, "epoch": self.epoch, "stopped_early": stopped_early,
                "terminated": self._stop_requested, "seconds": time.monotonic() - start_time,
                "elapsed_seconds": self._elapsed()}

    def _on_sigterm(self, signum, frame) -> None:
        self._stop_requested = True


class _Len:
    """A sized placeholder for DistributedSampler (it only needs ``len``)."""

    def __init__(self, n: int) -> None:
        self.n = n

    def __len__(self) -> int:
        return self.n

