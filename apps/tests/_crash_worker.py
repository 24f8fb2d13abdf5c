"""Worker for the crash tests: the tiny model of ``_ddp_worker`` trained 3 epochs of 8 steps, slowly
enough (``SLEEP`` seconds a step) to be killed mid-epoch from outside.

``python _crash_worker.py OUT SLEEP [--resume]``; writes ``OUT/params.pt`` when it finishes.
"""

import os
import sys
import time

import torch
from _ddp_worker import Data, collate, loss_fn

from apro3d.app.optim import OptimConfig
from apro3d.app.trainer import TrainConfig, Trainer


def main():
    out, sleep, resume = sys.argv[1], float(sys.argv[2]), "--resume" in sys.argv[3:]

    def slow_loss(model, batch):
        time.sleep(sleep)
        return loss_fn(model, batch)

    torch.manual_seed(0)
    model = torch.nn.Sequential(torch.nn.Linear(4, 8), torch.nn.Tanh(), torch.nn.Linear(8, 1))
    trainer = Trainer(model, Data(), collate, slow_loss,
                      train=TrainConfig(epochs=3, batch_size=4, seed=3, progress=False),
                      optim=OptimConfig(), out_dir=out, architecture="tiny")
    if resume:
        trainer.resume(os.path.join(out, "last.pt"))
    trainer.fit()
    torch.save(trainer.module.state_dict(), os.path.join(out, "params.pt"))


if __name__ == "__main__":
    main()
