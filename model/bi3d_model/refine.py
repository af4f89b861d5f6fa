"""SegRefine (per-plane mask refinement with the left guide) and DispRefine (StereoNet disparity refinement)."""

from __future__ import annotations

import torch
from torch import nn

from .config import ModelConfig
from .layers import BasicBlock, conv2d_lrelu


class SegRefine(nn.Module):
    """[up-sampled logit (1), guide features (G)] at full resolution -> refined logit (no residual)."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.conv1 = nn.Sequential(conv2d_lrelu(1 + cfg.guide_channels, cfg.segrefine_channels, 3, 1, 1))
        self.classif1 = nn.Conv2d(cfg.segrefine_channels, 1, 3, 1, 1, bias=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.classif1(self.conv1(x))


class DispRefine(nn.Module):
    """[normalised disparity (1), left image (3)] -> normalised disparity + residual (StereoNet)."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        c = cfg.disprefine_channels
        self.conv2d_feature = conv2d_lrelu(4, c, 3, 1, 1)
        # "astrous" is the reference's spelling; the checkpoint keys depend on it.
        self.residual_astrous_blocks = nn.ModuleList(
            [BasicBlock(c, d, leaky=True) for d in cfg.disprefine_dilations]
        )
        self.conv2d_out = nn.Conv2d(c, 1, 3, 1, 1, bias=True)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        disp = x[:, :1]
        y = self.conv2d_feature(x)
        for block in self.residual_astrous_blocks:
            y = block(y)
        return self.conv2d_out(y) + disp
