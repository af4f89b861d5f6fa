"""FeatNet (PSMNet-style SPP feature extractor at 1/3 resolution) and FeatNetHR (guide features)."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from .config import ModelConfig
from .layers import BasicBlock, conv2d_relu


class FeatNet(nn.Module):
    """Images [B,3,H,W] in [-1,1] -> features [B,C,H/3,W/3].

    Stride-3 stem, two convs, dilated residual blocks, a spatial pyramid of average pools
    (floor-sized, bilinearly up-sampled back) and a fusion conv (paper supp., reference FeatExtractNetSPP).
    """

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        c = cfg.feat_channels
        s = cfg.feature_stride
        self.firstconv = nn.Sequential(
            conv2d_relu(3, c, 3, s, 1),
            conv2d_relu(c, c, 3, 1, 1),
            conv2d_relu(c, c, 3, 1, 1),
        )
        self.layer1 = nn.Sequential(*[BasicBlock(c, cfg.feat_dilation, leaky=False) for _ in range(cfg.feat_blocks)])
        # branch1 is the coarsest pool (64 in the reference), branch4 the finest (8).
        for i, pool in enumerate(cfg.spp_pools, start=1):
            self.add_module(
                f"branch{i}", nn.Sequential(nn.AvgPool2d((pool, pool), stride=(pool, pool)), conv2d_relu(c, c, 1, 1, 0))
            )
        self.num_branches = len(cfg.spp_pools)
        self.lastconv = nn.Sequential(
            conv2d_relu(c * (1 + self.num_branches), cfg.feat_fuse_channels, 3, 1, 1),
            nn.Conv2d(cfg.feat_fuse_channels, c, 1, 1, 0, bias=False),
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.firstconv(x)
        skip = self.layer1(x)
        size = skip.shape[2:]
        parts = [skip]
        # Concatenation order of the reference: finest pool first (branch4, branch3, branch2, branch1).
        for i in range(self.num_branches, 0, -1):
            b = getattr(self, f"branch{i}")(skip)
            parts.append(F.interpolate(b, size=size, mode="bilinear", align_corners=False))
        return self.lastconv(torch.cat(parts, 1))


class FeatNetHR(nn.Module):
    """Left image [B,3,H,W] -> full-resolution guide features [B,G,H,W] for SegRefine (computed once per pair)."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        g = cfg.guide_channels
        self.conv1 = nn.Sequential(
            conv2d_relu(3, g, 3, 1, 1),
            conv2d_relu(g, g, 3, 1, 1),
            nn.Conv2d(g, g, 1, 1, 0, bias=False),
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.conv1(x)
