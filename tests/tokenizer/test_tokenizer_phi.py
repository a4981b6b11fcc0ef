"""Phi against hand computations: h -> (1 - a) h + a conv3x3(h), with known conv weights."""

from __future__ import annotations

import pytest
import torch

from occtens.tokenizer.quantizer import Phi

H0 = [[1.0, 2.0], [3.0, 4.0]]


def _box_phi(ratio: float) -> Phi:
    """One channel, a 3x3 kernel of ones and bias 0.5: on a 2x2 input every output of the conv is
    the sum of the four values + 0.5 (the zero-padded window covers the whole input) = 10.5."""
    phi = Phi(1, ratio)
    with torch.no_grad():
        phi.conv.weight.fill_(1.0)
        phi.conv.bias.fill_(0.5)
    return phi


@pytest.mark.parametrize("ratio, want", [
    (0.0, H0),                                   # the code unchanged
    (0.5, [[5.75, 6.25], [6.75, 7.25]]),         # (h + 10.5) / 2
    (1.0, [[10.5, 10.5], [10.5, 10.5]]),         # the conv alone
])
def test_phi_box_kernel(ratio, want):
    out = _box_phi(ratio)(torch.tensor([[H0]]))
    torch.testing.assert_close(out, torch.tensor([[want]]), rtol=0, atol=1e-6)


def test_phi_mixing_kernel_at_a_quarter():
    """Two channels, centre taps only: conv0 = 2 h1, conv1 = -h0 + 1; out = 0.75 h + 0.25 conv."""
    phi = Phi(2, 0.25)
    with torch.no_grad():
        phi.conv.weight.zero_()
        phi.conv.weight[0, 1, 1, 1] = 2.0
        phi.conv.weight[1, 0, 1, 1] = -1.0
        phi.conv.bias.copy_(torch.tensor([0.0, 1.0]))
    h = torch.tensor([[H0, [[0.0, 1.0], [-1.0, 2.0]]]])
    # by hand: out0 = 0.75 [[1, 2], [3, 4]] + 0.25 [[0, 2], [-2, 4]]
    #          out1 = 0.75 [[0, 1], [-1, 2]] + 0.25 [[0, -1], [-2, -3]]
    want = torch.tensor([[[[0.75, 2.0], [1.75, 4.0]], [[0.0, 0.5], [-1.25, 0.75]]]])
    torch.testing.assert_close(phi(h), want, rtol=0, atol=1e-6)
