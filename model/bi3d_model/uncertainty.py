"""Each pixel's disparity uncertainty σ from its monotone plane-confidence curve (the server's
`depth::uncertainty`, float32 in the same order), the bounds a request sets on it, and the figures that
say whether σ is worth believing: calibration (share of pixels within kσ), sparsification (error of the
most certain pixels), AUSE and AURG (Poggi et al., CVPR 2020).

σ = scale · (d₁₆ − d₈₄) / 2, where d_q is where C(d) = P(disparity > d), made non-increasing over the
ascending planes, first falls below q (linear between planes; the curve runs from (0, 1) to (max, 0)
where the planes do not reach the ends). `scale` is the bundle's for the head that answered
(`uncertainty_scale`), fitted on generated scenes so that 68 % of the pixels are within 1σ.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np


def _crossing(x: np.ndarray, v: np.ndarray, q: float) -> np.ndarray:
    """x [M], v [M,P] non-increasing over M -> where each column first falls below q (float32)."""
    q32 = np.float32(q)
    below = v < q32
    any_below = below.any(axis=0)
    i = np.where(any_below, below.argmax(axis=0), len(x) - 1)
    i1 = np.maximum(i, 1)
    cols = np.arange(v.shape[1])
    a, b = v[i1 - 1, cols], v[i1, cols]
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (a - q32) / (a - b)
    out = (x[i1 - 1] + t * (x[i1] - x[i1 - 1])).astype(np.float32)
    out = np.where(i == 0, x[0], out)
    return np.where(any_below, out, x[-1]).astype(np.float32)


def sigma(conf: np.ndarray, planes: list[int], max_disparity: int, scale: float = 1.0) -> np.ndarray:
    """Monotone confidences [N,H,W] at ascending `planes` -> σ [H,W] float32, px."""
    n, h, w = conf.shape
    v = conf.reshape(n, -1).astype(np.float32)
    xs = [float(p) for p in planes]
    if planes[0] > 0:
        xs.insert(0, 0.0)
        v = np.concatenate([np.ones((1, v.shape[1]), np.float32), v])
    if planes[-1] < max_disparity:
        xs.append(float(max_disparity))
        v = np.concatenate([v, np.zeros((1, v.shape[1]), np.float32)])
    x = np.asarray(xs, np.float32)
    hi, lo = _crossing(x, v, 0.84), _crossing(x, v, 0.16)
    return (np.float32(scale) * ((lo - hi) * np.float32(0.5))).reshape(h, w).astype(np.float32)


def learned_sigma(logits: np.ndarray, planes: list[int], max_disparity: int, stride: int, crop, scale: float = 1.0) -> np.ndarray:
    """The learned head's σ: its logits [N,h,w] at feature resolution through the sigmoid, made monotone,
    each feature pixel's σ over the input pixels it covers (`crop`: `Prepared.crop` of the padded size)."""
    conf = (1.0 / (1.0 + np.exp(-logits.astype(np.float32)))).astype(np.float32)
    low = sigma(np.minimum.accumulate(conf, axis=0), planes, max_disparity, scale)
    full = np.repeat(np.repeat(low, stride, axis=0), stride, axis=1)
    return crop(full)


def sigma_metres(sig: np.ndarray, disparity: np.ndarray, focal_px: float, baseline_m: float, doffs: float = 0.0) -> np.ndarray:
    """σ_Z = σ_d · f·B / (d + doffs)², NaN where the depth is not finite."""
    d = disparity.astype(np.float32) + np.float32(doffs)
    fb = np.float32(focal_px * baseline_m)
    with np.errstate(divide="ignore", invalid="ignore"):
        out = sig * fb / (d * d)
    return np.where(np.isfinite(sig) & np.isfinite(disparity) & (d > 0), out, np.nan).astype(np.float32)


def apply_bound(kind: str, value: float, sig: np.ndarray, disparity: np.ndarray,
                calibration: tuple[float, float, float] | None = None) -> tuple[np.ndarray, float | None, float]:
    """A request's bound (`max_uncertainty_px`, `max_uncertainty_m` or `keep`) -> (pixels over it, the
    bound in px (None for metres), the share of the pixels with a disparity it kept); the caller makes
    the pixels over it invalid."""
    valid = np.isfinite(disparity) & np.isfinite(sig)
    if kind == "max_uncertainty_px":
        over, bound = sig > np.float32(value), float(value)
    elif kind == "max_uncertainty_m":
        m = sigma_metres(sig, disparity, *calibration)
        over, bound = ~(m <= np.float32(value)), None
    elif kind == "keep":
        s = np.sort(sig[valid])
        keep = min(int(math.floor(len(s) * value + 0.5)), len(s))
        b = s[keep - 1] if keep else -np.inf
        over, bound = sig > b, (float(b) if keep else None)
    else:
        raise ValueError(f"unknown bound {kind!r}")
    density = float((valid & ~over).sum() / valid.sum()) if valid.any() else 1.0
    return over, bound, density


# -- whether σ is worth believing ---------------------------------------------------------------------

def figures(err: np.ndarray, sig: np.ndarray, gt: np.ndarray) -> dict[str, Any]:
    """Over pixels with a disparity and ground truth (flattened, matching): calibration (share within
    kσ, k = 1, 2, 3), sparsification (EPE and D1 of the most certain 50/75/90 %), AUSE and AURG of the
    EPE sparsification curve (area between it and the oracle's, and between random removal and it)."""
    ok = np.isfinite(err) & np.isfinite(sig)
    err, sig, gt = err[ok].astype(np.float64), sig[ok].astype(np.float64), gt[ok].astype(np.float64)
    if not len(err):
        return {}
    bad = (err > 3) & (err > 0.05 * gt)
    by_sig, by_err = np.argsort(sig, kind="stable"), np.argsort(err, kind="stable")
    out: dict[str, Any] = {"coverage": {str(k): float((err <= k * sig).mean()) for k in (1, 2, 3)}}
    out["density"] = {}
    for f in (0.5, 0.75, 0.9, 1.0):
        keep = by_sig[: max(1, int(len(err) * f))]
        out["density"][str(f)] = {"epe": float(err[keep].mean()), "d1": float(bad[keep].mean() * 100)}
    fr = np.linspace(0.0, 0.99, 100)
    n = len(err)
    # mean error of the pixels kept as the most uncertain are removed, by σ and by the true error
    c_sig = np.cumsum(err[by_sig]) / np.arange(1, n + 1)
    c_orc = np.cumsum(err[by_err]) / np.arange(1, n + 1)
    keep_n = np.maximum(1, ((1 - fr) * n).astype(int)) - 1
    curve, oracle = c_sig[keep_n], c_orc[keep_n]
    out["ause"] = float(np.trapezoid(curve - oracle, fr))
    out["aurg"] = float(np.trapezoid(err.mean() - curve, fr))
    return out


def fit_scale(err: np.ndarray, sig: np.ndarray, coverage: float = 0.6827) -> float:
    """The scale that puts `coverage` of the pixels within 1σ (σ at scale 1)."""
    ok = np.isfinite(err) & np.isfinite(sig) & (sig > 0)
    return float(np.quantile(err[ok] / sig[ok], coverage))
