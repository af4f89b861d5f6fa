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
from .refine import DispRefine, GuidedFilter, SegRefine
from .regnet import RegNet3D
from .segnet import CUE_EPS, SegNet2D


# With a guided filter the left guide ends with the left image's colour: its last IMAGE_GUIDE_CHANNELS.
IMAGE_GUIDE_CHANNELS = 3


def denormalize(x: torch.Tensor) -> torch.Tensor:
    """The input's normalisation (mean = std = 0.5) undone: [B,3,H,W] in [-1,1] -> colour in [0,1], the
    guided filter's guide."""
    return x * 0.5 + 0.5


class FeatNetGraph(nn.Module):
    """With `image_guide` the left guide also carries the left image's colour in [0, 1]
    (IMAGE_GUIDE_CHANNELS after FeatNetHR's), for the binary head's guided filter."""

    def __init__(self, featnet: FeatNet, featnethr: FeatNetHR | None, image_guide: bool = False) -> None:
        super().__init__()
        self.featnet = featnet
        self.featnethr = featnethr
        self.image_guide = image_guide

    def forward(self, left: torch.Tensor, right: torch.Tensor):
        r = left.shape[0]
        feats = self.featnet(torch.cat([left, right], 0))
        lf = feats[:r]
        rf = feats[r:]
        if self.featnethr is None:
            return lf, rf
        guide = self.featnethr(left)
        if self.image_guide:
            guide = torch.cat([guide, denormalize(left)], 1)
        return lf, rf, guide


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


COST_BLOCK = 32  # feature columns per matrix product in `matching_cost`; feature widths are multiples of 32
COST_EPS = 1e-6  # added to each feature vector's norm in `matching_cost`


def matching_cost(left_features: torch.Tensor, right_features: torch.Tensor, d_lo: int, d_hi: int) -> torch.Tensor:
    """Per-pair matching cost [R, D, h, w], D = d_hi - d_lo + 1: channel j is the cosine similarity of left
    feature column x with right feature column x - d at d = d_hi - j (0 where x - d is outside the image).

    One batched matrix product per block of COST_BLOCK left columns against the right columns any of them
    can meet (compute-bound, unlike D sliced products), with only contiguous copies around it: the
    overlapping right windows are concatenated block slices, and the diagonals d come out of the products
    by the skew of a reshape (row x of a [B, win] block read with stride win + 1).
    """
    eps = COST_EPS
    r, c, h, w = left_features.shape
    nd = d_hi - d_lo + 1
    b = COST_BLOCK
    nb = w // b
    win = b + nd - 1
    spans = -(-win // b)  # blocks one window spans
    ln = left_features / (left_features.norm(dim=1, keepdim=True) + eps)
    rn = right_features / (right_features.norm(dim=1, keepdim=True) + eps)
    # padded column p = x - d + d_hi: left block k (columns kB..kB+B-1) meets padded columns kB..kB+win-1;
    # channels last, so a window is a run of whole [B, C] blocks
    rp = F.pad(rn, (d_hi, spans * b - win - d_lo)).permute(0, 2, 3, 1)  # [R, h, (nb + spans - 1) B, C]
    rb = rp.reshape(r, h, -1, b, c)
    windows = torch.cat([rb[:, :, k : k + nb] for k in range(spans)], 3)  # [R, h, nb, spans B, C]
    if spans * b != win:
        windows = windows[:, :, :, :win]
    # one zero row after each left block: the products [B + 1, win] then hold the B x (win + 1) that the
    # skew below reads without a pad
    lb = F.pad(ln.reshape(r, c, h, nb, b).permute(0, 2, 3, 4, 1), (0, 0, 0, 1))  # [R, h, nb, B + 1, C]
    prod = torch.matmul(lb, windows.transpose(3, 4))  # [R, h, nb, B + 1, win]: x against p
    # [x, p] with p = x + j, j = d_hi - d: flat x * win + x + j = x * (win + 1) + j
    flat = prod.reshape(r, h, nb, (b + 1) * win)[..., : b * (win + 1)]
    diag = flat.reshape(r, h, nb, b, win + 1)[..., :nd]  # [R, h, nb, B, D], j = d_hi - d
    return diag.permute(0, 4, 1, 2, 3).reshape(r, nd, h, w)


class PairCostGraph(nn.Module):
    """(left_features, right_features) -> pair_cost [R, D, h, w]: what SegNet's matching cues need of a
    pair, computed once per pair, in the FeatNet stage. Its manifest entry also says what it computes
    (`kernel`), so a server with a kernel for it may compute the same cost itself."""

    def __init__(self, segnet: SegNet2D, max_shift: int) -> None:
        super().__init__()
        self.d_lo, self.d_hi = segnet.cost_range(max_shift)

    def forward(self, left_features, right_features):
        return matching_cost(left_features, right_features, self.d_lo, self.d_hi)

    def kernel(self) -> dict:
        """The manifest's `kernel` entry: `cosine_cost` of output `pair_cost`, channel j at disparity
        d = d_hi - j (feature columns), each feature vector divided by its norm + eps."""
        return {"op": "cosine_cost", "output": "pair_cost", "d_lo": self.d_lo, "d_hi": self.d_hi, "eps": COST_EPS}


class SegNetGraph(nn.Module):
    """Planes of many requests in one run. With matching cues the cosine cues are gathered from the
    request's `pair_cost` (one Gather per run) instead of being recomputed for every plane.

    With `left_border` (a margin in input pixels; `stride`: the feature stride) the graph takes one more
    input, `plane_pad_left` [P] (the padding columns left of the image in each plane's pair, input
    pixels), and replaces the logits of a plane with shift > 0 left of feature column
    ceil((pad + shift * stride + margin) / stride) with that column's logit, row by row. Left of
    pad + disparity the plane's match lies outside the right image, so the network can only guess
    there (about chance on synthetic scenes), and the margin covers the columns its receptive field
    still sees that edge from. A surface that is closer than the plane where the match is first
    possible and runs on to the image's left edge stays closer; one that is farther stays farther."""

    def __init__(self, segnet: SegNet2D, max_shift: int, left_border: int | None = None, stride: int = 1) -> None:
        super().__init__()
        self.segnet = segnet
        self.max_shift = max_shift
        self.uses_cost = bool(segnet.correlation)
        self.left_border = left_border
        self.stride = stride
        if self.uses_cost:
            self.d_lo, self.d_hi = segnet.cost_range(max_shift)
            offsets, _ = segnet.cue_offsets()
            self.register_buffer("offsets", torch.tensor(offsets, dtype=torch.int64), persistent=False)

    def forward(self, left_features, right_features, plane_request, plane_shift, *extra):
        """`extra`: `pair_cost` when the graph uses the matching cost, then `plane_pad_left` with a
        `left_border`."""
        extra = list(extra)
        pair_cost = extra.pop(0) if self.uses_cost else None
        logits = self._logits(left_features, right_features, plane_request, plane_shift, pair_cost)
        if self.left_border is None:
            return logits
        return border_fill(logits, plane_shift.clamp(0, self.max_shift), extra.pop(0), self.left_border, self.stride)

    def _logits(self, left_features, right_features, plane_request, plane_shift, pair_cost):
        w = left_features.shape[3]
        return self.segnet._unet(self.canvas(left_features, right_features, plane_request, plane_shift, pair_cost))[..., :w]

    def canvas(self, left_features, right_features, plane_request, plane_shift, pair_cost=None) -> torch.Tensor:
        """What the U-Net reads: [P, 2C + cue channels, h, w + max_shift], the plane-sweep canvas and,
        with matching cues, the cues gathered from `pair_cost` (`canvas_kernel` says what it holds)."""
        canvas = plane_sweep_canvas(left_features, right_features, plane_request, plane_shift, self.max_shift)
        if not self.uses_cost:
            return canvas
        w = left_features.shape[3]
        nd = self.d_hi - self.d_lo + 1
        _, _, h, _ = pair_cost.shape
        shift = plane_shift.clamp(0, self.max_shift)
        # cue o of plane p is pair_cost[request p, d = shift p - o], at channel d_hi - d
        index = plane_request.unsqueeze(1) * nd + (self.d_hi - shift.unsqueeze(1) + self.offsets.unsqueeze(0))
        cosine = pair_cost.reshape(-1, h, w).index_select(0, index.reshape(-1)).reshape(index.shape[0], -1, h, w)
        cosine = F.pad(cosine, (0, self.max_shift))  # canvas columns beyond the left image: no match
        return torch.cat([canvas, self.segnet.cues_from_cost(canvas, cosine)], 1)

    def canvas_kernel(self) -> dict:
        """The manifest's `kernel` entry of the canvas graph (`SegNetCanvasGraph`): `plane_sweep_cues`
        of its input `canvas`, what a server builds it from (the features, the pair's `pair_cost`, each
        plane's request and shift). Channels, in order: the C left feature channels (zero beyond the
        left image's w columns), the C right ones shifted right by the plane's shift (zero where no
        column comes), the cosine cues at offsets[:local] (pair_cost channel d_hi - shift + o; zero
        beyond w), mean|l - r| / (mean|l| + mean|r| + eps) over the two canvas halves, then per group
        (a, b) the maximum of the cosine cues at offsets[a:b] (zero beyond w)."""
        if not self.uses_cost:
            raise ValueError("a SegNet without matching cues has no canvas kernel")
        offsets, groups = self.segnet.cue_offsets()
        return {
            "op": "plane_sweep_cues",
            "output": "canvas",
            "max_shift": self.max_shift,
            "d_lo": self.d_lo,
            "d_hi": self.d_hi,
            "eps": CUE_EPS,
            "offsets": offsets,
            "local": 2 * self.segnet.correlation + 1,
            "groups": [list(g) for g in groups],
        }


class SegNetCanvasGraph(nn.Module):
    """(canvas [P, Cin, h, w + max_shift] (+ plane_shift [P], plane_pad_left [P] with a left border)) ->
    logits [P, 1, h, w]:
    `SegNetGraph` after its canvas, for a server that builds the canvas itself (`canvas_kernel`); the
    same weights and the same logits."""

    def __init__(self, graph: SegNetGraph) -> None:
        super().__init__()
        self.graph = graph

    def forward(self, canvas, plane_shift, *extra):
        g = self.graph
        logits = g.segnet._unet(canvas)[..., : canvas.shape[3] - g.max_shift]
        if g.left_border is None:
            return logits
        return border_fill(logits, plane_shift.clamp(0, g.max_shift), extra[0], g.left_border, g.stride)


def border_fill(logits: torch.Tensor, shift: torch.Tensor, pad_left: torch.Tensor, margin: int, stride: int) -> torch.Tensor:
    """[P, 1, h, w] logits -> the same with each plane's columns left of
    c = ceil((pad_left + shift * stride + margin) / stride) (clamped to the last column) set to column c,
    for the planes with shift > 0 (`SegNetGraph`'s left border)."""
    p, _, h, w = logits.shape
    first = torch.div(pad_left + shift * stride + (margin + stride - 1), stride, rounding_mode="floor").clamp(max=w - 1)
    source = logits.gather(3, first.view(p, 1, 1, 1).expand(p, 1, h, 1))
    cols = torch.arange(w, device=logits.device).view(1, 1, 1, w)
    fill = (cols < first.view(p, 1, 1, 1)) & (shift > 0).view(p, 1, 1, 1)
    return torch.where(fill, source, logits)


class SegRefineGraph(nn.Module):
    """Binary head: SegRefine on the up-sampled logits and FeatNetHR's guide, then (with `guided_filter`)
    the guided filter on the confidence with the image channels of the guide (the last IMAGE_GUIDE_CHANNELS)."""

    def __init__(self, segrefine: SegRefine, guided_filter: GuidedFilter | None = None) -> None:
        super().__init__()
        self.segrefine = segrefine
        self.guided_filter = guided_filter

    def forward(self, logits, left_guide, plane_request):
        size = left_guide.shape[2:]
        up = F.interpolate(logits, size=size, mode="bilinear", align_corners=False)
        guide = left_guide.index_select(0, plane_request)
        if self.guided_filter is None:
            return torch.sigmoid(self.segrefine(torch.cat([up, guide], 1)))
        n = IMAGE_GUIDE_CHANNELS
        conf = torch.sigmoid(self.segrefine(torch.cat([up, guide[:, :-n]], 1)))
        return self.guided_filter(conf, guide[:, -n:])

    def kernel(self) -> dict:
        """The manifest's `kernel` entry: `segrefine` of output `confidence`, what a server's own kernel
        needs to compute this graph: the two 3x3 convolutions' weights ([out, in, 3, 3], in that order),
        the first's leaky slope, and how many of the guide's last channels are the colour image of the
        head's guided filter (its radius, eps and subsample are the head's `guided_filter`)."""
        conv1, act = self.segrefine.conv1[0][0], self.segrefine.conv1[0][1]
        classif1 = self.segrefine.classif1

        def conv(c: nn.Conv2d) -> dict:
            d = {"shape": list(c.weight.shape), "weight": [float(v) for v in c.weight.detach().flatten()]}
            if c.bias is not None:
                d["bias"] = [float(v) for v in c.bias.detach()]
            return d

        return {
            "op": "segrefine",
            "output": "confidence",
            "conv1": conv(conv1),
            "slope": float(act.negative_slope),
            "classif1": conv(classif1),
            "image_channels": IMAGE_GUIDE_CHANNELS if self.guided_filter is not None else 0,
        }


def running_min(x: torch.Tensor, max_len: int) -> torch.Tensor:
    """Prefix minimum along dim 1 (exact: a log-step scan of element-wise minima, ONNX-exportable with a
    dynamic length up to `max_len`): x'_k = min(x_0..x_k)."""
    n = x.shape[1]
    s = 1
    while s < max_len:
        shifted = F.pad(x, (0, 0, 0, 0, s, 0), value=float("inf"))[:, :n]
        x = torch.minimum(x, shifted)
        s *= 2
    return x


class RegNetGraph(nn.Module):
    """Continuous head: optional RegNet3D, trilinear up-sampling of the logit volume by the stride along the
    plane axis (1-px levels for the trained step), then the disparity from the area under the curve
    d = delta * sum_k P_k + d_min - delta/2 (paper eq. 3 with bins of delta = d_step / stride px).

    monotone (the default graph): the plane logits are first made non-increasing over the ascending
    planes (prefix minimum; sigmoid and the interpolation keep it), so the curve is a CDF, the AUC is the
    disparity it implies, and the selective labels read the same curve (closer: its last level >= 0.5,
    farther: its first < 0.5). Measured on the dev pairs and the synthetic held-out set, DispRefine on
    top of that AUC made it worse (README), so this graph has none.
    refine (the paper graph, `cdf=paper`): raw logits, DispRefine on the normalised AUC, as the paper."""

    def __init__(
        self, cfg: ModelConfig, disprefine: DispRefine | None, regnet3d: RegNet3D | None, monotone: bool = True
    ) -> None:
        super().__init__()
        self.plane_step = cfg.feature_stride
        self.max_planes = cfg.max_shift + 1
        self.monotone = monotone
        self.disprefine = None if monotone else disprefine
        if not monotone and disprefine is None:
            raise ValueError("the paper head needs DispRefine")
        self.regnet3d = regnet3d

    def _forward(self, logits, left_image, d_min, d_step, left_features):
        r, n, h, w = logits.shape
        vol = logits.unsqueeze(1)
        if self.regnet3d is not None:
            vol = torch.cat([vol[:, :, :1], self.regnet3d(left_features, vol[:, :, 1:])], 2)
        if self.monotone:
            vol = running_min(vol[:, 0], self.max_planes).unsqueeze(1)
        size = left_image.shape[2:]
        up = F.interpolate(vol, size=(self.plane_step * n, size[0], size[1]), mode="trilinear", align_corners=False)
        prob = torch.sigmoid(up[:, 0, 1:-1])  # [R, L, H, W], level k is disparity d_min + k
        levels = prob.shape[1]
        delta = (d_step / self.plane_step).reshape(-1, 1, 1, 1)
        lo = d_min.reshape(-1, 1, 1, 1) - 0.5 * delta
        span = levels * delta
        if self.monotone:
            disp = prob.sum(1, keepdim=True) * delta + lo
            return disp, prob[:, -1:], prob[:, :1]
        disp_norm = self.disprefine(torch.cat([prob.mean(1, keepdim=True), left_image], 1))
        disp = torch.minimum(torch.maximum(disp_norm * span + lo, lo), lo + span)
        return disp, prob.amin(1, keepdim=True), prob.amax(1, keepdim=True)


class RegNet2DGraph(RegNetGraph):
    def forward(self, logits, left_image, d_min, d_step):
        return self._forward(logits, left_image, d_min, d_step, None)


class RegNet3DGraph(RegNetGraph):
    def forward(self, logits, left_image, d_min, d_step, left_features):
        return self._forward(logits, left_image, d_min, d_step, left_features)
