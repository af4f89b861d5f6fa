"""SegRefine (per-plane mask refinement with the left guide) and DispRefine (StereoNet disparity refinement)."""

from __future__ import annotations

import torch
from torch import nn
from torch.nn import functional as F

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


def _box(x: torch.Tensor, radius: int) -> torch.Tensor:
    """Mean over the (2r+1)^2 window, clipped at the borders (separable, padding not counted)."""
    k = 2 * radius + 1
    x = F.avg_pool2d(x, (1, k), 1, (0, radius), count_include_pad=False)
    return F.avg_pool2d(x, (k, 1), 1, (radius, 0), count_include_pad=False)


class GuidedFilter(nn.Module):
    """Edge-aware refinement of per-plane confidences with the left image as guide: the colour guided
    filter (He, Sun and Tang, TPAMI 2013) in its fast form (He and Sun 2015: the local linear
    coefficients are fitted on a `subsample`-times smaller grid and up-sampled). Inside a window of
    radius r the confidence is modelled as a linear function of the pixel's colour, so a transition the
    coarse network placed a few pixels off snaps to the colour edge next to it; `eps` (in units of the
    [0, 1] colour's variance) is how much colour variation a window needs before it is trusted.
    Parameter-free; the graph's cost is a few box filters on the small grid per plane."""

    def __init__(self, radius: int, eps: float, subsample: int) -> None:
        super().__init__()
        if radius < 1 or subsample < 1 or radius % subsample or eps <= 0:
            raise ValueError("guided filter: radius >= 1, a multiple of subsample >= 1, eps > 0")
        self.radius, self.eps, self.subsample = radius, eps, subsample

    @staticmethod
    def from_spec(spec: dict) -> "GuidedFilter":
        return GuidedFilter(int(spec["radius"]), float(spec["eps"]), int(spec["subsample"]))

    @staticmethod
    def parse(text: str) -> dict:
        """"RADIUS,EPS,SUBSAMPLE" (the export flag) -> the manifest's spec, checked."""
        try:
            r, e, s = text.split(",")
            return GuidedFilter(int(r), float(e), int(s)).spec()
        except ValueError as err:
            raise ValueError(f"guided filter {text!r}: want RADIUS,EPS,SUBSAMPLE ({err})") from None

    def spec(self) -> dict:
        return {"radius": self.radius, "eps": self.eps, "subsample": self.subsample,
                "guide": "left image colour in [0, 1]: the last 3 channels of left_guide"}

    def forward(self, p: torch.Tensor, image: torch.Tensor) -> torch.Tensor:
        """p [N,1,H,W] confidences, image [N,3,H,W] colour in [0, 1] -> filtered p, clipped to [0, 1]."""
        s, r, e = self.subsample, self.radius // self.subsample, self.eps
        size = image.shape[2:]
        small = F.avg_pool2d(image, s, s) if s > 1 else image
        ps = F.avg_pool2d(p, s, s) if s > 1 else p
        m = _box(small, r)  # [N,3,h,w]
        mp = _box(ps, r)
        cov = _box(small * ps, r) - m * mp  # [N,3,h,w]
        i0, i1, i2 = small[:, 0:1], small[:, 1:2], small[:, 2:3]
        m0, m1, m2 = m[:, 0:1], m[:, 1:2], m[:, 2:3]
        s00 = _box(i0 * i0, r) - m0 * m0 + e
        s01 = _box(i0 * i1, r) - m0 * m1
        s02 = _box(i0 * i2, r) - m0 * m2
        s11 = _box(i1 * i1, r) - m1 * m1 + e
        s12 = _box(i1 * i2, r) - m1 * m2
        s22 = _box(i2 * i2, r) - m2 * m2 + e
        # (Sigma + eps I)^-1 cov through the adjugate of the symmetric 3x3
        a00 = s11 * s22 - s12 * s12
        a01 = s02 * s12 - s01 * s22
        a02 = s01 * s12 - s02 * s11
        a11 = s00 * s22 - s02 * s02
        a12 = s01 * s02 - s00 * s12
        a22 = s00 * s11 - s01 * s01
        det = s00 * a00 + s01 * a01 + s02 * a02
        c0, c1, c2 = cov[:, 0:1], cov[:, 1:2], cov[:, 2:3]
        a = torch.cat([a00 * c0 + a01 * c1 + a02 * c2, a01 * c0 + a11 * c1 + a12 * c2, a02 * c0 + a12 * c1 + a22 * c2], 1) / det
        b = mp - (a * m).sum(1, keepdim=True)
        ab = _box(torch.cat([a, b], 1), r)
        if s > 1:
            ab = F.interpolate(ab, size=size, mode="bilinear", align_corners=False)
        return ((ab[:, :3] * image).sum(1, keepdim=True) + ab[:, 3:]).clamp(0.0, 1.0)
