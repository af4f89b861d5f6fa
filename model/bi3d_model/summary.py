"""Parameter counts and multiply-accumulate counts per module (conv layers; element-wise ops ignored).

Conventions (as in the reference notes): Conv MAC = output elements x C_in x prod(k) / groups;
ConvTranspose MAC = input elements x C_out x prod(k) / groups.
"""

from __future__ import annotations

from typing import Any

import torch
from torch import nn

from .bi3d import Bi3DBinary, Bi3DContinuous, count_parameters
from .config import ModelConfig
from .featnet import FeatNet, FeatNetHR
from .refine import DispRefine, SegRefine
from .regnet import RegNet3D
from .segnet import SegNet2D


def conv_macs(module: nn.Module, *inputs: torch.Tensor) -> int:
    total = 0

    def hook(m: nn.Module, inp, out) -> None:
        nonlocal total
        k = 1
        for v in m.kernel_size:
            k *= v
        if isinstance(m, (nn.ConvTranspose2d, nn.ConvTranspose3d)):
            total += inp[0].numel() * m.out_channels * k // m.groups
        else:
            total += out.numel() * m.in_channels * k // m.groups

    handles = [
        m.register_forward_hook(hook)
        for m in module.modules()
        if isinstance(m, (nn.Conv2d, nn.Conv3d, nn.ConvTranspose2d, nn.ConvTranspose3d))
    ]
    try:
        with torch.no_grad():
            module(*inputs)
    finally:
        for h in handles:
            h.remove()
    return total


def macs_per_pixel(cfg: ModelConfig) -> dict[str, float]:
    """Convolution MACs per pixel of each stage, for throughput figures (the bundle's manifest carries
    them, so a benchmark can turn seconds into FLOP/s without the networks): every layer's output is
    the input area over a power of two, so MACs are exactly proportional to the area a stage sees.

    featnet: per input pixel and view; segnet: per canvas pixel (h x (w + max_shift) features) and plane;
    segrefine: per input pixel and plane; disprefine: per input pixel and request."""
    hp = cfg.min_input_size
    wp = hp + cfg.pad_multiple
    s = cfg.feature_stride
    h, w = hp // s, wp // s
    canvas = h * (w + cfg.max_shift)
    segnet = SegNet2D(cfg)
    return {
        "featnet_per_pixel": conv_macs(FeatNet(cfg), torch.zeros(1, 3, hp, wp)) / (hp * wp),
        "featnethr_per_pixel": conv_macs(FeatNetHR(cfg), torch.zeros(1, 3, hp, wp)) / (hp * wp),
        "segnet_per_canvas_pixel": conv_macs(segnet, torch.zeros(1, 2 * cfg.feat_channels, h, w + cfg.max_shift)) / canvas,
        "segrefine_per_pixel": conv_macs(SegRefine(cfg), torch.zeros(1, 1 + cfg.guide_channels, hp, wp)) / (hp * wp),
        "disprefine_per_pixel": conv_macs(DispRefine(cfg), torch.zeros(1, 4, hp, wp)) / (hp * wp),
    }


def summarize(cfg: ModelConfig, variant: str, height: int, width: int) -> dict[str, Any]:
    """Per-module params and MACs at a padded input size, and pipeline totals for the variant's modes."""
    if variant not in ("binary", "continuous2d", "continuous3d"):
        raise ValueError("variant must be binary, continuous2d or continuous3d")
    q = cfg.pad_multiple
    hp = max(-(-height // q) * q, cfg.min_input_size)
    wp = max(-(-width // q) * q, cfg.min_input_size)
    s = cfg.feature_stride
    h, w = hp // s, wp // s
    planes_full = cfg.max_shift + 1
    modules: dict[str, dict[str, Any]] = {}
    img = torch.zeros(1, 3, hp, wp)
    feat = FeatNet(cfg)
    modules["featnet"] = {"params": count_parameters(feat), "macs": conv_macs(feat, img), "runs": "2 per pair"}
    segnet = SegNet2D(cfg)
    canvas = torch.zeros(1, 2 * cfg.feat_channels, h, w + cfg.max_shift)
    modules["segnet"] = {"params": count_parameters(segnet), "macs": conv_macs(segnet, canvas), "runs": "1 per plane"}
    if variant == "binary":
        model: nn.Module = Bi3DBinary(cfg)
        hr = FeatNetHR(cfg)
        ref = SegRefine(cfg)
        modules["featnethr"] = {"params": count_parameters(hr), "macs": conv_macs(hr, img), "runs": "1 per pair"}
        modules["segrefine"] = {
            "params": count_parameters(ref),
            "macs": conv_macs(ref, torch.zeros(1, 1 + cfg.guide_channels, hp, wp)),
            "runs": "1 per plane",
        }
        fixed = 2 * modules["featnet"]["macs"] + modules["featnethr"]["macs"]
        per_plane = modules["segnet"]["macs"] + modules["segrefine"]["macs"]
        totals = {
            "fixed_macs": fixed,
            "per_plane_macs": per_plane,
            "binary_macs": fixed + per_plane,
            "quantized_levels_4_macs": fixed + 3 * per_plane,
            "quantized_levels_8_macs": fixed + 7 * per_plane,
            "quantized_levels_16_macs": fixed + 15 * per_plane,
        }
    else:
        reg = "3d" if variant == "continuous3d" else "2d"
        model = Bi3DContinuous(cfg, reg)
        dr = DispRefine(cfg)
        modules["disprefine"] = {
            "params": count_parameters(dr),
            "macs": conv_macs(dr, torch.zeros(1, 4, hp, wp)),
            "runs": "1 per request",
        }
        head = modules["disprefine"]["macs"]
        if reg == "3d":
            rn = RegNet3D(cfg)
            d = planes_full - 1
            modules["regnet3d"] = {
                "params": count_parameters(rn),
                "macs": conv_macs(rn, torch.zeros(1, cfg.feat_channels, h, w), torch.zeros(1, 1, d, h, w)),
                "runs": f"1 per request ({d} planes for the full range)",
            }
            head += modules["regnet3d"]["macs"]
        fixed = 2 * modules["featnet"]["macs"]
        totals = {
            "fixed_macs": fixed,
            "per_plane_macs": modules["segnet"]["macs"],
            "full_planes": planes_full,
            "full_macs": fixed + planes_full * modules["segnet"]["macs"] + head,
        }
    return {
        "config": cfg.name,
        "variant": variant,
        "input": [height, width],
        "padded_input": [hp, wp],
        "feature_size": [h, w],
        "parameters": count_parameters(model),
        "modules": modules,
        "totals": totals,
    }
