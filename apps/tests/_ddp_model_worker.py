"""Worker for the DDP test on the real model (SECOND + RFE, ``configs/synthetic/apro3d.yaml``).

``torchrun --nproc_per_node 2 _ddp_model_worker.py ddp OUT DATA`` trains 3 steps (3 epochs of 1 step:
2 training frames, 1 per rank) with the app's own trainer and records, per rank and step, the loss
terms and a digest of every parameter, and on rank 0 the parameters themselves.

``python _ddp_model_worker.py oracle OUT DATA`` computes, in one process, what those 2 processes must
compute: per step, rank r's frame goes through the model alone, from rank r's own torch generator
state, and the two gradients are averaged before the clipped AdamW step. BatchNorm is not synchronised
across ranks (no SyncBN), so each rank normalises with its own frame's statistics: one process with
batch 2 is a different computation (BatchNorm over both frames, losses normalised over the batch), not
the oracle. DDP broadcasts rank 0's buffers (BatchNorm running statistics) at each forward, so the
oracle keeps rank 0's buffers too.
"""

import copy
import hashlib
import json
import os
import sys
from pathlib import Path

import numpy as np
import torch

CONFIG = Path(__file__).resolve().parents[2] / "configs" / "synthetic" / "apro3d.yaml"


def config(data: str, batch_size: int):
    from apro3d.app.experiment import load_config

    return load_config(CONFIG, [f"data.root={data}", f"train.batch_size={batch_size}", "train.epochs=3",
                                "train.progress=false", "train.seed=4", "model.refiner.targets.rois_per_frame=16"])


def digest(module: torch.nn.Module) -> str:
    h = hashlib.sha256()
    for name, p in module.named_parameters():
        h.update(name.encode())
        h.update(p.detach().contiguous().numpy().tobytes())
    return h.hexdigest()


def params(module: torch.nn.Module) -> dict:
    return {k: p.detach().clone() for k, p in module.named_parameters()}


def run_ddp(out: Path, data: str) -> None:
    from apro3d.app.trainer import finish_distributed
    from apro3d.app.training import make_trainer

    trainer = make_trainer(config(data, batch_size=2), out)
    rank = trainer.ctx.rank
    record = {"losses": [], "digests": [], "indices": []}
    snapshots = []
    loss_fn, get = trainer.loss_fn, trainer.dataset.get

    def recording_loss(model, batch):
        losses = loss_fn(model, batch)
        record["losses"].append({k: float(v.detach()) for k, v in losses.items()})
        return losses

    def recording_get(index, rng):
        record["indices"].append(int(index))
        return get(index, rng)

    step = trainer.optimizer.step

    def recording_step(*args, **kwargs):
        result = step(*args, **kwargs)
        record["digests"].append(digest(trainer.module))
        if rank == 0:
            snapshots.append(params(trainer.module))
        return result

    trainer.loss_fn, trainer.dataset.get, trainer.optimizer.step = recording_loss, recording_get, recording_step
    trainer.fit()
    (out / f"record_rank{rank}.json").write_text(json.dumps(record))
    if rank == 0:
        torch.save(snapshots, out / "params_ddp.pt")
    finish_distributed()


def run_oracle(out: Path, data: str) -> None:
    from torch.utils.data import DistributedSampler

    from apro3d.app.experiment import collate_for_model, model_loss
    from apro3d.app.trainer import _Len
    from apro3d.app.training import make_trainer

    cfg = config(data, batch_size=2)
    trainer = make_trainer(cfg, out)  # the same seeded initial weights and torch generator state
    module, dataset, seed = trainer.module, trainer.dataset, cfg.train.seed
    module.train()
    samplers = [DistributedSampler(_Len(len(dataset)), num_replicas=2, rank=r, shuffle=True, seed=seed,
                                   drop_last=True) for r in range(2)]
    generators = [torch.get_rng_state(), torch.get_rng_state()]  # every rank seeds torch alike
    record = {"losses": [[], []], "indices": [[], []], "batch2_step1_loss": None}
    snapshots = []

    def frames(epoch, r):
        samplers[r].set_epoch(epoch)
        indices = list(samplers[r])[:1]
        record["indices"][r].extend(indices)
        return collate_for_model([dataset.get(i, np.random.default_rng([seed, epoch, i])) for i in indices],
                                 torch.device("cpu"))

    # what one process with batch 2 would compute at step 1 (the comparison the docstring rules out)
    torch.set_rng_state(generators[0])
    first = []
    for r in range(2):
        samplers[r].set_epoch(0)
        first += [dataset.get(i, np.random.default_rng([seed, 0, i])) for i in list(samplers[r])[:1]]
    batch2 = model_loss(copy.deepcopy(module), collate_for_model(first, torch.device("cpu")))
    record["batch2_step1_loss"] = float(sum(batch2.values()).detach())

    for epoch in range(3):
        trainer.optimizer.zero_grad(set_to_none=True)
        rank0_buffers = None
        for r in range(2):
            torch.set_rng_state(generators[r])
            if r == 1:
                rank0_buffers = {k: b.clone() for k, b in module.named_buffers()}
            losses = model_loss(module, frames(epoch, r))
            record["losses"][r].append({k: float(v.detach()) for k, v in losses.items()})
            (sum(losses.values()) / 2).backward()
            generators[r] = torch.get_rng_state()
        for k, b in module.named_buffers():  # rank 0's statistics are the ones DDP keeps
            b.copy_(rank0_buffers[k])
        torch.nn.utils.clip_grad_norm_(module.parameters(), cfg.optim.grad_norm_clip)
        trainer.optimizer.step()
        trainer.scheduler.step()
        snapshots.append(params(module))
    (out / "record_oracle.json").write_text(json.dumps(record))
    torch.save(snapshots, out / "params_oracle.pt")


if __name__ == "__main__":
    mode, out_dir, data_root = sys.argv[1], Path(sys.argv[2]), sys.argv[3]
    out_dir.mkdir(parents=True, exist_ok=True)
    torch.set_num_threads(int(os.environ.get("OMP_NUM_THREADS", "1")))
    {"ddp": run_ddp, "oracle": run_oracle}[mode](out_dir, data_root)
