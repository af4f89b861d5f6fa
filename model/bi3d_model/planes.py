"""Plane planning: which disparity planes a mode tests, snapped to what the network can test.

The Rust `bi3d-api` crate implements the same rules (its unit tests pin the same examples); the two must
agree exactly because end-to-end tests compare the server with this package's reference pipeline.

Rules (docs/DESIGN.md "Modes, exactly"):
- A plane the network can test is a multiple of the head's plane step (the feature stride, 3 px) in
  [0, max_disparity]. A requested disparity snaps to the nearest such plane (ties round up).
- quantized `levels=N`: N-1 planes at i * max_disparity / N, i = 1..N-1, snapped; the bins are
  [0, d_1], ..., [d_{N-1}, max_disparity].
- selective [A, B]: d_min = A snapped down, d_max = B snapped up, then d_max - d_min grown to the head's
  range multiple (RegNet3D needs multiples of 48 px), first upwards, then downwards, within [0, max].
"""

from __future__ import annotations

import math
from dataclasses import dataclass


class PlaneError(ValueError):
    pass


@dataclass(frozen=True)
class PlaneRules:
    plane_step: int
    max_disparity: int
    range_multiple: int

    @staticmethod
    def from_manifest(manifest: dict, head: str) -> "PlaneRules":
        h = manifest["heads"][head]
        return PlaneRules(int(h["plane_step"]), int(h["max_disparity"]), int(h.get("range_multiple", h["plane_step"])))

    def snap(self, disparity: float) -> int:
        if not math.isfinite(disparity):
            raise PlaneError(f"disparity must be a finite number, got {disparity}")
        if disparity < 0 or disparity > self.max_disparity:
            raise PlaneError(f"disparity must be within [0, {self.max_disparity}] px, got {disparity:g}")
        k = math.floor(disparity / self.plane_step + 0.5)
        return min(k * self.plane_step, self.max_disparity)

    @property
    def max_levels(self) -> int:
        """Distinct planes strictly inside (0, max_disparity), plus one."""
        return (self.max_disparity - 1) // self.plane_step + 1

    def uniform_levels(self, levels: int) -> list[int]:
        if levels < 2 or levels > self.max_levels:
            raise PlaneError(f"levels must be between 2 and {self.max_levels}, got {levels}")
        planes = [self.snap(i * self.max_disparity / levels) for i in range(1, levels)]
        return planes

    def explicit_planes(self, planes: list[float]) -> list[int]:
        if not planes:
            raise PlaneError("planes must list at least one disparity")
        if len(planes) > self.max_levels - 1:
            raise PlaneError(f"at most {self.max_levels - 1} planes, got {len(planes)}")
        for a, b in zip(planes, planes[1:]):
            if not b > a:
                raise PlaneError(f"planes must be strictly ascending, got {a:g} then {b:g}")
        snapped = [self.snap(p) for p in planes]
        for (a, sa), (b, sb) in zip(zip(planes, snapped), zip(planes[1:], snapped[1:])):
            if sa == sb:
                raise PlaneError(
                    f"planes {a:g} and {b:g} both snap to {sa} px; planes must be at least {self.plane_step} px apart"
                )
        return snapped

    def selective_range(self, lo: float, hi: float) -> tuple[int, int]:
        for v in (lo, hi):
            if not math.isfinite(v) or v < 0 or v > self.max_disparity:
                raise PlaneError(f"range bounds must be within [0, {self.max_disparity}] px, got {v:g}")
        if not lo < hi:
            raise PlaneError(f"min must be smaller than max, got min={lo:g} max={hi:g}")
        step = self.plane_step
        d_min = math.floor(lo / step) * step
        d_max = min(math.ceil(hi / step) * step, self.max_disparity)
        m = self.range_multiple
        span = max(d_max - d_min, m)
        span = math.ceil(span / m) * m
        if span > self.max_disparity:
            raise PlaneError(f"the range cannot be wider than [0, {self.max_disparity}] px")
        d_max = d_min + span
        if d_max > self.max_disparity:
            d_max = self.max_disparity
            d_min = d_max - span
        return d_min, d_max

    def range_planes(self, d_min: int, d_max: int) -> list[int]:
        return list(range(d_min, d_max + 1, self.plane_step))


def bin_edges(planes: list[int], max_disparity: int) -> list[float]:
    """[0, d_1, ..., d_N, max]: the N+1 quantization bins of a plane set."""
    return [0.0] + [float(p) for p in planes] + [float(max_disparity)]


def bin_midpoints(planes: list[int], max_disparity: int) -> list[float]:
    e = bin_edges(planes, max_disparity)
    return [(a + b) / 2 for a, b in zip(e, e[1:])]
