"""Conv building blocks shared by the Bi3D networks.

Each block is an `nn.Sequential` whose first element is the convolution, so state-dict keys come out
as `<block>.0.weight` exactly as in the reference checkpoints. No BatchNorm anywhere (paper, supp.).
"""

from __future__ import annotations

from torch import nn


def conv2d(cin: int, cout: int, k: int = 3, stride: int = 1, pad: int = 1, dilation: int = 1) -> nn.Sequential:
    """Conv2d with bias; dilated convs pad by their dilation (reference `conv2d`)."""
    padding = dilation if dilation > 1 else pad
    return nn.Sequential(nn.Conv2d(cin, cout, k, stride, padding, dilation, bias=True))


def conv2d_relu(cin: int, cout: int, k: int = 3, stride: int = 1, pad: int = 1, dilation: int = 1) -> nn.Sequential:
    padding = dilation if dilation > 1 else pad
    return nn.Sequential(nn.Conv2d(cin, cout, k, stride, padding, dilation, bias=True), nn.ReLU(inplace=True))


def conv2d_lrelu(cin: int, cout: int, k: int = 3, stride: int = 1, pad: int = 1, dilation: int = 1) -> nn.Sequential:
    padding = dilation if dilation > 1 else pad
    return nn.Sequential(nn.Conv2d(cin, cout, k, stride, padding, dilation, bias=True), nn.LeakyReLU(0.1, inplace=True))


def conv3d_relu(cin: int, cout: int, k: int = 3, stride: int = 1) -> nn.Sequential:
    return nn.Sequential(nn.Conv3d(cin, cout, k, stride, (k - 1) // 2, bias=True), nn.ReLU(inplace=True))


def deconv3d_relu(cin: int, cout: int, k: int = 3, stride: int = 2) -> nn.Sequential:
    """Exact x2 up-sampling: ConvTranspose3d(k3, s2, p1, output_padding 1)."""
    return nn.Sequential(
        nn.ConvTranspose3d(cin, cout, k, stride, padding=1, output_padding=1, bias=True), nn.ReLU(inplace=True)
    )


class BasicBlock(nn.Module):
    """Residual block: conv+act, conv, identity add, no activation after the add (reference)."""

    def __init__(self, channels: int, dilation: int, leaky: bool) -> None:
        super().__init__()
        first = conv2d_lrelu if leaky else conv2d_relu
        self.conv1 = first(channels, channels, 3, 1, 1, dilation)
        self.conv2 = conv2d(channels, channels, 3, 1, 1, dilation)

    def forward(self, x):
        return self.conv2(self.conv1(x)) + x
