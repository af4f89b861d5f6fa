"""Training on synthetic stereo, as in the paper: BCE on random planes per sample for the binary head,
BCE 0.1 + SmoothL1 0.9 (on the disparity) for the continuous head, Adam.

The shipped model trains both heads on one shared trunk at once: every step computes FeatNet once per
pair, K planes per pair through SegNet + SegRefine (binary BCE on the refined and on the raw
up-sampled logits), and for part of the batch a uniform plane range through SegNet + the continuous head.
Checkpoints keep model, optimizer, step and the best validation score, so `--resume` continues a run.
"""

from __future__ import annotations

import copy
import json
import math
import os
import tempfile
import time
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any, Callable, Iterator

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn
from torch.utils.data import DataLoader, IterableDataset, get_worker_info

from .bi3d import Bi3DJoint
from .config import ModelConfig, get_config
from .refine import GuidedFilter
from .serving import denormalize, plane_sweep_canvas
from .synth import SceneGenerator

VALIDATION_SEED = 1_000_000_000  # held-out synthetic scenes use seeds from here on; training never does


@dataclass
class Recipe:
    config: str = "small"
    regularization: str = "2d"
    steps: int = 2400
    # Phase 1 trains the trunk and SegRefine on binary BCE alone (as the paper trains Bi3DNet before the
    # continuous head); phase 2 adds the continuous head.
    binary_only_steps: int = 1700
    # In phase 2 the continuous loss reaches the shared trunk with this weight on its gradient, so the
    # pixel-scaled SmoothL1 cannot swamp what the binary BCE taught SegNet.
    continuous_trunk_grad: float = 0.1
    batch: int = 8
    crop_height: int = 192
    crop_width: int = 288
    planes_per_sample: int = 4
    continuous_samples: int = 2
    continuous_planes: tuple[int, int] = (5, 17)
    # Every N steps one sample runs the full 0..max range (65 planes), so DispRefine also learns the
    # normalisation of full mode (0: never).
    full_range_every: int = 5
    lr: float = 1e-3
    lr_final: float = 5e-5
    warmup_steps: int = 100
    seed: int = 2
    threads: int = 2
    workers: int = 1
    validate_every: int = 200
    validation_scenes: int = 24
    # The held-out scenes that pick the checkpoint take seeds VALIDATION_SEED + offset + 0.. (0: the seeds
    # `make eval-default` renders at 384x640, so a run selected there is scored on related scenes).
    validation_offset: int = 0
    # Checkpoint score: decidable binary accuracy - epe_weight * full-mode EPE (px). 0.002 weighs 1 px of
    # EPE as 0.2 points of binary; a small weight (e.g. 0.0002) makes binary the choice and EPE a tie-break.
    epe_weight: float = 0.002
    patience: int = 8  # validations without improvement before stopping
    checkpoint_every: int = 100
    max_hours: float = 0.0  # stop after this wall time (0: no limit)
    # The networks run under bfloat16 autocast on CPU (faster here); the disparity arithmetic, the
    # residual of DispRefine and the losses stay float32, since bf16 cannot hold sub-pixel disparities.
    bf16_trunk: bool = True
    # Also report accuracy on the real dev pairs at each validation (monitoring only).
    monitor_dev: bool = True
    # Each training pair is rendered on a canvas this many times the crop (chosen per pair, uniformly from
    # the list) and a crop-sized window is cut from it, so the network also sees surfaces as large as a
    # full-resolution image shows them (a 960x540 frame is ~2.8 crops high). (1.0,): render at crop size.
    scene_scales: tuple[float, ...] = (1.0,)
    # Fraction of the planes per sample drawn uniformly over [0, max] (the rest sit near the ground truth
    # of a random pixel): the far-from-every-match cases where false "closer" answers come from.
    uniform_planes: float = 0.25
    # Share of surfaces whose texture contrast is cut to 5-40 % (SceneGenerator.low_contrast): plain walls
    # and boxes, where a match far from the plane is ambiguous and the answer must come from context.
    low_contrast: float = 0.0
    # Share of training pairs given real-camera artefacts (camera_artifacts: vignetting, sub-pixel
    # vertical misalignment, JPEG); validation scenes never get them.
    camera: float = 0.0
    # Extra weight of the binary BCE on pixels within `boundary_radius` px of a change of the plane's label
    # (w = 1 + boundary_weight there, the loss normalised by the mean weight): the band beside depth edges
    # where the foreground's "closer" spreads over the background and half-occluded pixels have no match.
    boundary_weight: float = 0.0
    boundary_radius: int = 8
    # Held-out synthetic scenes for checkpoint selection, rendered at this size (HxW).
    validation_size: tuple[int, int] = (192, 384)
    # Exponential moving average of the weights (0: off): w_avg <- d * w_avg + (1 - d) * w after every
    # step. Validated beside the raw weights; the better of the two becomes best.pt.
    ema_decay: float = 0.0
    # Start a new run from this checkpoint's weights (architectures may differ by the wide SegNet cues,
    # which start at zero weight); the optimizer and the step count start fresh.
    init_from: str = ""
    # End the run at this step although the learning-rate schedule spans `steps` (0: at `steps`); how a
    # run that was stopped by hand, or by max_hours, is reproduced.
    stop_at: int = 0
    # Train and select as a bundle serves (a bundle directory; "": off). Its serving additions (the binary
    # head's guided filter, SegNet's left border, the upscale rule) are read from its manifest: the binary
    # BCE is taken on the guided-filtered confidence (what the binary head answers), and each validation
    # exports the weights with those additions and scores the exported graphs through the served pipeline
    # (ONNX Runtime: left border and guided filter in the binary accuracy, full mode's monotone AUC as the
    # EPE), so the checkpoint is picked on what a request gets rather than on the training graph.
    served_like: str = ""

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        for k, v in d.items():
            if isinstance(v, tuple):
                d[k] = list(v)
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "Recipe":
        """A checkpoint's recipe (`to_dict`); fields it predates keep their defaults, lists become tuples."""
        known = {f.name for f in fields(cls)}
        return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in d.items() if k in known})


def selection_score(v: dict[str, float], epe_weight: float) -> float:
    """How a checkpoint is picked on held-out synthetic scenes: decidable binary accuracy - epe_weight x
    full-range EPE (px), of `validate`'s figures (the dev pairs' never enter it)."""
    return v["val_binary_acc_decidable"] - epe_weight * v["val_epe"]


class SyntheticStereo(IterableDataset):
    """Endless stream of generated pairs; each worker takes its own disjoint seed sequence.

    With `scales`, pair i is rendered on a canvas `scale` times the crop (scale drawn per pair) and a
    random crop-sized window is cut out; cutting the same columns from both views keeps the disparity."""

    def __init__(
        self,
        height: int,
        width: int,
        max_disparity: float,
        seed: int,
        start: int = 0,
        scales: tuple[float, ...] = (1.0,),
        low_contrast: float = 0.0,
        camera: float = 0.0,
    ) -> None:
        self.height, self.width = height, width
        self.camera = camera
        self.max_disparity = max_disparity
        self.seed = seed
        self.start = start
        self.scales = tuple(scales)
        self.low_contrast = low_contrast
        self._gens: dict[tuple[int, int], SceneGenerator] = {}

    def _generator(self, h: int, w: int) -> SceneGenerator:
        if (h, w) not in self._gens:
            self._gens[(h, w)] = SceneGenerator(h, w, self.max_disparity, low_contrast=self.low_contrast)
        return self._gens[(h, w)]

    def pair(self, i: int) -> dict[str, np.ndarray]:
        seed = self.seed * 100_000_000 + i
        h, w = self.height, self.width
        if self.scales == (1.0,):
            # Crop-size scenes only: render straight at crop size and draw nothing else from the seed, so a
            # recipe without scene_scales sees exactly the sample stream the first training stage saw.
            s = self._generator(h, w).sample(seed)
        else:
            rng = np.random.default_rng([seed, 7])
            z = float(self.scales[int(rng.integers(0, len(self.scales)))])
            ch, cw = max(h, round(h * z)), max(w, round(w * z))
            s = self._generator(ch, cw).sample(seed)
            y0 = int(rng.integers(0, ch - h + 1))
            x0 = int(rng.integers(0, cw - w + 1))
            s = {k: v[y0 : y0 + h, x0 : x0 + w] for k, v in s.items()}
        if self.camera > 0:
            # its own random stream: the scene, the crop and the rest of the sample stay what they were
            rng = np.random.default_rng([seed, 11])
            if rng.random() < self.camera:
                s = {**s, **camera_artifacts(rng, s["left"], s["right"])}
        return {
            "left": normalize(s["left"]),
            "right": normalize(s["right"]),
            "disparity": np.ascontiguousarray(s["disparity"], np.float32),
        }

    def __iter__(self) -> Iterator[dict[str, np.ndarray]]:
        info = get_worker_info()
        wid, nw = (info.id, info.num_workers) if info else (0, 1)
        i = self.start + wid
        while True:
            yield self.pair(i)
            i += nw


def camera_artifacts(rng: np.random.Generator, left: np.ndarray, right: np.ndarray) -> dict[str, np.ndarray]:
    """What real rigs add that the renderer does not, on RGB [H,W,3] views in [0,1]: vignetting (each
    lens its own strength and centre), a sub-pixel vertical misalignment of the right view (rectification
    is never exact; the ground truth stays horizontal), and JPEG compression of both views at one
    quality. The ground truth is unchanged."""
    from PIL import Image
    import io

    h, w = left.shape[:2]
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float32)
    k = rng.uniform(0.0, 0.35)
    out = []
    for img in (left, right):
        cy, cx = h / 2 * rng.uniform(0.9, 1.1), w / 2 * rng.uniform(0.9, 1.1)
        r2 = ((ys - cy) ** 2 + (xs - cx) ** 2) / (0.25 * (h * h + w * w))
        out.append(img * (1.0 - k * rng.uniform(0.8, 1.2) * r2)[..., None])
    dy = rng.uniform(-0.6, 0.6)
    if abs(dy) > 0.05:
        # row y of the new view samples row y + dy of the old one (edge rows repeat)
        y0 = np.clip(np.floor(np.arange(h) + dy).astype(int), 0, h - 1)
        y1 = np.clip(y0 + 1, 0, h - 1)
        f = np.float32((dy % 1.0))
        out[1] = out[1][y0] * (1 - f) + out[1][y1] * f
    if rng.random() < 0.5:
        q = int(rng.integers(55, 96))
        for i, img in enumerate(out):
            buf = io.BytesIO()
            Image.fromarray((np.clip(img, 0, 1) * 255 + 0.5).astype(np.uint8)).save(buf, "JPEG", quality=q)
            out[i] = np.asarray(Image.open(io.BytesIO(buf.getvalue())).convert("RGB"), np.float32) / 255.0
    return {"left": np.clip(out[0], 0, 1).astype(np.float32), "right": np.clip(out[1], 0, 1).astype(np.float32)}


def normalize(img: np.ndarray) -> np.ndarray:
    """RGB [H,W,3] in [0,1] -> [3,H,W] in [-1,1] (mean 0.5, std 0.5, as the manifest says)."""
    return np.ascontiguousarray((img.transpose(2, 0, 1) - 0.5) / 0.5, np.float32)


def sample_plane_shifts(
    disparity: torch.Tensor, k: int, max_shift: int, stride: int, gen: torch.Generator, near_fraction: float = 0.75
) -> torch.Tensor:
    """[B,H,W] ground truth -> [B,k] integer shifts: most near the disparity of a random pixel (within
    one feature column: the hard planes, where sub-pixel classification is learned), the rest uniform
    over [0, max_shift] (so the far-from-everything cases are seen too)."""
    b = disparity.shape[0]
    flat = disparity.reshape(b, -1)
    out = torch.empty(b, k, dtype=torch.int64)
    near = max(1, round(k * near_fraction))
    for i in range(b):
        for j in range(k):
            if j >= near:
                out[i, j] = int(torch.randint(0, max_shift + 1, (1,), generator=gen))
            else:
                px = int(torch.randint(0, flat.shape[1], (1,), generator=gen))
                jitter = float(torch.empty(1).uniform_(-1.0, 1.0, generator=gen))
                s = round(float(flat[i, px]) / stride + jitter)
                out[i, j] = min(max(s, 0), max_shift)
    return out


def trunk_autocast(enabled: bool, device: torch.device | str = "cpu"):
    """bf16 autocast of the networks on the device they run on (the CPU here, CUDA in a GPU burst)."""
    return torch.autocast(torch.device(device).type, dtype=torch.bfloat16, enabled=enabled)


def model_device(model: nn.Module) -> torch.device:
    """Where the model's weights live: the step and the validation put their tensors there."""
    return next(model.parameters()).device


def boundary_band(target: torch.Tensor, radius: int) -> torch.Tensor:
    """[N,1,H,W] 0/1 labels -> [N,1,H,W] bool: pixels with both labels within `radius` px (a square window)."""
    k = 2 * radius + 1
    hi = F.max_pool2d(target, k, stride=1, padding=radius)
    lo = -F.max_pool2d(-target, k, stride=1, padding=radius)
    return hi > lo


def weighted_bce(logits: torch.Tensor, target: torch.Tensor, weight: torch.Tensor | None) -> torch.Tensor:
    if weight is None:
        return F.binary_cross_entropy_with_logits(logits, target)
    return (F.binary_cross_entropy_with_logits(logits, target, reduction="none") * weight).sum() / weight.sum()


def binary_loss(
    model: Bi3DJoint,
    feats: torch.Tensor,
    guide: torch.Tensor,
    disparity: torch.Tensor,
    shifts: torch.Tensor,
    bf16: bool = False,
    boundary_weight: float = 0.0,
    boundary_radius: int = 8,
    guided: tuple[GuidedFilter, torch.Tensor] | None = None,
) -> tuple[torch.Tensor, dict[str, float]]:
    """BCE of the refined and (half-weighted) the unrefined "closer" logits. With `guided` (the filter
    and the left images in [0, 1], [B,3,H,W]) the refined term is taken on the filtered confidence."""
    cfg = model.cfg
    dev = feats.device
    b, k = shifts.shape
    half = feats.shape[0] // 2
    req = torch.arange(b, device=dev).repeat_interleave(k)
    sh = shifts.reshape(-1).to(dev)
    w = feats.shape[3]
    with trunk_autocast(bf16, dev):
        canvas = plane_sweep_canvas(feats[:half], feats[half:], req, sh, cfg.max_shift)
        logits = model.segnet(canvas)[..., :w]
    logits = logits.float()
    size = disparity.shape[1:]
    up = F.interpolate(logits, size=size, mode="bilinear", align_corners=False)
    with trunk_autocast(bf16, dev):
        refined = model.segrefine(torch.cat([up, guide.index_select(0, req)], 1))
    refined = refined.float()
    planes = (sh * cfg.feature_stride).float().reshape(-1, 1, 1, 1)
    target = (disparity.index_select(0, req).unsqueeze(1) > planes).float()
    weight, band = None, None
    if boundary_weight > 0:
        band = boundary_band(target, boundary_radius)
        weight = 1.0 + boundary_weight * band.float()
    if guided is None:
        l_ref = weighted_bce(refined, target, weight)
        closer = refined >= 0
    else:
        gf, image = guided
        conf = gf(torch.sigmoid(refined), image.index_select(0, req)).clamp(1e-4, 1 - 1e-4)
        l_ref = weighted_bce(torch.logit(conf), target, weight)
        closer = conf >= 0.5
    l_raw = weighted_bce(up, target, weight)
    with torch.no_grad():
        right = closer.float() == target
        stats = {"bin_bce": l_ref.item(), "bin_acc": right.float().mean().item()}
        if band is not None and band.any():
            stats["band_acc"] = right[band].float().mean().item()
    return l_ref + 0.5 * l_raw, stats


def scale_grad(x: torch.Tensor, factor: float) -> torch.Tensor:
    """Identity forward; the gradient flowing back through it is multiplied by `factor`."""
    if factor == 1.0:
        return x
    return x.detach() + factor * (x - x.detach())


def continuous_forward(
    model: Bi3DJoint,
    fl: torch.Tensor,
    fr: torch.Tensor,
    left: torch.Tensor,
    d_min: int,
    n: int,
    bf16: bool = False,
    trunk_grad: float = 1.0,
) -> tuple[torch.Tensor, torch.Tensor]:
    """The continuous head in training mode for one uniform range: -> (prob [B,L,H,W], disparity [B,1,H,W])."""
    cfg = model.cfg
    s = cfg.feature_stride
    dev = fl.device
    b = fl.shape[0]
    req = torch.arange(b, device=dev).repeat_interleave(n)
    shifts = (torch.arange(n, device=dev) + d_min // s).repeat(b)
    w = fl.shape[3]
    with trunk_autocast(bf16, dev):
        logits = model.segnet(plane_sweep_canvas(fl, fr, req, shifts, cfg.max_shift))[..., :w]
    vol = scale_grad(logits.float(), trunk_grad).reshape(b, 1, n, fl.shape[2], w)
    if model.regularization == "3d":
        vol = torch.cat([vol[:, :, :1], model.regnet3d(fl, vol[:, :, 1:])], 2)
    up = F.interpolate(vol, size=(s * n, left.shape[2], left.shape[3]), mode="trilinear", align_corners=False)
    logit_levels = up[:, 0, 1:-1]
    prob = torch.sigmoid(logit_levels)
    levels = prob.shape[1]
    with trunk_autocast(bf16, dev):
        # DispRefine's residual add stays float32: bf16 conv output + float32 input promotes
        disp_norm = model.disprefine(torch.cat([prob.mean(1, keepdim=True), left], 1))
    disp = disp_norm.float() * levels + (d_min - 0.5)
    return logit_levels, disp


def continuous_loss(
    model: Bi3DJoint,
    fl: torch.Tensor,
    fr: torch.Tensor,
    left: torch.Tensor,
    disparity: torch.Tensor,
    d_min: int,
    n: int,
    bf16: bool = False,
    trunk_grad: float = 1.0,
) -> tuple[torch.Tensor, dict[str, float]]:
    logit_levels, disp = continuous_forward(model, fl, fr, left, d_min, n, bf16, trunk_grad)
    levels = logit_levels.shape[1]
    level_disp = (torch.arange(levels, dtype=torch.float32, device=disparity.device) + d_min).reshape(1, -1, 1, 1)
    target = (disparity.unsqueeze(1) > level_disp).float()
    bce = F.binary_cross_entropy_with_logits(logit_levels, target)
    d_max = d_min + levels - 1
    in_range = (disparity >= d_min) & (disparity <= d_max)
    if in_range.any():
        l1 = F.smooth_l1_loss(disp[:, 0][in_range], disparity[in_range])
        epe = (disp[:, 0][in_range] - disparity[in_range]).abs().mean().item()
    else:
        l1 = disp.sum() * 0.0
        epe = float("nan")
    return 0.1 * bce + 0.9 * l1, {"cont_bce": bce.item(), "cont_l1": l1.item(), "cont_epe": epe}


def lr_at(step: int, r: Recipe) -> float:
    if step < r.warmup_steps:
        return r.lr * (step + 1) / r.warmup_steps
    t = min(1.0, (step - r.warmup_steps) / max(1, r.steps - r.warmup_steps))
    return r.lr_final + 0.5 * (r.lr - r.lr_final) * (1 + math.cos(math.pi * t))


def train_step(
    model: Bi3DJoint,
    opt: torch.optim.Optimizer,
    batch: dict[str, torch.Tensor],
    r: Recipe,
    step: int,
    gen: torch.Generator,
    guided_filter: GuidedFilter | None = None,
) -> dict[str, float]:
    """One optimizer step of the paper's losses on a batch of pairs, on the device the model is on (the
    batch comes from the loader on the CPU; the planes are drawn there from the CPU copy of the ground
    truth, so the draw is the same on every device). `make train-default` and the GPU burst both run it."""
    cfg = model.cfg
    dev = model_device(model)
    disp_cpu = batch["disparity"]
    left, right, disp = (batch[k].to(dev, non_blocking=True) for k in ("left", "right", "disparity"))
    b = left.shape[0]
    model.train()
    with trunk_autocast(r.bf16_trunk, dev):
        feats = model.featnet(torch.cat([left, right], 0))
        guide = model.featnethr(left)
    feats = feats.float()
    guide = guide.float()
    shifts = sample_plane_shifts(disp_cpu, r.planes_per_sample, cfg.max_shift, cfg.feature_stride, gen, 1.0 - r.uniform_planes)
    guided = None if guided_filter is None else (guided_filter, denormalize(left))
    loss, stats = binary_loss(model, feats, guide, disp, shifts, r.bf16_trunk, r.boundary_weight, r.boundary_radius, guided)
    if r.continuous_samples > 0 and step >= r.binary_only_steps:
        c = min(r.continuous_samples, b)
        s = cfg.feature_stride
        if r.full_range_every and step % r.full_range_every == 0:
            d_min, n = 0, cfg.max_shift + 1
            c = 1
        else:
            lo, hi = r.continuous_planes
            if model.regularization == "3d":
                n = cfg.regnet_plane_multiple + 1
            else:
                n = int(torch.randint(lo, hi + 1, (1,), generator=gen))
            # centre the range on the disparities present in these samples
            med = float(disp_cpu[:c].median()) / s
            start = round(med - n / 2 + float(torch.empty(1).uniform_(-n / 3, n / 3, generator=gen)))
            start = min(max(start, 0), cfg.max_shift - (n - 1))
            d_min = start * s
        l_c, st_c = continuous_loss(
            model, feats[:c], feats[b : b + c], left[:c], disp[:c], d_min, n, r.bf16_trunk, r.continuous_trunk_grad
        )
        loss = loss + l_c
        stats.update(st_c)
    opt.zero_grad(set_to_none=True)
    loss.backward()
    torch.nn.utils.clip_grad_norm_(model.parameters(), 5.0)
    opt.step()
    stats["loss"] = loss.item()
    return stats


def _plane_accuracy(conf: torch.Tensor, gt: torch.Tensor, plane: float, margin: float = 0.0) -> float:
    m = torch.isfinite(gt) & ((gt - plane).abs() > margin)
    if not m.any():
        return float("nan")
    return ((conf >= 0.5) == (gt > plane))[m].float().mean().item()


Confidences = Callable[[dict[str, np.ndarray], list[int]], torch.Tensor]
FullDepth = Callable[[dict[str, np.ndarray]], torch.Tensor]


def score_scenes(
    scenes: list[dict[str, np.ndarray]],
    dev: list[dict[str, np.ndarray]] | None,
    stride: int,
    max_disparity: int,
    confidences: Confidences,
    full: FullDepth,
) -> dict[str, float]:
    """The selection figures, whoever answers: binary accuracy at the planes nearest the 25/50/75th
    percentile of each scene's disparity (all pixels, and "decidable" pixels more than 1 px from the
    plane) and the full-range EPE on the held-out `scenes` (`val_*`); binary accuracy on the `dev` pairs
    (`dev_*`), which are monitored and never pick a checkpoint."""

    def planes_of(gt: np.ndarray) -> list[int]:
        v = gt[np.isfinite(gt)].astype(np.float64)
        return sorted({min(int(math.floor(float(np.percentile(v, q)) / stride + 0.5)) * stride, max_disparity)
                       for q in (25, 50, 75)})

    def run(items, with_epe: bool) -> dict[str, float]:
        acc, dec, epes = [], [], []
        for sc in items:
            gt = torch.from_numpy(sc["disparity"])
            planes = planes_of(sc["disparity"])
            conf = confidences(sc, planes)
            for i, p in enumerate(planes):
                acc.append(_plane_accuracy(conf[i], gt, p))
                dec.append(_plane_accuracy(conf[i], gt, p, 1.0))
            if with_epe:
                ok = torch.isfinite(gt)
                epes.append((full(sc) - gt)[ok].abs().mean().item())
        out = {"binary_acc": float(np.nanmean(acc)), "binary_acc_decidable": float(np.nanmean(dec))}
        if with_epe:
            out["epe"] = float(np.mean(epes))
        return out

    v = {f"val_{k}": x for k, x in run(scenes, True).items()}
    if dev:
        v.update({f"dev_{k}": x for k, x in run(dev, False).items()})
    return v


@torch.no_grad()
def validate(
    model: Bi3DJoint,
    scenes: list[dict[str, np.ndarray]],
    dev: list[dict[str, np.ndarray]] | None = None,
    served: dict[str, Any] | None = None,
) -> dict[str, float]:
    """Held-out synthetic scenes scored by `score_scenes`; `dev` pairs (real, with ground truth) are
    reported for monitoring only; they never pick a checkpoint.

    Without `served` the training graphs answer (binary: SegRefine's confidence; EPE: the continuous
    head, RegNet and DispRefine), on the device the model is on. With `served` (`export.serving_additions`
    of a bundle) the weights are exported with those additions and the exported graphs answer through
    the served pipeline (`validate_bundle`)."""
    model.eval()
    cfg = model.cfg
    if served is not None:
        from .export import BundleSpec, export_bundle

        with tempfile.TemporaryDirectory(prefix="bi3d-validate-") as tmp:
            spec = BundleSpec.from_joint(model, "validation", "the training run's weights", "n/a", "", served["guided_filter"],
                                         served["upscale"], served["left_border"])
            export_bundle(spec, tmp)
            return validate_bundle(tmp, scenes, dev, threads=torch.get_num_threads())

    dev_ = model_device(model)
    binary, cont = model.binary_model(), model.continuous_model()

    def tensors(sc):
        return (torch.from_numpy(normalize(sc["left"]))[None].to(dev_), torch.from_numpy(normalize(sc["right"]))[None].to(dev_))

    def confidences(sc, planes):
        return binary(*tensors(sc), planes)[1][0].float().cpu()

    def full(sc):
        return cont(*tensors(sc), 0, cfg.max_disparity)[1][0, 0].float().cpu()

    return score_scenes(scenes, dev, cfg.feature_stride, cfg.max_disparity, confidences, full)


def validate_bundle(
    bundle_dir: str | os.PathLike,
    scenes: list[dict[str, np.ndarray]],
    dev: list[dict[str, np.ndarray]] | None = None,
    threads: int | None = None,
) -> dict[str, float]:
    """`score_scenes` of an exported bundle through the served pipeline, as `make eval-default` runs it:
    the binary head with its left border and guided filter, full mode's EPE from the monotone AUC, at
    the scenes' own size (the default `upscale=1`). The figures a shipped bundle is chosen by."""
    from .pipeline import Bundle

    bundle = Bundle(bundle_dir, threads=threads)

    def prepared(sc):
        # dev pairs come padded to the model's multiple (`dev_pairs`); the served pipeline pads them itself
        top, left = sc.get("pad", (0, 0))
        return bundle.prepare(sc["left"][top:, left:], sc["right"][top:, left:]), top, left

    def confidences(sc, planes):
        p, top, left = prepared(sc)
        conf = bundle.binary_confidence(p, planes)
        return torch.from_numpy(np.pad(conf, [(0, 0), (top, 0), (left, 0)], constant_values=0.5))

    def full(sc):
        p, top, left = prepared(sc)
        return torch.from_numpy(np.pad(bundle.full(p).disparity, [(top, 0), (left, 0)]))

    return score_scenes(scenes, dev, bundle.stride, bundle.max_disparity, confidences, full)


DEV_PAIRS = Path(__file__).resolve().parents[2] / "tests" / "data"


def dev_pairs(max_side: int = 1024, root: str | os.PathLike = DEV_PAIRS) -> list[dict[str, np.ndarray]]:
    """The real dev pairs (tests/data of the repository) padded to the model's multiple, for monitoring."""
    from .pipeline import load_image

    root = Path(root)
    out = []
    if not root.exists():
        return out
    for d in sorted(root.iterdir()):
        if not (d / "disp.npy").exists():
            continue
        left, right = load_image(d / "left.png"), load_image(d / "right.png")
        gt = np.load(d / "disp.npy").astype(np.float32)
        h, w = gt.shape
        if max(h, w) > max_side:
            continue
        hp, wp = -(-h // 96) * 96, -(-w // 96) * 96

        def pad(a: np.ndarray, value: float) -> np.ndarray:
            widths = [(hp - h, 0), (wp - w, 0)] + [(0, 0)] * (a.ndim - 2)
            return np.pad(a, widths, constant_values=value)

        # images padded with mid-grey (0 after normalisation), ground truth with NaN
        out.append({"left": pad(left, 0.5), "right": pad(right, 0.5), "disparity": pad(gt, np.nan), "name": d.name,
                    "pad": (hp - h, wp - w)})
    return out


def validation_scenes(r: Recipe, cfg: ModelConfig) -> list[dict[str, np.ndarray]]:
    """Held-out synthetic scenes (seeds never used for training), at the recipe's size except for tiny tests."""
    size = tuple(r.validation_size) if r.config != "tiny" else (r.crop_height, r.crop_width)
    gen = SceneGenerator(*size, cfg.max_disparity)
    return [gen.sample(VALIDATION_SEED + r.validation_offset + i) for i in range(r.validation_scenes)]


class WeightAverage:
    """Exponential moving average of a model's floating-point state (integer buffers are copied)."""

    def __init__(self, model: nn.Module, decay: float, state: dict[str, torch.Tensor] | None = None) -> None:
        self.decay = decay
        own = model.state_dict()
        if state is not None and state.keys() == own.keys():
            self.state = {k: v.detach().clone() for k, v in state.items()}
        else:
            self.state = {k: v.detach().clone() for k, v in own.items()}

    @torch.no_grad()
    def update(self, model: nn.Module) -> None:
        for k, v in model.state_dict().items():
            a = self.state[k]
            if a.is_floating_point():
                a.mul_(self.decay).add_(v.detach(), alpha=1.0 - self.decay)
            else:
                a.copy_(v)

    def model(self, model: Bi3DJoint) -> Bi3DJoint:
        """A copy of `model` holding the averaged weights."""
        m = copy.deepcopy(model)
        m.load_state_dict(self.state)
        return m


def save_checkpoint(
    path: Path, model: Bi3DJoint, opt, step: int, recipe: Recipe, best: dict, history: list, stages: list | None = None,
    average: WeightAverage | None = None, weights: dict[str, torch.Tensor] | None = None,
) -> None:
    """`weights`: the state to store instead of the model's (best.pt of the averaged weights)."""
    tmp = path.with_suffix(".tmp")
    torch.save(
        {
            "format": "bi3d-serve-checkpoint",
            "config": model.cfg.to_dict(),
            "regularization": model.regularization,
            "step": step,
            "state_dict": weights if weights is not None else model.state_dict(),
            "optimizer": opt.state_dict() if opt is not None else None,
            "ema_state": average.state if average is not None else None,
            "recipe": recipe.to_dict(),
            "best": best,
            "history": history,
            # how the run got here: one entry per stage (a resume under another recipe, a start from weights)
            "stages": stages or [],
        },
        tmp,
    )
    os.replace(tmp, path)


def read_checkpoint(path: str | os.PathLike) -> dict[str, Any]:
    ck = torch.load(path, map_location="cpu", weights_only=False)
    if ck.get("format") != "bi3d-serve-checkpoint":
        raise ValueError(f"{path}: not a bi3d-serve training checkpoint (use `convert` for NVlabs checkpoints)")
    return ck


def load_joint(path: str | os.PathLike) -> tuple[Bi3DJoint, dict[str, Any]]:
    ck = read_checkpoint(path)
    model = Bi3DJoint(ModelConfig.from_dict(ck["config"]), ck.get("regularization", "2d"))
    model.load_state_dict(ck["state_dict"])
    return model, ck


def checkpoint_from_bundle(bundle_dir: str | os.PathLike, path: str | os.PathLike) -> dict[str, Any]:
    """A training checkpoint holding a bundle's weights exactly (`export.joint_from_bundle`), with no
    optimizer state: what `train --init-from` starts a new stage from when the run that made the bundle
    is not at hand (model/checkpoints/ keeps the latest stage's training state)."""
    from .export import joint_from_bundle
    from .manifest import read_manifest

    model = joint_from_bundle(bundle_dir)
    m = read_manifest(bundle_dir)
    recipe = Recipe()
    recipe.config = model.cfg.name
    recipe.regularization = model.regularization
    stage = {"from_bundle": m["name"], "weights": m.get("provenance", {}).get("weights", "")}
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    save_checkpoint(p, model, None, 0, recipe, {}, [], [stage])
    return stage


def init_state(model: Bi3DJoint, path: str | os.PathLike) -> dict[str, torch.Tensor]:
    """The weights of checkpoint `path`, fitted to `model` (see SegNet2D.adapt_state_dict)."""
    state = read_checkpoint(path)["state_dict"]
    seg = {k[len("segnet."):]: v for k, v in state.items() if k.startswith("segnet.")}
    seg = model.segnet.adapt_state_dict(seg)
    return {**{k: v for k, v in state.items() if not k.startswith("segnet.")}, **{f"segnet.{k}": v for k, v in seg.items()}}


def train(recipe: Recipe, out_dir: str | os.PathLike, resume: bool = False, progress: bool = True) -> dict[str, Any]:
    from tqdm import tqdm

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    torch.set_num_threads(recipe.threads)
    torch.manual_seed(recipe.seed)
    cfg = get_config(recipe.config)
    model = Bi3DJoint(cfg, recipe.regularization)
    opt = torch.optim.Adam(model.parameters(), lr=recipe.lr)
    step = 0
    best: dict[str, Any] = {}
    history: list[dict[str, Any]] = []
    stages: list[dict[str, Any]] = []
    last = out / "last.pt"
    average: WeightAverage | None = None
    if resume and last.exists():
        ck = read_checkpoint(last)
        model.load_state_dict(ck["state_dict"])
        if recipe.ema_decay > 0:
            average = WeightAverage(model, recipe.ema_decay, ck.get("ema_state"))
        opt.load_state_dict(ck["optimizer"])
        step = int(ck["step"])
        best = ck.get("best", {})
        history = ck.get("history", [])
        stages = ck.get("stages", [])
        before = {**Recipe().to_dict(), **ck.get("recipe", {})}  # fields newer than the checkpoint: defaults
        now = recipe.to_dict()
        selection = ("validation_size", "validation_scenes", "validation_offset", "served_like", "epe_weight")
        if [before[k] for k in selection] != [now[k] for k in selection]:
            # a different held-out set or scoring: its scores do not compare with the old best, so selection restarts
            best = {}
        if before != now:
            # a new stage (e.g. fine-tuning under other data settings): record where it started
            stages.append({"from_step": step, "recipe": now})
    elif recipe.init_from:
        model.load_state_dict(init_state(model, recipe.init_from))
        stages.append({"from_step": 0, "init_from": str(recipe.init_from), "recipe": recipe.to_dict()})
    if recipe.ema_decay > 0 and average is None:
        average = WeightAverage(model, recipe.ema_decay)
    (out / "recipe.json").write_text(json.dumps(recipe.to_dict(), indent=2) + "\n")
    data = SyntheticStereo(recipe.crop_height, recipe.crop_width, cfg.max_disparity, recipe.seed, start=step * recipe.batch,
                           scales=recipe.scene_scales,
                           low_contrast=recipe.low_contrast, camera=recipe.camera)
    loader = DataLoader(
        data,
        batch_size=recipe.batch,
        num_workers=recipe.workers,
        persistent_workers=recipe.workers > 0,
        prefetch_factor=4 if recipe.workers > 0 else None,
    )
    val = validation_scenes(recipe, cfg)
    served, guided_filter = None, None
    if recipe.served_like:
        from .export import serving_additions
        from .manifest import read_manifest

        served = serving_additions(read_manifest(recipe.served_like))
        if served["guided_filter"]:
            guided_filter = GuidedFilter.from_spec(served["guided_filter"])
    dev = dev_pairs() if recipe.monitor_dev else None
    gen = torch.Generator().manual_seed(recipe.seed * 7919 + step)
    started = time.time()
    bar = tqdm(total=recipe.steps, initial=step, disable=not progress, dynamic_ncols=True, mininterval=5)
    ema: dict[str, float] = {}
    stale = 0 if not best else int(best.get("stale", 0))
    t_last = time.time()

    for batch in loader:
        if step >= recipe.steps or (recipe.stop_at and step >= recipe.stop_at):
            break
        for g in opt.param_groups:
            g["lr"] = lr_at(step, recipe)
        stats = train_step(model, opt, batch, recipe, step, gen, guided_filter)
        if average is not None:
            average.update(model)
        step += 1
        for k, v in stats.items():
            if not math.isnan(v):
                ema[k] = v if k not in ema else 0.95 * ema[k] + 0.05 * v
        now = time.time()
        rate = recipe.batch / max(now - t_last, 1e-6)
        t_last = now
        bar.set_postfix(loss=f"{ema['loss']:.3f}", acc=f"{ema.get('bin_acc', 0):.3f}", epe=f"{ema.get('cont_epe', 0):.2f}",
                        pairs_s=f"{rate:.1f}", refresh=False)
        bar.update(1)
        if step % recipe.checkpoint_every == 0:
            save_checkpoint(last, model, opt, step, recipe, best, history, stages, average)
        if step % recipe.validate_every == 0 or step == recipe.steps or step == recipe.stop_at:
            v = validate(model, val, dev, served)
            v.update({"step": step, "lr": lr_at(step, recipe), "hours": (time.time() - started) / 3600,
                      **{f"train_{k}": val_ for k, val_ in ema.items()}})
            score = selection_score(v, recipe.epe_weight)
            weights, chosen = None, "raw"
            if average is not None:
                va = validate(average.model(model), val, dev, served)
                v.update({f"avg_{k}": x for k, x in va.items()})
                avg_score = selection_score(va, recipe.epe_weight)
                v["avg_score"] = avg_score
                if avg_score > score:
                    score, weights, chosen = avg_score, average.state, "average"
            v["score"] = score
            history.append(v)
            if step <= recipe.binary_only_steps and recipe.continuous_samples > 0:
                pass  # phase 1: the continuous head is untrained, so no checkpoint competes yet
            elif not best or score > best["score"]:
                best = {"score": score, "step": step, **v, "stale": 0, "weights": chosen}
                stale = 0
                save_checkpoint(out / "best.pt", model, None, step, recipe, best, history, stages, weights=weights)
            else:
                stale += 1
                best["stale"] = stale
            save_checkpoint(last, model, opt, step, recipe, best, history, stages, average)
            (out / "history.json").write_text(json.dumps(history, indent=1) + "\n")
            bar.write(json.dumps({k: round(x, 4) if isinstance(x, float) else x for k, x in v.items()}))
            if recipe.patience and stale >= recipe.patience:
                bar.write(f"validation has not improved for {stale} checks; stopping at step {step}")
                break
        if recipe.max_hours and (time.time() - started) / 3600 > recipe.max_hours:
            bar.write(f"time limit of {recipe.max_hours} h reached at step {step}")
            save_checkpoint(last, model, opt, step, recipe, best, history, stages, average)
            break
    bar.close()
    return {"step": step, "best": best, "history": history, "stages": stages}
