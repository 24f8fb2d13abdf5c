"""DDP on the real model: SECOND + RFE (``configs/synthetic/apro3d.yaml``) under ``torchrun
--nproc_per_node 2`` (gloo, CPU), 3 steps of one frame per rank, against a one-process oracle.

What "equal to a single process" means here: the model has BatchNorm and the trainer does not convert
it to SyncBatchNorm, so each rank normalises with its own frame's statistics, and each rank's losses
are normalised over its own frame (positive anchors, sampled ROIs). Two ranks with one frame each are
therefore *not* one process with batch 2 (the test shows that they differ); they are one process that
passes each rank's frame through the model alone, from that rank's torch generator state, averages
the two gradients and takes the clipped AdamW step. That computation is the oracle
(``_ddp_model_worker.py oracle``); gradients scaled by 1/2 and summed in either order are the same
floats, so the weights and losses must agree bit for bit, and the ranks must hold identical weights
after every step.
"""

from __future__ import annotations

import json
import math
import socket
import subprocess
import sys
from pathlib import Path

import pytest
import torch

WORKER = Path(__file__).with_name("_ddp_model_worker.py")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.slow
def test_two_ranks_on_the_real_model_hold_identical_weights_and_match_the_oracle(tmp_path, tiny_world):
    data = tiny_world
    ddp, oracle = tmp_path / "ddp", tmp_path / "oracle"
    # a static rendezvous on the loopback address, not --standalone: that one rendezvouses on the
    # machine's hostname and waits forever where the hostname does not resolve (a chroot, a container
    # without it in /etc/hosts: measured in the Debian root of tools/fresh_machine.sh)
    for args in ([sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2",
                  "--master_addr", "127.0.0.1", "--master_port", str(_free_port()),
                  str(WORKER), "ddp", str(ddp), str(data)],
                 [sys.executable, str(WORKER), "oracle", str(oracle), str(data)]):
        out = subprocess.run(args, capture_output=True, text=True, timeout=600)
        assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-3000:]
    r0, r1 = (json.loads((ddp / f"record_rank{r}.json").read_text()) for r in range(2))
    one = json.loads((oracle / "record_oracle.json").read_text())

    # the ranks hold identical weights after each of the 3 steps
    assert len(r0["digests"]) == 3 and r0["digests"] == r1["digests"]
    # each rank saw its share of the data, the two shares together every frame, as the oracle did
    assert (r0["indices"], r1["indices"]) == tuple(one["indices"])
    assert all({a, b} == {0, 1} for a, b in zip(r0["indices"], r1["indices"], strict=True))

    # one process with batch 2 is another computation (BatchNorm over both frames)
    mean_step1 = (sum(r0["losses"][0].values()) + sum(r1["losses"][0].values())) / 2
    assert not math.isclose(mean_step1, one["batch2_step1_loss"], rel_tol=1e-4)

    # every loss term of every rank and step, and the weights after each step, equal the oracle's
    steps_ddp = torch.load(ddp / "params_ddp.pt", weights_only=True)
    steps_one = torch.load(oracle / "params_oracle.pt", weights_only=True)
    assert any(not torch.equal(steps_ddp[0][k], steps_ddp[2][k]) for k in steps_ddp[0]), "weights did not move"
    def worst(step):
        return max(abs(got[step][k] - want[step][k]) / max(abs(want[step][k]), 1e-12)
                   for got, want in ((r0["losses"], one["losses"][0]), (r1["losses"], one["losses"][1]))
                   for k in want[step])

    # bit for bit: the one-process oracle once normalised BatchNorm on 2 torch threads while the ranks'
    # first step ran on 1 (2.9e-6 relative at step 1, 0.5 by step 3), because the first numba kernel
    # call (ROI pooling) moved torch to numba's thread count; box_ops.numba_threads keeps torch's
    assert all(worst(s) == 0 for s in range(3)), (
        f"DDP and the one-process oracle differ by {worst(0):.3g} relative at step 1, {worst(2):.3g} at step 3")
    for got, want in zip(steps_ddp, steps_one, strict=True):
        for key in want:
            torch.testing.assert_close(got[key], want[key], rtol=0, atol=0, msg=key)
