"""SegNet2D: the per-plane binary classifier (DispNet-like encoder/decoder, LeakyReLU 0.1, no BN)."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from .config import ModelConfig

# added to the norms of the cosine cues and to the scale of the mean-absolute-difference cue
CUE_EPS = 1e-6


def _conv(cin: int, cout: int, stride: int) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, 3, stride, 1, bias=True), nn.LeakyReLU(0.1, inplace=True))


def _deconv(cin: int, cout: int) -> nn.Sequential:
    return nn.Sequential(nn.ConvTranspose2d(cin, cout, 4, 2, 1, bias=True), nn.LeakyReLU(0.1, inplace=True))


class SegNet2D(nn.Module):
    """Plane-sweep canvas [P, 2C, h, w + max_shift] -> logit [P, 1, h, w + max_shift] of "closer than the plane".

    With `segnet_correlation = K` the canvas is extended inside the module by 2K+2 matching cues before
    the first conv: the cosine similarity of left and right shifted by o columns for o = -K..K, and the
    normalised mean |left - right|.

    Skip concatenations are (encoder feature, decoder feature); the last skip is the input canvas itself.
    Spatial sides must be multiples of 32.
    """

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        k = int(cfg.segnet_correlation)
        self.wide_bands = tuple(int(b) for b in cfg.segnet_wide_bands)
        if self.wide_bands and (not k or list(self.wide_bands) != sorted(set(self.wide_bands)) or self.wide_bands[0] < k):
            raise ValueError("segnet_wide_bands must be increasing, start at or beyond segnet_correlation, and need it")
        self.wide_channels = 2 * (len(self.wide_bands) - 1) if self.wide_bands else 0
        cin = 2 * cfg.feat_channels + ((2 * k + 2) if k else 0) + self.wide_channels
        self.correlation = k
        self.feat_channels = cfg.feat_channels
        e = cfg.segnet_encoder
        d = cfg.segnet_decoder
        self.conv1 = _conv(cin, e[0], 2)
        self.conv1_1 = _conv(e[0], e[0], 1)
        self.conv2 = _conv(e[0], e[1], 2)
        self.conv2_1 = _conv(e[1], e[1], 1)
        self.conv3 = _conv(e[1], e[2], 2)
        self.conv3_1 = _conv(e[2], e[2], 1)
        self.conv4 = _conv(e[2], e[3], 2)
        self.conv4_1 = _conv(e[3], e[3], 1)
        self.conv5 = _conv(e[3], e[4], 2)
        self.conv5_1 = _conv(e[4], e[4], 1)
        self.deconv5 = _deconv(e[4], d[0])
        self.deconv5_1 = _conv(e[3] + d[0], d[0], 1)
        self.deconv4 = _deconv(d[0], d[1])
        self.deconv4_1 = _conv(e[2] + d[1], d[1], 1)
        self.deconv3 = _deconv(d[1], d[2])
        self.deconv3_1 = _conv(e[1] + d[2], d[2], 1)
        self.deconv2 = _deconv(d[2], d[3])
        self.deconv2_1 = _conv(e[0] + d[3], d[3], 1)
        self.deconv1 = _deconv(d[3], d[4])
        self.deconv1_1 = _conv(cin + d[4], d[4], 1)
        self.last_conv = nn.Conv2d(d[4], 1, 3, 1, 1, bias=True)

    def matching_cues(self, x: torch.Tensor) -> torch.Tensor:
        """[P, 2C, h, W] canvas -> [P, 2K+2, h, W]: cosine similarity of the left features with the warped
        right features at residual offsets -K..K columns, and their normalised absolute difference.
        Normalised, so the cues are on the same scale whatever the features' magnitude."""
        c = self.feat_channels
        k = self.correlation
        left, right = x[:, :c], x[:, c:]
        eps = CUE_EPS
        width = x.shape[3]
        # Right features normalised once and padded once (zero columns stay zero, as if normalised after
        # padding) with room for the widest offset; every cue below is a slice of this one tensor.
        reach = max(k, self.wide_bands[-1] if self.wide_bands else 0)
        ln = left / (left.norm(dim=1, keepdim=True) + eps)
        rn = F.pad(right / (right.norm(dim=1, keepdim=True) + eps), (reach, reach))
        cues = [(ln * rn[..., reach + o : reach + o + width]).sum(1, keepdim=True) for o in range(-k, k + 1)]
        diff = (left - right).abs().mean(1, keepdim=True)
        scale = left.abs().mean(1, keepdim=True) + right.abs().mean(1, keepdim=True) + eps
        cues.append(diff / scale)
        if self.wide_bands:
            for sign in (-1, 1):  # -1: offsets on the "closer" side, +1: the "farther" side
                for lo, hi in zip(self.wide_bands[:-1], self.wide_bands[1:]):
                    step = max(1, lo // 8)
                    best = None
                    for o in range(lo + step, hi + 1, step):
                        a = reach + sign * o
                        c_o = (ln * rn[..., a : a + width]).sum(1, keepdim=True)
                        best = c_o if best is None else torch.maximum(best, c_o)
                    cues.append(best)
        return torch.cat(cues, 1)

    # -- the same cues from a per-pair matching cost (serving) -------------------------------------------
    def cue_offsets(self) -> tuple[list[int], list[tuple[int, int]]]:
        """Residual offsets o (columns) of every cosine cue, in the order `matching_cues` computes them:
        the local -K..K first, then each wide band's sampled offsets (closer side first). With the band
        groups as (start, end) index ranges into that list, whose maximum is the band's cue."""
        k = self.correlation
        offsets = list(range(-k, k + 1))
        groups: list[tuple[int, int]] = []
        for sign in (-1, 1):
            for lo, hi in zip(self.wide_bands[:-1], self.wide_bands[1:]):
                step = max(1, lo // 8)
                start = len(offsets)
                offsets += [sign * o for o in range(lo + step, hi + 1, step)]
                groups.append((start, len(offsets)))
        return offsets, groups

    def cost_range(self, max_shift: int) -> tuple[int, int]:
        """Disparities (feature columns) d_lo..d_hi the per-pair cost must hold so that every plane shift
        0..max_shift finds each cue offset: d = shift - o."""
        offsets, _ = self.cue_offsets()
        return -max(offsets), max_shift - min(offsets)

    def cues_from_cost(self, x: torch.Tensor, cosine: torch.Tensor) -> torch.Tensor:
        """The canvas [P, 2C, h, W] and the gathered cosine cues [P, len(cue_offsets), h, W] (zero where a
        column has no match) -> the same [P, cue channels, h, W] that `matching_cues(x)` computes."""
        c = self.feat_channels
        k = self.correlation
        left, right = x[:, :c], x[:, c:]
        eps = CUE_EPS
        diff = (left - right).abs().mean(1, keepdim=True)
        scale = left.abs().mean(1, keepdim=True) + right.abs().mean(1, keepdim=True) + eps
        cues = [cosine[:, : 2 * k + 1], diff / scale]
        _, groups = self.cue_offsets()
        for a, b in groups:
            cues.append(cosine[:, a:b].amax(1, keepdim=True))
        return torch.cat(cues, 1)

    def forward_cues(self, x: torch.Tensor, cues: torch.Tensor) -> torch.Tensor:
        """The network on a canvas whose matching cues were computed elsewhere (`cues_from_cost`)."""
        return self._unet(torch.cat([x, cues], 1))

    def adapt_state_dict(self, state: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """A SegNet state dict trained without the wide cues -> one for this module: the input convolutions
        (conv1 and the canvas skip of deconv1_1) get zero weights for the new channels, so the network
        computes exactly what it did and fine-tuning learns to use them."""
        out = dict(state)
        narrow = self.conv1[0].weight.shape[1] - self.wide_channels
        for key, keep_tail in (("conv1.0.weight", 0), ("deconv1_1.0.weight", self.deconv1_1[0].weight.shape[1] - self.conv1[0].weight.shape[1])):
            w = state.get(key)
            target = dict(self.named_parameters())[key]
            if w is None or w.shape == target.shape:
                continue
            if w.shape[1] != target.shape[1] - self.wide_channels:
                raise ValueError(f"{key}: cannot adapt {tuple(w.shape)} to {tuple(target.shape)}")
            new = torch.zeros_like(target)
            new[:, :narrow] = w[:, :narrow]
            if keep_tail:
                new[:, -keep_tail:] = w[:, -keep_tail:]
            out[key] = new
        return out

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.correlation:
            x = torch.cat([x, self.matching_cues(x)], 1)
        return self._unet(x)

    def _unet(self, x: torch.Tensor) -> torch.Tensor:
        c1 = self.conv1_1(self.conv1(x))
        c2 = self.conv2_1(self.conv2(c1))
        c3 = self.conv3_1(self.conv3(c2))
        c4 = self.conv4_1(self.conv4(c3))
        c5 = self.conv5_1(self.conv5(c4))
        y = self.deconv5_1(torch.cat([c4, self.deconv5(c5)], 1))
        y = self.deconv4_1(torch.cat([c3, self.deconv4(y)], 1))
        y = self.deconv3_1(torch.cat([c2, self.deconv3(y)], 1))
        y = self.deconv2_1(torch.cat([c1, self.deconv2(y)], 1))
        y = self.deconv1_1(torch.cat([x, self.deconv1(y)], 1))
        return self.last_conv(y)
