"""Whole Bi3D models, written the straightforward reference way.

These are the models the public checkpoints describe (same attribute names, so the state-dict keys are
the reference keys) and the yardstick the serving graphs are tested against: the reference builds the
plane-sweep canvas with slice assignment and, for quantized depth, reruns everything per plane. The
serving graphs (`serving.py`) compute the same numbers with FeatNet run once per pair.
"""

from __future__ import annotations

from typing import Sequence

import torch
import torch.nn.functional as F
from torch import nn

from .config import ModelConfig
from .featnet import FeatNet, FeatNetHR
from .refine import DispRefine, SegRefine
from .regnet import RegNet3D
from .segnet import SegNet2D


def compute_cost_volume(
    left_features: torch.Tensor, right_features: torch.Tensor, shifts: Sequence[int], max_shift: int
) -> torch.Tensor:
    """Reference plane-sweep canvas: [B, N, 2C, h, w + max_shift], zero where nothing is placed.

    Left features sit at columns [0, w); the right features are shifted right by s feature columns, so
    left pixel x meets right feature x - s (disparity 3s). Channel order: left first, then right.
    """
    b, c, h, w = left_features.shape
    psv = left_features.new_zeros(b, len(shifts), 2 * c, h, w + max_shift)
    for i, s in enumerate(shifts):
        if not 0 <= int(s) <= max_shift:
            raise ValueError(f"shift {s} outside [0, {max_shift}]")
        psv[:, i, :c, :, :w] = left_features
        psv[:, i, c:, :, int(s) : int(s) + w] = right_features
    return psv


def disparities_to_shifts(disparities: Sequence[float], stride: int) -> list[int]:
    out = []
    for d in disparities:
        if abs(d / stride - round(d / stride)) > 1e-6:
            raise ValueError(f"disparity {d} is not a multiple of the feature stride {stride}")
        out.append(int(round(d / stride)))
    return out


class Bi3DBinary(nn.Module):
    """Bi3DNet for binary / quantized depth: FeatNet, FeatNetHR, SegNet2D, SegRefine (`refinenet`)."""

    def __init__(
        self,
        cfg: ModelConfig,
        featnet: FeatNet | None = None,
        featnethr: FeatNetHR | None = None,
        segnet: SegNet2D | None = None,
        refinenet: SegRefine | None = None,
    ) -> None:
        super().__init__()
        self.cfg = cfg
        self.featnet = featnet or FeatNet(cfg)
        self.featnethr = featnethr or FeatNetHR(cfg)
        self.segnet = segnet or SegNet2D(cfg)
        self.refinenet = refinenet or SegRefine(cfg)

    def forward(self, left: torch.Tensor, right: torch.Tensor, disparities: Sequence[float]):
        """Padded images [B,3,H,W] -> (unrefined, refined) confidence of "closer", each [B,N,H,W]."""
        b, _, hh, ww = left.shape
        feats = self.featnet(torch.cat([left, right], 0))
        fl, fr = feats[:b], feats[b:]
        guide = self.featnethr(left)
        shifts = disparities_to_shifts(disparities, self.cfg.feature_stride)
        psv = compute_cost_volume(fl, fr, shifts, self.cfg.max_shift)
        n = len(shifts)
        psv = psv.reshape(b * n, *psv.shape[2:])
        w = fl.shape[3]
        logits = self.segnet(psv)[..., :w]
        conf0 = F.interpolate(torch.sigmoid(logits), size=(hh, ww), mode="bilinear", align_corners=False)
        up = F.interpolate(logits, size=(hh, ww), mode="bilinear", align_corners=False)
        guide_n = guide.unsqueeze(1).expand(-1, n, -1, -1, -1).reshape(b * n, *guide.shape[1:])
        conf1 = torch.sigmoid(self.refinenet(torch.cat([up, guide_n], 1)))
        return conf0.reshape(b, n, hh, ww), conf1.reshape(b, n, hh, ww)


class Bi3DContinuous(nn.Module):
    """Bi3DNet for continuous depth: FeatNet, SegNet2D, DispRefine (`refinenet`), RegNet3D (`refinenet3d`, 3D only)."""

    def __init__(
        self,
        cfg: ModelConfig,
        regularization: str = "2d",
        featnet: FeatNet | None = None,
        segnet: SegNet2D | None = None,
        refinenet: DispRefine | None = None,
        refinenet3d: RegNet3D | None = None,
    ) -> None:
        super().__init__()
        if regularization not in ("2d", "3d"):
            raise ValueError("regularization must be '2d' or '3d'")
        self.cfg = cfg
        self.regularization = regularization
        self.featnet = featnet or FeatNet(cfg)
        self.segnet = segnet or SegNet2D(cfg)
        self.refinenet = refinenet or DispRefine(cfg)
        if regularization == "3d":
            self.refinenet3d = refinenet3d or RegNet3D(cfg)

    def forward(
        self, left: torch.Tensor, right: torch.Tensor, d_min: int, d_max: int, step: int | None = None, monotone: bool = False
    ):
        """Padded images -> (confidence volume [B,L,H,W] at 1-px steps d_min..d_max, disparity [B,1,H,W] px).

        `step` (default: the stride, as trained) spaces the planes; levels are then step/stride px apart.
        monotone: the served default head instead of the paper's: the plane logits made non-increasing
        (cumulative minimum) and the disparity their area under the curve, without DispRefine."""
        stride = self.cfg.feature_stride
        step = step or stride
        if d_min % stride or d_max % stride or d_max <= d_min or step % stride or (d_max - d_min) % step:
            raise ValueError("d_min < d_max, both multiples of the feature stride, range a multiple of step")
        b, _, hh, ww = left.shape
        fl = self.featnet(left)
        fr = self.featnet(right)
        shifts = list(range(d_min // stride, d_max // stride + 1, step // stride))
        n = len(shifts)
        psv = compute_cost_volume(fl, fr, shifts, self.cfg.max_shift).reshape(b * n, 2 * fl.shape[1], fl.shape[2], -1)
        w = fl.shape[3]
        logits = self.segnet(psv)[..., :w].reshape(b, 1, n, fl.shape[2], w)
        if self.regularization == "3d":
            logits = torch.cat([logits[:, :, :1], self.refinenet3d(fl, logits[:, :, 1:])], 2)
        if monotone:
            logits = torch.cummin(logits, 2).values
        vol = F.interpolate(logits, size=(stride * n, hh, ww), mode="trilinear", align_corners=False)
        prob = torch.sigmoid(vol)[:, 0, 1:-1]
        levels = prob.shape[1]
        delta = step / stride
        if monotone:
            return prob, prob.sum(1, keepdim=True) * delta + (d_min - 0.5 * delta)
        disp_norm = prob.mean(1, keepdim=True)
        disp_norm = self.refinenet(torch.cat([disp_norm, left], 1))
        disp = disp_norm * levels * delta + (d_min - 0.5 * delta)
        disp = disp.clamp(d_min - 0.5 * delta, d_max + 0.5 * delta)
        return prob, disp


class Bi3DJoint(nn.Module):
    """One shared FeatNet/SegNet trunk with both heads: SegRefine (binary, quantized) and DispRefine
    (+ optional RegNet3D) for selective/full. This is what `train` produces for the shipped model."""

    def __init__(self, cfg: ModelConfig, regularization: str = "2d") -> None:
        super().__init__()
        self.cfg = cfg
        self.regularization = regularization
        self.featnet = FeatNet(cfg)
        self.featnethr = FeatNetHR(cfg)
        self.segnet = SegNet2D(cfg)
        self.segrefine = SegRefine(cfg)
        self.disprefine = DispRefine(cfg)
        if regularization == "3d":
            self.regnet3d = RegNet3D(cfg)

    def binary_model(self) -> Bi3DBinary:
        return Bi3DBinary(self.cfg, self.featnet, self.featnethr, self.segnet, self.segrefine)

    def continuous_model(self) -> Bi3DContinuous:
        return Bi3DContinuous(
            self.cfg, self.regularization, self.featnet, self.segnet, self.disprefine, getattr(self, "regnet3d", None)
        )


def count_parameters(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())
