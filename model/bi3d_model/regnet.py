"""RegNet3D: GC-Net style 3D hourglass over the SegNet logit volume, guided by the left features."""

from __future__ import annotations

import torch
from torch import nn

from .config import ModelConfig
from .layers import conv3d_relu, deconv3d_relu


class _Hourglass3D(nn.Module):
    def __init__(self, cin: int, f: int) -> None:
        super().__init__()
        self.l19 = conv3d_relu(cin, f, 3, 1)
        self.l20 = conv3d_relu(f, f, 3, 1)
        self.l21 = conv3d_relu(cin, 2 * f, 3, 2)
        self.l22 = conv3d_relu(2 * f, 2 * f, 3, 1)
        self.l23 = conv3d_relu(2 * f, 2 * f, 3, 1)
        self.l24 = conv3d_relu(2 * f, 2 * f, 3, 2)
        self.l25 = conv3d_relu(2 * f, 2 * f, 3, 1)
        self.l26 = conv3d_relu(2 * f, 2 * f, 3, 1)
        self.l27 = conv3d_relu(2 * f, 2 * f, 3, 2)
        self.l28 = conv3d_relu(2 * f, 2 * f, 3, 1)
        self.l29 = conv3d_relu(2 * f, 2 * f, 3, 1)
        self.l30 = conv3d_relu(2 * f, 4 * f, 3, 2)
        self.l31 = conv3d_relu(4 * f, 4 * f, 3, 1)
        self.l32 = conv3d_relu(4 * f, 4 * f, 3, 1)
        self.l33 = deconv3d_relu(4 * f, 2 * f)
        self.l34 = deconv3d_relu(2 * f, 2 * f)
        self.l35 = deconv3d_relu(2 * f, 2 * f)
        self.l36 = deconv3d_relu(2 * f, f)
        self.l37 = nn.Conv3d(f, 1, 3, 1, 1, bias=True)

    def forward(self, x18: torch.Tensor) -> torch.Tensor:
        x20 = self.l20(self.l19(x18))
        x21 = self.l21(x18)
        x23 = self.l23(self.l22(x21))
        x24 = self.l24(x21)
        x26 = self.l26(self.l25(x24))
        x27 = self.l27(x24)
        x29 = self.l29(self.l28(x27))
        x32 = self.l32(self.l31(self.l30(x27)))
        x33 = self.l33(x32) + x29
        x34 = self.l34(x33) + x26
        x35 = self.l35(x34) + x23
        x36 = self.l36(x35) + x20
        return self.l37(x36)


class RegNet3D(nn.Module):
    """(left features [B,C,h,w], logits [B,1,D,h,w]) -> regularised logits [B,1,D,h,w]; D, h, w % 16 == 0."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        f = cfg.regnet_channels
        self.conf_preprocess = conv3d_relu(1, f, 3, 1)
        self.layer3d = _Hourglass3D(cfg.feat_channels + f, f)

    def forward(self, left_features: torch.Tensor, logits: torch.Tensor) -> torch.Tensor:
        d = logits.shape[2]
        stack = left_features.unsqueeze(2).expand(-1, -1, d, -1, -1)
        return self.layer3d(torch.cat([stack, self.conf_preprocess(logits)], 1))
