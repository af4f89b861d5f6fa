"""The serving graphs: one module per stage, so each stage runs exactly as often as Bi3D needs.

- `FeatNetGraph`  (left [R,3,H,W], right [R,3,H,W]) -> left_features, right_features [R,C,h,w]
                  (+ left_guide [R,G,H,W] when the trunk feeds a binary head). One run per batch of pairs.
- `SegNetGraph`   (left_features, right_features, plane_request [P], plane_shift [P]) -> logits [P,1,h,w].
                  Plane p tests request plane_request[p] at integer feature shift plane_shift[p]; the zero-filled
                  shift of the right features happens inside the graph, so one run serves planes of many requests.
- `SegRefineGraph` (logits [P,1,h,w], left_guide [R,G,H,W], plane_request [P]) -> confidence [P,1,H,W]
                  = sigmoid(SegRefine([bilinear x3 logit, guide])).
- `RegNetGraph`   (logits [R,N,h,w] of uniform planes d_min, d_min+step, ..., left_image [R,3,H,W], d_min [R],
                  d_step [R] (+ left_features for RegNet3D)) -> disparity [R,1,H,W] in px, confidence_min/max
                  [R,1,H,W]. The step is the trained plane step (the feature stride) or a multiple of it.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from .config import ModelConfig
from .featnet import FeatNet, FeatNetHR
from .refine import DispRefine, SegRefine
from .regnet import RegNet3D
from .segnet import SegNet2D


class FeatNetGraph(nn.Module):
    def __init__(self, featnet: FeatNet, featnethr: FeatNetHR | None) -> None:
        super().__init__()
        self.featnet = featnet
        self.featnethr = featnethr

    def forward(self, left: torch.Tensor, right: torch.Tensor):
        r = left.shape[0]
        feats = self.featnet(torch.cat([left, right], 0))
        lf = feats[:r]
        rf = feats[r:]
        if self.featnethr is None:
            return lf, rf
        return lf, rf, self.featnethr(left)


def plane_sweep_canvas(
    left_features: torch.Tensor,
    right_features: torch.Tensor,
    plane_request: torch.Tensor,
    plane_shift: torch.Tensor,
    max_shift: int,
) -> torch.Tensor:
    """[P, 2C, h, w + max_shift]: the reference canvas, built with one Gather instead of a Python loop.

    Canvas column j of plane p holds right feature column j - shift[p] of request request[p], zero where
    that column does not exist. Shifts are clamped to [0, max_shift] so a bad index cannot escape.
    """
    s = max_shift
    r, c, h, w = left_features.shape
    shift = plane_shift.clamp(0, s)
    left = F.pad(left_features, (0, s)).index_select(0, plane_request)
    padded = F.pad(right_features, (s, s))  # [R, C, h, w + 2s]
    row = w + 2 * s
    flat = padded.permute(1, 2, 0, 3).reshape(c, h, r * row)
    cols = torch.arange(w + s, device=left_features.device)
    index = plane_request.unsqueeze(1) * row + (cols.unsqueeze(0) + s - shift.unsqueeze(1))  # [P, w + s]
    shifted = flat.index_select(2, index.reshape(-1)).reshape(c, h, -1, w + s).permute(2, 0, 1, 3)
    return torch.cat([left, shifted], 1)


class SegNetGraph(nn.Module):
    def __init__(self, segnet: SegNet2D, max_shift: int) -> None:
        super().__init__()
        self.segnet = segnet
        self.max_shift = max_shift

    def forward(self, left_features, right_features, plane_request, plane_shift):
        w = left_features.shape[3]
        canvas = plane_sweep_canvas(left_features, right_features, plane_request, plane_shift, self.max_shift)
        return self.segnet(canvas)[..., :w]


class SegRefineGraph(nn.Module):
    def __init__(self, segrefine: SegRefine) -> None:
        super().__init__()
        self.segrefine = segrefine

    def forward(self, logits, left_guide, plane_request):
        size = left_guide.shape[2:]
        up = F.interpolate(logits, size=size, mode="bilinear", align_corners=False)
        guide = left_guide.index_select(0, plane_request)
        return torch.sigmoid(self.segrefine(torch.cat([up, guide], 1)))


class RegNetGraph(nn.Module):
    """Continuous head: optional RegNet3D, trilinear up-sampling of the logit volume by the stride along the
    plane axis (1-px levels for the trained step), AUC d = delta * sum_k P_k + d_min - delta/2 (paper eq. 3
    with bins of delta = d_step / stride px) and DispRefine on the normalised AUC."""

    def __init__(self, cfg: ModelConfig, disprefine: DispRefine, regnet3d: RegNet3D | None) -> None:
        super().__init__()
        self.plane_step = cfg.feature_stride
        self.disprefine = disprefine
        self.regnet3d = regnet3d

    def _forward(self, logits, left_image, d_min, d_step, left_features):
        r, n, h, w = logits.shape
        vol = logits.unsqueeze(1)
        if self.regnet3d is not None:
            vol = torch.cat([vol[:, :, :1], self.regnet3d(left_features, vol[:, :, 1:])], 2)
        size = left_image.shape[2:]
        up = F.interpolate(vol, size=(self.plane_step * n, size[0], size[1]), mode="trilinear", align_corners=False)
        prob = torch.sigmoid(up[:, 0, 1:-1])  # [R, L, H, W], level k is disparity d_min + k
        levels = prob.shape[1]
        disp_norm = self.disprefine(torch.cat([prob.mean(1, keepdim=True), left_image], 1))
        delta = (d_step / self.plane_step).reshape(-1, 1, 1, 1)
        lo = d_min.reshape(-1, 1, 1, 1) - 0.5 * delta
        span = levels * delta
        disp = torch.minimum(torch.maximum(disp_norm * span + lo, lo), lo + span)
        return disp, prob.amin(1, keepdim=True), prob.amax(1, keepdim=True)


class RegNet2DGraph(RegNetGraph):
    def forward(self, logits, left_image, d_min, d_step):
        return self._forward(logits, left_image, d_min, d_step, None)


class RegNet3DGraph(RegNetGraph):
    def forward(self, logits, left_image, d_min, d_step, left_features):
        return self._forward(logits, left_image, d_min, d_step, left_features)
