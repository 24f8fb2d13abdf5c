"""Worker for the DDP test: trains a tiny model for a few steps and saves its parameters per rank.

Run as ``torchrun --nproc_per_node P _ddp_worker.py OUT BATCH STEPS`` or plainly (one process).
"""

import os
import sys

import numpy as np
import torch

from apro3d.app.optim import OptimConfig
from apro3d.app.trainer import TrainConfig, Trainer, finish_distributed


class Data:
    def __init__(self):
        g = np.random.default_rng(123)
        self.x = g.normal(size=(32, 4)).astype(np.float32)
        self.y = (self.x @ np.array([1.0, -2.0, 0.5, 3.0], np.float32))[:, None]

    def __len__(self):
        return len(self.x)

    def get(self, index, rng):
        # per-sample augmentation noise from the trainer's (seed, epoch, index) generator
        return self.x[index] + rng.normal(0, 0.01, 4).astype(np.float32), self.y[index]


def collate(samples, device):
    x = torch.from_numpy(np.stack([s[0] for s in samples])).to(device)
    y = torch.from_numpy(np.stack([s[1] for s in samples])).to(device)
    return x, y


def loss_fn(model, batch):
    x, y = batch
    return {"mse": torch.nn.functional.mse_loss(model(x), y)}


def main():
    out, batch, steps = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])
    torch.manual_seed(0)
    model = torch.nn.Sequential(torch.nn.Linear(4, 8), torch.nn.Tanh(), torch.nn.Linear(8, 1))
    trainer = Trainer(model, Data(), collate, loss_fn,
                      train=TrainConfig(epochs=1, batch_size=batch, seed=7, max_steps=steps, progress=False),
                      optim=OptimConfig(), out_dir=out, architecture="tiny")
    trainer.fit()
    rank = int(os.environ.get("RANK", "0"))
    torch.save({k: v.detach().clone() for k, v in trainer.module.state_dict().items()},
               os.path.join(out, f"params_rank{rank}.pt"))
    finish_distributed()


if __name__ == "__main__":
    main()
