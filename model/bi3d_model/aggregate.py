"""Semi-global aggregation over the plane confidences: the aggregated head (`head=sgm`).

Bi3D's binary head gives, at every plane d_i, C_i(x) = P(disparity(x) > d_i). Made monotone over the
ascending planes it is a survival function, so the mass of the bin between two planes is a probability
and its negative log a matching cost. Semi-global matching (Hirschmüller, PAMI 2008) aggregates such
costs along scanlines with a small penalty for a one-bin change and a larger one for a jump, which gives
a textureless wall the smoothness its neighbours have while a textured edge keeps the network's decision.

The arithmetic is integer wherever it can be, so the server (`server/src/depth/aggregate.rs`) gives the
same answer bit for bit on the same confidences:

- bins: the plane set's quantization bins [0, d_1], [d_1, d_2], ..., [d_N, max] (as quantized depth's);
  mass p_k = s_k - s_{k+1} with s = [1, C_1, ..., C_N, 0] in float32;
- cost_k = min(floor(-ln(p_k) * scale + 0.5), max_cost) in integer units (`scale` per nat), ln p_k from
  its float32 exponent and a polynomial of its mantissa (LOG2_POLY), the largest cost for a mass of 0;
- P1 and P2 in the same units; P2 on a step between two pixels whose colours differ by g (the largest
  channel difference, 0..255) is max(P1, floor(P2 / (1 + g / tau) + 0.5)) (tau 0: P2 throughout);
- along each path r: L_r(x, k) = cost(x, k) + min(L_r(x-r, k), L_r(x-r, k±1) + P1, min L_r(x-r) + P2(x))
  - min L_r(x-r); the first pixel of a path takes its cost;
- S = the sum over the paths; the winner is the first bin of least S;
- the sub-bin offset is a parabola through S at the winner and its two neighbours (float32), scaled by
  half the distance between the neighbours' midpoints; the winner's midpoint plus that is the disparity.
- a uniqueness check (optional) marks a pixel invalid when a bin two or more away from the winner comes
  within `uniqueness` percent of its S; a left-right check (optional) marks it invalid when the right
  view's winner (read from the same S along the disparity) disagrees by more than `lr_max_diff` px.
  Invalid pixels take the area-under-the-curve disparity of the same confidences (`fill="auc"`) or the
  smaller of their nearest valid neighbours on the row (`fill="background"`, the KITTI devkit's rule).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, replace
from typing import Any

import numpy as np

from .planes import bin_midpoints

PATHS_4 = ((1, 0), (-1, 0), (0, 1), (0, -1))
PATHS_8 = PATHS_4 + ((1, 1), (-1, 1), (1, -1), (-1, -1))


@dataclass(frozen=True)
class SgmParams:
    """The aggregated head's parameters (the bundle's `heads.aggregated`); penalties in nats."""

    p1: float = 0.5
    p2: float = 4.0
    paths: int = 8
    tau: float = 0.0  # the gradient rule's colour scale (0: P2 everywhere)
    scale: int = 32  # cost units per nat
    max_cost: float = 9.0  # nats: a bin of (nearly) no mass costs this much
    uniqueness: int = 0  # percent (0: no check)
    lr_max_diff: float = 0.0  # px (0: no check)
    fill: str = "auc"  # auc | background

    @staticmethod
    def from_manifest(spec: dict[str, Any]) -> "SgmParams":
        known = set(SgmParams.__dataclass_fields__)
        return SgmParams(**{k: v for k, v in spec.items() if k in known})

    def spec(self) -> dict[str, Any]:
        return asdict(self)

    def units(self, nats: float) -> int:
        return max(int(math.floor(nats * self.scale + 0.5)), 0)

    def check(self) -> None:
        """The integer arithmetic must fit 16 bits: S <= paths * (max_cost + P2)."""
        if self.paths not in (4, 8):
            raise ValueError(f"paths must be 4 or 8, got {self.paths}")
        if not 0 <= self.p1 <= self.p2:
            raise ValueError(f"need 0 <= p1 <= p2, got {self.p1}, {self.p2}")
        if self.paths * (self.units(self.max_cost) + self.units(self.p2) + self.units(self.p1)) > 32767:
            raise ValueError("paths * (max_cost + p1 + p2) must fit 16 signed bits: lower the scale")
        if self.fill not in ("auc", "background"):
            raise ValueError(f"fill must be auc or background, got {self.fill!r}")

    def with_(self, **kw: Any) -> "SgmParams":
        return replace(self, **kw)


# log2(1 + f) on [0, 1) as f·(A1 + f·(A2 + f·(A3 + f·A4))): a least-squares fit within 2e-4 (0.004 cost
# units at 32 a nat); the server evaluates the same polynomial in the same float32 order.
LOG2_POLY = (1.4385482, -0.6780912, 0.3236499, -0.08429681)


def bin_costs(conf: np.ndarray, params: SgmParams) -> np.ndarray:
    """Monotone confidences [N,H,W] -> integer costs [H,W,N+1] of the N+1 bins: min(floor(−ln m · scale
    + 0.5), max cost) with ln m from the mass's exponent and LOG2_POLY of its mantissa, in float32;
    zero and negative masses cost the most."""
    n, h, w = conf.shape
    s = np.concatenate([np.ones((1, h, w), np.float32), conf.astype(np.float32), np.zeros((1, h, w), np.float32)])
    mass = np.ascontiguousarray(s[:-1] - s[1:])  # float32, as the server takes them
    cmax = params.units(params.max_cost)
    bits = mass.view(np.uint32)
    e = ((bits >> np.uint32(23)) & np.uint32(0xFF)).astype(np.int32) - 127
    f = ((bits & np.uint32(0x7FFFFF)) | np.uint32(0x3F800000)).view(np.float32) - np.float32(1.0)
    a1, a2, a3, a4 = (np.float32(a) for a in LOG2_POLY)
    log2 = e.astype(np.float32) + f * (a1 + f * (a2 + f * (a3 + f * a4)))
    units = np.float32(-math.log(2.0) * params.scale)
    c = np.floor(log2 * units + np.float32(0.5))
    c = np.clip(c, np.float32(0.0), np.float32(cmax)).astype(np.int32)
    cost = np.where(bits.view(np.int32) > 0, c, cmax)
    return cost.astype(np.int32).transpose(1, 2, 0).copy()


def p2_table(params: SgmParams) -> np.ndarray:
    """P2 in units for each colour difference 0..255."""
    p1, p2 = params.units(params.p1), params.units(params.p2)
    if params.tau <= 0:
        return np.full(256, p2, np.int32)
    g = np.arange(256, dtype=np.float64)
    return np.maximum(p1, np.floor(p2 / (1.0 + g / params.tau) + 0.5)).astype(np.int32)


def colour_steps(image: np.ndarray, dx: int, dy: int) -> np.ndarray:
    """g(x) = round(255 * max_c |I_c(x) - I_c(x - r)|) (float32 arithmetic), 0 where x - r is outside."""
    img = image.astype(np.float32)
    h, w = img.shape[:2]
    prev = np.zeros_like(img)
    ys = slice(max(dy, 0), h + min(dy, 0))
    xs = slice(max(dx, 0), w + min(dx, 0))
    ps = slice(max(-dy, 0), h + min(-dy, 0))
    px = slice(max(-dx, 0), w + min(-dx, 0))
    prev[ys, xs] = img[ps, px]
    d = np.abs(img - prev).max(axis=2)
    g = np.floor(d * np.float32(255.0) + np.float32(0.5)).astype(np.int32)
    out = np.zeros((h, w), np.int32)
    out[ys, xs] = np.minimum(g[ys, xs], 255)
    return out


def _step(cost: np.ndarray, prev: np.ndarray, p1: int, p2: np.ndarray) -> np.ndarray:
    """One scanline step for a set of pixels: cost, prev [M,K] and p2 [M] -> L [M,K]."""
    big = np.iinfo(np.int32).max // 4
    m = prev.min(axis=1, keepdims=True)
    lo = np.concatenate([np.full((prev.shape[0], 1), big, np.int32), prev[:, :-1]], axis=1)
    hi = np.concatenate([prev[:, 1:], np.full((prev.shape[0], 1), big, np.int32)], axis=1)
    best = np.minimum(np.minimum(prev, np.minimum(lo, hi) + p1), m + p2[:, None])
    return cost + best - m


def _path(cost: np.ndarray, steps: np.ndarray, dx: int, dy: int, p1: int, table: np.ndarray) -> np.ndarray:
    """L_r over the whole image for one direction (dx, dy)."""
    h, w, k = cost.shape
    out = np.empty_like(cost)
    p2 = table[steps]
    if dy == 0:
        xs = range(w) if dx > 0 else range(w - 1, -1, -1)
        prev = None
        for x in xs:
            prev = cost[:, x] if prev is None else _step(cost[:, x], prev, p1, p2[:, x])
            out[:, x] = prev
        return out
    ys = range(h) if dy > 0 else range(h - 1, -1, -1)
    prev = None
    for y in ys:
        if prev is None:
            row = cost[y].copy()
        elif dx == 0:
            row = _step(cost[y], prev, p1, p2[y])
        else:
            # predecessor (x - dx, y - dy): the previous row shifted; pixels without one start afresh
            row = cost[y].copy()
            if dx > 0:
                row[1:] = _step(cost[y, 1:], prev[:-1], p1, p2[y, 1:])
            else:
                row[:-1] = _step(cost[y, :-1], prev[1:], p1, p2[y, :-1])
        out[y] = row
        prev = row
    return out


def aggregate(cost: np.ndarray, image: np.ndarray, params: SgmParams) -> np.ndarray:
    """S [H,W,K]: the path costs summed over the paths."""
    p1 = params.units(params.p1)
    table = p2_table(params)
    paths = PATHS_8 if params.paths == 8 else PATHS_4
    total = np.zeros_like(cost)
    for dx, dy in paths:
        total += _path(cost, colour_steps(image, dx, dy), dx, dy, p1, table)
    return total


def winner(total: np.ndarray, mids: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """-> (winner bin [H,W], disparity [H,W] float32 with the parabola's sub-bin offset)."""
    h, w, k = total.shape
    b = total.argmin(axis=2)
    inner = (b > 0) & (b < k - 1)
    bc = np.clip(b, 1, k - 2)
    take = lambda off: np.take_along_axis(total, (bc + off)[..., None], axis=2)[..., 0].astype(np.float32)
    sm, s0, sp = take(-1), take(0), take(1)
    den = sm - np.float32(2.0) * s0 + sp
    with np.errstate(divide="ignore", invalid="ignore"):
        delta = np.where(den > 0, (sm - sp) / (np.float32(2.0) * den), np.float32(0.0)).astype(np.float32)
    half = ((mids[np.minimum(bc + 1, k - 1)] - mids[np.maximum(bc - 1, 0)]) * np.float32(0.5)).astype(np.float32)
    d = mids[b].astype(np.float32) + np.where(inner, delta * half, np.float32(0.0)).astype(np.float32)
    return b, d.astype(np.float32)


def uniqueness_invalid(total: np.ndarray, b: np.ndarray, percent: int) -> np.ndarray:
    """A bin two or more away from the winner within `percent` % of the winner's S."""
    k = total.shape[2]
    idx = np.arange(k)[None, None, :]
    far = np.abs(idx - b[..., None]) > 1
    s1 = np.take_along_axis(total, b[..., None], axis=2)[..., 0].astype(np.int64)
    s2 = np.where(far, total, np.iinfo(np.int32).max).min(axis=2).astype(np.int64)
    return 100 * (s2 - s1) < percent * s1


def lr_invalid(total: np.ndarray, disparity: np.ndarray, mids: np.ndarray, max_diff: float) -> np.ndarray:
    """The right view's winner, read off the left S along each bin's midpoint shift, disagrees."""
    h, w, k = total.shape
    shift = np.floor(mids + 0.5).astype(np.int64)
    xr = np.arange(w)[:, None] + shift[None, :]  # [W,K]: left column of right pixel x at bin k
    ok = xr < w
    big = np.iinfo(np.int32).max
    right = np.full((h, w, k), big, np.int64)
    for kk in range(k):
        cols = xr[ok[:, kk], kk]
        right[:, ok[:, kk], kk] = total[:, cols, kk]
    br = right.argmin(axis=2)
    dr = mids[br].astype(np.float32)
    x_r = np.arange(w)[None, :] - np.floor(disparity + 0.5).astype(np.int64)
    inside = x_r >= 0
    dr_at = np.take_along_axis(dr, np.clip(x_r, 0, w - 1), axis=1)
    return inside & (np.abs(disparity - dr_at) > max_diff)


def auc(conf: np.ndarray, planes: list[int]) -> np.ndarray:
    """Area under the monotone curve over the planes (the continuous head's reading), float32."""
    step = np.float32(planes[1] - planes[0]) if len(planes) > 1 else np.float32(1.0)
    return (conf.astype(np.float32).sum(axis=0) * step + np.float32(planes[0]) - np.float32(0.5) * step).astype(np.float32)


def fill_background(disp: np.ndarray, invalid: np.ndarray) -> np.ndarray:
    """Each invalid pixel takes the smaller of its nearest valid neighbours on the row."""
    out = disp.copy()
    h, w = disp.shape
    idx = np.arange(w)
    for y in range(h):
        valid = ~invalid[y]
        if not valid.any():
            continue
        li = np.maximum.accumulate(np.where(valid, idx, -1))
        ri = np.minimum.accumulate(np.where(valid, idx, w)[::-1])[::-1]
        lv = np.where(li >= 0, disp[y, np.clip(li, 0, w - 1)], np.inf)
        rv = np.where(ri < w, disp[y, np.clip(ri, 0, w - 1)], np.inf)
        out[y] = np.where(valid, disp[y], np.minimum(lv, rv)).astype(np.float32)
    return out


@dataclass
class Aggregated:
    bins: np.ndarray  # [H,W] winner bin (quantized level)
    disparity: np.ndarray  # [H,W] float32, invalid pixels filled
    invalid: np.ndarray  # [H,W] bool: failed a check (before the fill)


def sgm(conf: np.ndarray, planes: list[int], max_disparity: int, image: np.ndarray, params: SgmParams) -> Aggregated:
    """The aggregated head on monotone confidences [N,H,W] at ascending `planes`; `image` [H,W,3] in [0,1]."""
    params.check()
    mids = np.asarray(bin_midpoints(planes, max_disparity), np.float32)
    cost = bin_costs(conf, params)
    total = aggregate(cost, image, params)
    b, d = winner(total, mids)
    invalid = np.zeros(d.shape, bool)
    if params.uniqueness > 0:
        invalid |= uniqueness_invalid(total, b, params.uniqueness)
    if params.lr_max_diff > 0:
        invalid |= lr_invalid(total, d, mids, params.lr_max_diff)
    if invalid.any():
        if params.fill == "auc" and len(planes) > 1:
            d = np.where(invalid, auc(conf, planes), d).astype(np.float32)
        else:
            d = fill_background(d, invalid)
    return Aggregated(b.astype(np.uint8) if b.max(initial=0) < 256 else b, d, invalid)
