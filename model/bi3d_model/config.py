"""Architecture configurations.

`paper` is the reference Bi3D architecture exactly (NVlabs/Bi3D, CVPR 2020): its parameter counts are
36,375,209 (binary), 36,483,330 (continuous 2D) and 37,176,035 (continuous 3D), and the public
checkpoints load into it. `small` is a reduced-width variant for CPU serving; `tiny` exists for tests.
Every number the serving side needs (stride, pad multiple, max disparity, plane step) is derived here
and written into the bundle's manifest, so the Rust server never hard-codes a model fact.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any


@dataclass(frozen=True)
class ModelConfig:
    name: str
    # FeatNet (SPP feature extractor, output at 1/stride resolution)
    feat_channels: int = 32
    feat_fuse_channels: int = 64
    spp_pools: tuple[int, ...] = (64, 32, 16, 8)
    feat_blocks: int = 2
    feat_dilation: int = 2
    feature_stride: int = 3
    # FeatNetHR (full-resolution guide features for SegRefine)
    guide_channels: int = 16
    # SegNet2D encoder/decoder widths (5 scales each)
    segnet_encoder: tuple[int, ...] = (128, 256, 512, 512, 512)
    segnet_decoder: tuple[int, ...] = (512, 512, 256, 128, 64)
    # Extra matching cues appended to SegNet's input canvas: the mean product of the left features with
    # the plane-warped right features at residual offsets -K..K feature columns (a local cost curve whose
    # peak is on the "closer" side for k < 0 and the "farther" side for k > 0), and mean |left - right|.
    # 0 disables it (the paper); the small config uses it so that little training learns matching.
    segnet_correlation: int = 0
    # Wide matching cues: band edges in feature columns, e.g. (4, 8, 16, 32, 64) gives, on each side of the
    # plane, the best cosine similarity over residual offsets in (4, 8], (8, 16], (16, 32], (32, 64]
    # (sampled every max(1, lo // 8) columns). They say on which side, and how far, the best match lies
    # when it is beyond the local cost curve: without them a pixel far from the plane has no visible match
    # and the answer is a guess. () disables them (the paper).
    segnet_wide_bands: tuple[int, ...] = ()
    # SegRefine hidden width
    segrefine_channels: int = 8
    # DispRefine (StereoNet refinement)
    disprefine_channels: int = 32
    disprefine_dilations: tuple[int, ...] = (1, 2, 4, 8, 1, 1)
    # RegNet3D (GC-Net style 3D hourglass) base width
    regnet_channels: int = 16
    # Disparity range the planes may span, in full-resolution pixels.
    max_disparity: int = 192
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def max_shift(self) -> int:
        """Largest integer feature shift; also the extra canvas width SegNet sees (reference: 64)."""
        return self.max_disparity // self.feature_stride

    @property
    def segnet_downsample(self) -> int:
        return 2 ** len(self.segnet_encoder)

    @property
    def pad_multiple(self) -> int:
        """Input sides must be multiples of this: stride x SegNet's total downsampling (96 for paper)."""
        return self.feature_stride * self.segnet_downsample

    @property
    def min_input_size(self) -> int:
        """The coarsest SPP pool needs at least one cell at feature resolution."""
        m = max(self.spp_pools) * self.feature_stride
        q = self.pad_multiple
        return ((m + q - 1) // q) * q

    @property
    def regnet_plane_multiple(self) -> int:
        """RegNet3D downsamples the plane axis 4 times, so it needs (planes - 1) % 16 == 0."""
        return 16

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        for k, v in d.items():
            if isinstance(v, tuple):
                d[k] = list(v)
        return d

    @staticmethod
    def from_dict(d: dict[str, Any]) -> "ModelConfig":
        kw = dict(d)
        for f in dataclasses.fields(ModelConfig):
            if f.name in kw and isinstance(kw[f.name], list):
                kw[f.name] = tuple(kw[f.name])
        return ModelConfig(**kw)

    def __post_init__(self) -> None:
        if len(self.segnet_encoder) != 5 or len(self.segnet_decoder) != 5:
            raise ValueError("SegNet2D has exactly 5 encoder and 5 decoder scales")
        if self.max_disparity % self.feature_stride:
            raise ValueError("max_disparity must be a multiple of feature_stride")
        if self.max_shift % self.segnet_downsample:
            # SegNet sees a canvas w + max_shift wide and w is a multiple of the downsampling.
            raise ValueError("max_disparity / feature_stride must be a multiple of 2**5")


PAPER = ModelConfig(name="paper")

# Reduced widths for CPU serving: 16-ch features with one dilated block and a 3-level pyramid, 4-ch guide,
# SegNet at ~1/8 of the paper's width, plus local and wide matching cues. Latency on 2 cores: the README's
# benchmark table.
SMALL = ModelConfig(
    name="small",
    feat_channels=16,
    feat_fuse_channels=16,
    spp_pools=(32, 16, 8),
    feat_blocks=1,
    guide_channels=4,
    segnet_encoder=(32, 48, 64, 96, 128),
    segnet_decoder=(96, 64, 48, 32, 16),
    segrefine_channels=4,
    disprefine_channels=16,
    regnet_channels=8,
    segnet_correlation=4,
    segnet_wide_bands=(4, 8, 16, 32, 64),
)

# `small` without the wide cues: the architecture the shipped model's first two training stages ran on
# (its weights start the wide model, see `train --init-from`).
SMALL_LOCAL = dataclasses.replace(SMALL, name="small-local", segnet_wide_bands=())

# For unit tests and smoke training only.
TINY = ModelConfig(
    name="tiny",
    feat_channels=8,
    feat_fuse_channels=16,
    spp_pools=(16, 8),
    guide_channels=4,
    segnet_encoder=(16, 16, 24, 24, 32),
    segnet_decoder=(24, 24, 16, 16, 8),
    segrefine_channels=4,
    disprefine_channels=8,
    disprefine_dilations=(1, 2, 1),
    regnet_channels=4,
)

CONFIGS: dict[str, ModelConfig] = {c.name: c for c in (PAPER, SMALL, SMALL_LOCAL, TINY)}


def get_config(name: str) -> ModelConfig:
    try:
        return CONFIGS[name]
    except KeyError:
        raise ValueError(f"unknown config {name!r}; known: {', '.join(CONFIGS)}") from None
