import pytest
import torch
from torch import nn

from apro3d.app.precise_bn import recalibrate_batchnorm


def test_running_stats_become_the_average_of_batch_statistics():
    torch.manual_seed(0)
    net = nn.Sequential(nn.Linear(3, 4), nn.BatchNorm1d(4, momentum=0.01), nn.ReLU(), nn.Linear(4, 2))
    batches = [torch.randn(8, 3) * (i + 1) + i for i in range(5)]
    with torch.no_grad():
        hidden = [net[0](b) for b in batches]
    want_mean = torch.stack([h.mean(0) for h in hidden]).mean(0)
    want_var = torch.stack([h.var(0, unbiased=True) for h in hidden]).mean(0)
    net.eval()
    weights = [p.clone() for p in net.parameters()]
    n = recalibrate_batchnorm(net, batches, lambda m, b: m(b))
    assert n == 5 and not net.training
    bn = net[1]
    torch.testing.assert_close(bn.running_mean, want_mean)
    torch.testing.assert_close(bn.running_var, want_var)
    assert bn.momentum == 0.01
    for a, b in zip(weights, net.parameters(), strict=True):
        assert torch.equal(a, b)


def test_needs_a_batch():
    with pytest.raises(ValueError, match="at least one batch"):
        recalibrate_batchnorm(nn.BatchNorm1d(2), [], lambda m, b: m(b))
