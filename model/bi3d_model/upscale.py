"""Upscaling small pairs for the binary head (binary and quantized modes).

A pair much smaller than the scenes the network was trained at (a 320x240 rig, a downscaled stream)
loses binary accuracy: its surfaces are a few feature pixels wide and the planes that matter are one or
two feature pixels of shift. Both views upsampled by an integer factor s, the planes tested at s times
their disparity and each plane's confidence averaged back over s x s blocks answer the same question
at the input's size with the network working at a resolution it knows (README, "Upscaling small
pairs": +3 points binary accuracy on 192x320 synthetic pairs at s = 2).

The bundle's rule (`manifest.heads.binary.upscale`): s = round(sqrt(reference_pixels / (H*W))),
clamped to [1, max_factor], then lowered until the largest plane times s is within the head's maximum
disparity. The Rust server (`bi3d-api`'s `upscale` module) implements the same rule, resampling and
averaging; the end-to-end tests compare the two.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class UpscaleRule:
    reference_pixels: int
    max_factor: int

    def __post_init__(self) -> None:
        if self.reference_pixels < 1:
            raise ValueError(f"upscale reference_pixels must be at least 1, got {self.reference_pixels}")
        if not 1 <= self.max_factor <= 8:
            raise ValueError(f"upscale max_factor must be within [1, 8], got {self.max_factor}")

    @staticmethod
    def parse(text: str) -> "UpscaleRule":
        """`PIXELS,MAX_FACTOR`, e.g. `290000,3`."""
        parts = text.split(",")
        if len(parts) != 2:
            raise ValueError(f"upscale rule must be PIXELS,MAX_FACTOR, got {text!r}")
        try:
            return UpscaleRule(int(parts[0]), int(parts[1]))
        except ValueError as e:
            raise ValueError(f"upscale rule must be PIXELS,MAX_FACTOR (whole numbers), got {text!r}: {e}") from None

    @staticmethod
    def from_spec(spec: dict) -> "UpscaleRule":
        return UpscaleRule(int(spec["reference_pixels"]), int(spec["max_factor"]))

    def spec(self) -> dict:
        return {"reference_pixels": self.reference_pixels, "max_factor": self.max_factor}

    def auto_factor(self, height: int, width: int) -> int:
        s = math.floor(math.sqrt(self.reference_pixels / (height * width)) + 0.5)
        return max(1, min(self.max_factor, s))


def choose_factor(
    rule: UpscaleRule | None, requested: str | int, height: int, width: int, max_plane: int, max_disparity: int
) -> int:
    """The factor a request runs at. `requested`: "auto" (the rule's factor, lowered to fit the planes)
    or a whole factor (1 = the input's size; above 1 it must be within the rule's max_factor and fit
    the planes, else ValueError with the reason)."""
    if requested == "auto":
        if rule is None:
            return 1
        s = rule.auto_factor(height, width)
        while s > 1 and max_plane * s > max_disparity:
            s -= 1
        return s
    s = int(requested)
    if s == 1:
        return 1
    if rule is None:
        raise ValueError("this model's binary head has no upscale rule: upscale must be 1 or auto")
    if not 1 <= s <= rule.max_factor:
        raise ValueError(f"upscale must be auto or 1..{rule.max_factor}, got {s}")
    if max_plane * s > max_disparity:
        raise ValueError(
            f"upscale {s} tests the {max_plane} px plane at {max_plane * s} px, beyond the model's {max_disparity} px"
        )
    return s


def _axis(n: int, s: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Source rows (i0, i1) and weight of i1 for an s-times upsampling of n samples (pixel centres)."""
    src = (np.arange(n * s, dtype=np.float64) + 0.5) / s - 0.5
    lo = np.floor(src)
    f = (src - lo).astype(np.float32)
    i0 = np.clip(lo, 0, n - 1).astype(np.int64)
    i1 = np.clip(lo + 1, 0, n - 1).astype(np.int64)
    return i0, i1, f


def upsample(img: np.ndarray, s: int) -> np.ndarray:
    """[H,W,C] float32 -> [s*H, s*W, C]: bilinear on pixel centres, edge samples repeated; rows first,
    then columns, each as a*(1-f) + b*f in float32 (the server's order)."""
    if s == 1:
        return img
    img = np.asarray(img, np.float32)
    h, w = img.shape[:2]
    i0, i1, f = _axis(h, s)
    g = f[:, None, None]
    rows = img[i0] * (np.float32(1) - g) + img[i1] * g
    j0, j1, f = _axis(w, s)
    g = f[None, :, None]
    return np.ascontiguousarray(rows[:, j0] * (np.float32(1) - g) + rows[:, j1] * g, dtype=np.float32)


def box_down(conf: np.ndarray, s: int) -> np.ndarray:
    """[..., s*H, s*W] -> [..., H, W]: the mean of each s x s block."""
    if s == 1:
        return conf
    *lead, hh, ww = conf.shape
    h, w = hh // s, ww // s
    blocks = conf.astype(np.float32).reshape(*lead, h, s, w, s)
    return (blocks.sum(axis=(-1, -3), dtype=np.float32) / np.float32(s * s)).astype(np.float32)
