"""Reference pipeline over a bundle, on ONNX Runtime: the same graphs the server runs, for all four modes.

Used by the tests (the server must match it within 1e-3), by evaluation and by `infer`. Mode definitions
follow docs/DESIGN.md exactly:
- binary: C_d = P(disparity > d); mask = C_d >= 0.5.
- quantized (planes d_1 < ... < d_N): S_i = C_{d_i}, made non-increasing (running minimum from d_1;
  cdf="paper" skips that); prepend ones (d = 0), append zeros (d = max); F = 1 - S; bin probabilities
  F_{i+1} - F_i; label = argmax; disparity = bin midpoint.
- selective [d_min, d_max]: continuous disparity in range (the area under the plane-confidence curve made
  monotone, as quantized); pixels whose curve never crosses 0.5 are labelled closer (C >= 0.5
  throughout) or farther (C < 0.5 throughout) and get no disparity (NaN). cdf="paper": the raw curve
  and DispRefine (the head's paper graph).
- full: selective over [0, max_disparity]; every pixel gets a disparity.
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import onnxruntime as ort
from PIL import Image

from .manifest import read_manifest
from .aggregate import SgmParams, sgm
from .uncertainty import apply_bound, learned_sigma, sigma
from .planes import PlaneRules, bin_midpoints
from .upscale import UpscaleRule, box_down, choose_factor, upsample

LABEL_FARTHER = 0
LABEL_IN_RANGE = 1
LABEL_CLOSER = 2


def load_image(path: str | os.PathLike) -> np.ndarray:
    """Any PNG/JPEG (8/16-bit, gray/RGB/RGBA) -> float32 RGB [H,W,3] in [0,1]."""
    img = Image.open(path)
    arr = np.asarray(img)
    if arr.dtype == np.uint16 or img.mode.startswith("I;16") or img.mode == "I":
        a = arr.astype(np.float32) / 65535.0
    elif arr.dtype == np.uint8:
        a = arr.astype(np.float32) / 255.0
    elif arr.dtype == bool:
        a = arr.astype(np.float32)
    else:
        raise ValueError(f"{path}: unsupported pixel type {arr.dtype} ({img.mode})")
    if a.ndim == 2:
        a = np.repeat(a[:, :, None], 3, axis=2)
    elif a.shape[2] == 2:  # gray + alpha
        a = np.repeat(a[:, :, :1], 3, axis=2)
    elif a.shape[2] == 4:
        a = a[:, :, :3]
    return np.ascontiguousarray(a)


@dataclass
class Prepared:
    left: np.ndarray  # [1,3,Hp,Wp] normalised and padded
    right: np.ndarray
    height: int
    width: int
    pad_top: int
    pad_left: int
    # the left view at the input's size, [H,W,3] in [0, 1] (the aggregated head's colour edges; for a
    # pair prepared upsampled, the view before upsampling)
    source: np.ndarray | None = None

    def crop(self, a: np.ndarray) -> np.ndarray:
        return a[..., self.pad_top : self.pad_top + self.height, self.pad_left : self.pad_left + self.width]


@dataclass
class Result:
    mode: str
    planes: list[int]
    disparity: np.ndarray | None = None  # [H,W] float32
    confidence: np.ndarray | None = None  # binary: [H,W]; quantized: [N,H,W]
    labels: np.ndarray | None = None  # quantized: level index; selective: 0 farther, 1 in range, 2 closer
    timings_ms: dict[str, float] = field(default_factory=dict)
    upscale: int = 1  # binary, quantized: the factor the pair ran at
    uncertainty: np.ndarray | None = None  # quantized, selective, full: σ [H,W] px (NaN: no disparity)


class Bundle:
    def __init__(self, bundle_dir: str | os.PathLike, threads: int | None = None, precision: str = "f32") -> None:
        """`precision="int8"`: the trunks run the bundle's int8 graphs (`precisions.int8.graphs`)."""
        self.dir = Path(bundle_dir)
        self.manifest: dict[str, Any] = read_manifest(self.dir)
        if precision != "f32":
            swap = self.manifest.get("precisions", {}).get(precision, {}).get("graphs")
            if not swap:
                raise ValueError(f"{bundle_dir}: the bundle has no {precision} graphs")
            for t in self.manifest["trunks"].values():
                for k in ("featnet", "segnet"):
                    t[k] = swap.get(t[k], t[k])
        opts = ort.SessionOptions()
        if threads:
            opts.intra_op_num_threads = threads
            opts.inter_op_num_threads = 1
        # Sessions run back to back; spinning threads of one would steal the cores of the next.
        opts.add_session_config_entry("session.intra_op.allow_spinning", "0")
        opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        self.sessions: dict[str, ort.InferenceSession] = {}
        for name, g in self.manifest["graphs"].items():
            self.sessions[name] = ort.InferenceSession(str(self.dir / g["file"]), opts, providers=["CPUExecutionProvider"])
        self.max_disparity = int(self.manifest["max_disparity"])
        self.stride = int(self.manifest["feature_stride"])
        inp = self.manifest["input"]
        self.mean = np.asarray(inp["mean"], np.float32).reshape(1, 3, 1, 1)
        self.std = np.asarray(inp["std"], np.float32).reshape(1, 3, 1, 1)
        self.pad = inp["pad"]

    @property
    def modes(self) -> list[str]:
        return list(self.manifest["modes"])

    def rules(self, head: str) -> PlaneRules:
        return PlaneRules.from_manifest(self.manifest, head)

    def _run(self, graph: str, feeds: dict[str, np.ndarray]) -> list[np.ndarray]:
        sess = self.sessions[graph]
        wanted = {i.name for i in sess.get_inputs()}
        return sess.run(None, {k: v for k, v in feeds.items() if k in wanted})

    # -- preprocessing ---------------------------------------------------------------------------------
    def padded_size(self, height: int, width: int) -> tuple[int, int]:
        m = int(self.pad["multiple"])
        hp = max(-(-height // m) * m, int(self.pad["min_height"]))
        wp = max(-(-width // m) * m, int(self.pad["min_width"]))
        return hp, wp

    def prepare(self, left: np.ndarray, right: np.ndarray) -> Prepared:
        if left.shape != right.shape:
            raise ValueError(f"left {left.shape[:2]} and right {right.shape[:2]} differ in size")
        h, w = left.shape[:2]
        hp, wp = self.padded_size(h, w)
        top, lft = hp - h, wp - w

        def norm(a: np.ndarray) -> np.ndarray:
            x = (a.transpose(2, 0, 1)[None].astype(np.float32) - self.mean) / self.std
            out = np.full((1, 3, hp, wp), float(self.pad["value"]), np.float32)
            out[:, :, top:, lft:] = x
            return out

        return Prepared(norm(left), norm(right), h, w, top, lft, source=left)

    # -- stages -------------------------------------------------------------------------------------------
    def features(self, trunk: str, p: Prepared) -> dict[str, np.ndarray]:
        t = self.manifest["trunks"][trunk]
        g = t["featnet"]
        outs = self._run(g, {"left": p.left, "right": p.right})
        names = [o["name"] for o in self.manifest["graphs"][g]["outputs"]]
        feats = dict(zip(names, outs))
        if "pair_graph" in t:  # the per-pair matching cost, once per pair (bundle format 2)
            pg = t["pair_graph"]
            outs = self._run(pg, feats)
            feats.update(zip([o["name"] for o in self.manifest["graphs"][pg]["outputs"]], outs))
        return feats

    def plane_logits(self, trunk: str, feats: dict[str, np.ndarray], shifts: list[int], pad_left: int = 0) -> np.ndarray:
        """SegNet's logits of one pair's planes; `pad_left`: the padding columns left of the image
        (`Prepared.pad_left`), which a SegNet with a left border takes as `plane_pad_left`."""
        g = self.manifest["trunks"][trunk]["segnet"]
        feeds = {
            "left_features": feats["left_features"],
            "right_features": feats["right_features"],
            "plane_request": np.zeros(len(shifts), np.int64),
            "plane_shift": np.asarray(shifts, np.int64),
            "plane_pad_left": np.full(len(shifts), pad_left, np.int64),
        }
        for name in self.manifest["trunks"][trunk].get("pair_inputs", []):
            feeds[name] = feats[name]
        return self._run(g, feeds)[0]

    def binary_confidence(
        self, p: Prepared, planes: list[int], timings: dict[str, float] | None = None, scale: int = 1
    ) -> np.ndarray:
        """Refined confidence of "closer" for each plane (already snapped), cropped: [N,H,W]. `scale`: `p`
        holds the pair upsampled that many times (`upscale.upsample`); the planes are tested at `scale`
        times their disparity and the confidences averaged back over scale x scale blocks."""
        t = timings if timings is not None else {}
        head = self.manifest["heads"]["binary"]
        t0 = time.perf_counter()
        feats = self.features(head["trunk"], p)
        t1 = time.perf_counter()
        logits = self.plane_logits(head["trunk"], feats, [d * scale // self.stride for d in planes], p.pad_left)
        conf = self._run(
            head["graph"],
            {"logits": logits, "left_guide": feats["left_guide"], "plane_request": np.zeros(len(planes), np.int64)},
        )[0]
        t2 = time.perf_counter()
        t["featnet"] = (t1 - t0) * 1e3
        t["planes"] = (t2 - t1) * 1e3
        return box_down(p.crop(conf[:, 0]), scale)

    def continuous(
        self,
        p: Prepared,
        d_min: int,
        d_max: int,
        timings: dict[str, float] | None = None,
        step: int | None = None,
        cdf: str = "monotone",
        logits_out: list | None = None,
    ):
        """-> (disparity [H,W], confidence_min [H,W], confidence_max [H,W]); planes every `step` px
        (default: the head's plane step). cdf="paper" runs the head's paper graph (raw confidences,
        DispRefine) where the bundle has one. `logits_out` receives SegNet's logits [N,h,w]."""
        t = timings if timings is not None else {}
        head = self.manifest["heads"]["continuous"]
        t0 = time.perf_counter()
        feats = self.features(head["trunk"], p)
        t1 = time.perf_counter()
        step = step or int(head["plane_step"])
        shifts = [d // self.stride for d in range(d_min, d_max + 1, step)]
        logits = self.plane_logits(head["trunk"], feats, shifts, p.pad_left)  # [N,1,h,w]
        t2 = time.perf_counter()
        if cdf not in CDF_MODES:
            raise ValueError(f"cdf must be one of {CDF_MODES}, got {cdf!r}")
        graph = head.get("paper_graph", head["graph"]) if cdf == "paper" else head["graph"]
        disp, cmin, cmax = self._run(
            graph,
            {
                "logits": logits[:, 0][None],
                "left_image": p.left,
                "d_min": np.asarray([d_min], np.float32),
                "d_step": np.asarray([step], np.float32),
                "left_features": feats["left_features"],
            },
        )
        t3 = time.perf_counter()
        t["featnet"] = (t1 - t0) * 1e3
        t["planes"] = (t2 - t1) * 1e3
        t["head"] = (t3 - t2) * 1e3
        if logits_out is not None:
            logits_out.append(logits[:, 0])
        return p.crop(disp[0, 0]), p.crop(cmin[0, 0]), p.crop(cmax[0, 0])

    # -- modes --------------------------------------------------------------------------------------------
    def binary(self, p: Prepared, disparity: float, scale: int = 1) -> Result:
        plane = self.rules("binary").snap(disparity)
        t: dict[str, float] = {}
        conf = self.binary_confidence(p, [plane], t, scale)[0]
        return Result("binary", [plane], confidence=conf, labels=(conf >= 0.5).astype(np.uint8), timings_ms=t, upscale=scale)

    def quantized_planes(self, levels: int | None = None, planes: list[float] | None = None) -> list[int]:
        rules = self.rules("binary")
        if planes is not None:
            return rules.explicit_planes(list(planes))
        if levels is not None:
            return rules.uniform_levels(levels)
        raise ValueError("quantized needs levels or planes")

    @property
    def aggregation(self) -> SgmParams | None:
        """The aggregated head's parameters (`heads.aggregated`), where the bundle has one."""
        spec = self.manifest["heads"].get("aggregated")
        return SgmParams.from_manifest(spec) if spec else None

    def uncertainty_scale(self, head: str) -> float:
        """σ's scale for answers of `head` ("binary", "continuous", "aggregated"; 1 where the bundle has none)."""
        return float(self.manifest["heads"].get(head, {}).get("uncertainty_scale", 1.0))

    def default_head(self, mode: str) -> str:
        """The head a mode reads its confidences with unless asked (the server's rule)."""
        spec = self.manifest["heads"].get("aggregated") or {}
        if mode == "quantized":
            return "sgm" if "quantized" in spec.get("default_modes", []) else "argmax"
        return "sgm" if mode in spec.get("default_modes", []) else "regnet"

    def _aggregated(self, p: Prepared, conf: np.ndarray, planes: list[int]):
        """The aggregated head over confidences [N,H,W] at the input's size (made monotone here)."""
        params = self.aggregation
        if params is None:
            raise ValueError(f"bundle {self.manifest['name']!r} has no aggregated head (head=sgm)")
        if p.source is None:
            raise ValueError("the aggregated head needs the left view: prepare the pair with Bundle.prepare")
        return sgm(np.minimum.accumulate(conf.astype(np.float32), axis=0), planes, self.max_disparity, p.source, params)

    def quantized(
        self,
        p: Prepared,
        levels: int | None = None,
        planes: list[float] | None = None,
        cdf: str = "monotone",
        scale: int = 1,
        head: str = "argmax",
    ) -> Result:
        rules = self.rules("binary")
        used = self.quantized_planes(levels, planes)
        t: dict[str, float] = {}
        conf = self.binary_confidence(p, used, t, scale)
        if head == "sgm":
            t0 = time.perf_counter()
            labels = self._aggregated(p, conf, used).bins.astype(np.uint8)
            t["head"] = (time.perf_counter() - t0) * 1e3
            disp = np.asarray(bin_midpoints(used, rules.max_disparity), np.float32)[labels]
        else:
            labels, disp = quantize(conf, used, rules.max_disparity, cdf)
        mono = np.minimum.accumulate(conf.astype(np.float32), axis=0)
        sig = sigma(mono, used, rules.max_disparity, self.uncertainty_scale("aggregated" if head == "sgm" else "binary"))
        return Result("quantized", used, disparity=disp, confidence=conf, labels=labels, timings_ms=t, upscale=scale,
                      uncertainty=sig)

    def selective(self, p: Prepared, lo: float, hi: float, cdf: str = "monotone", head: str = "regnet") -> Result:
        d_min, d_max = self.rules("continuous").selective_range(lo, hi)
        return self._continuous_result("selective", p, d_min, d_max, cdf, head)

    def full(self, p: Prepared, cdf: str = "monotone", head: str = "regnet") -> Result:
        return self._continuous_result("full", p, 0, self.max_disparity, cdf, head)

    def _continuous_result(
        self, mode: str, p: Prepared, d_min: int, d_max: int, cdf: str = "monotone", head: str = "regnet"
    ) -> Result:
        if head == "sgm":
            return self._aggregated_result(mode, p, d_min, d_max)
        t: dict[str, float] = {}
        logits: list = []
        disp, cmin, cmax = self.continuous(p, d_min, d_max, t, cdf=cdf, logits_out=logits)
        labels = range_labels(cmin, cmax)
        out = disp.astype(np.float32).copy()
        if mode == "selective":
            out[labels != LABEL_IN_RANGE] = np.nan
        else:
            labels = np.full_like(labels, LABEL_IN_RANGE)
        planes = self.rules("continuous").range_planes(d_min, d_max)
        sig = learned_sigma(logits[0], planes, self.max_disparity, self.stride, p.crop,
                            self.uncertainty_scale("continuous"))
        sig = np.where(np.isfinite(out), sig, np.nan).astype(np.float32)
        return Result(mode, planes, disparity=out, labels=labels, timings_ms=t, uncertainty=sig)

    def _aggregated_result(self, mode: str, p: Prepared, d_min: int, d_max: int) -> Result:
        """Selective or full from the aggregated head: the binary head at every plane of the range, made
        monotone; selective labels from where that curve crosses 0.5, in-range disparity clamped to it."""
        planes = self.rules("continuous").range_planes(d_min, d_max)
        t: dict[str, float] = {}
        conf = self.binary_confidence(p, planes, t)
        t0 = time.perf_counter()
        mono = np.minimum.accumulate(conf.astype(np.float32), axis=0)
        agg = self._aggregated(p, mono, planes)
        t["head"] = (time.perf_counter() - t0) * 1e3
        out = agg.disparity.astype(np.float32).copy()
        if mode == "selective":
            labels = range_labels(mono[-1], mono[0])
            out = np.clip(out, np.float32(d_min), np.float32(d_max)).astype(np.float32)
            out[labels != LABEL_IN_RANGE] = np.nan
        else:
            labels = np.full(out.shape, LABEL_IN_RANGE, np.uint8)
        sig = sigma(mono, planes, self.max_disparity, self.uncertainty_scale("aggregated"))
        sig = np.where(np.isfinite(out), sig, np.nan).astype(np.float32)
        return Result(mode, planes, disparity=out, labels=labels, timings_ms=t, uncertainty=sig)

    @property
    def upscale_rule(self) -> UpscaleRule | None:
        spec = self.manifest["heads"].get("binary", {}).get("upscale")
        return UpscaleRule.from_spec(spec) if spec else None

    def upscale_factor(self, height: int, width: int, planes: list[int], requested: str | int = 1) -> int:
        """The factor binary and quantized requests run at (`upscale.choose_factor`, the server's rule)."""
        return choose_factor(self.upscale_rule, requested, height, width, max(planes), self.rules("binary").max_disparity)

    def prepare_scaled(self, left: np.ndarray, right: np.ndarray, planes: list[int], requested: str | int) -> tuple[Prepared, int]:
        """The pair prepared at the factor `requested` resolves to, and that factor."""
        if left.shape != right.shape:
            raise ValueError(f"left {left.shape[:2]} and right {right.shape[:2]} differ in size")
        s = self.upscale_factor(left.shape[0], left.shape[1], planes, requested)
        p = self.prepare(upsample(left, s), upsample(right, s))
        p.source = left
        return p, s

    def infer(self, mode: str, left: np.ndarray, right: np.ndarray, **kw: Any) -> Result:
        """As `_infer`, then the request's uncertainty bound (`max_uncertainty_px`, `max_uncertainty_m`
        with `calibration` (f, B, doffs), or `keep`): pixels over it lose their disparity (NaN) and, in
        quantized mode, their level (255)."""
        r = self._infer(mode, left, right, **kw)
        bounds = [k for k in ("max_uncertainty_px", "max_uncertainty_m", "keep") if kw.get(k) is not None]
        if bounds and r.uncertainty is not None:
            over, _, _ = apply_bound(bounds[0], float(kw[bounds[0]]), r.uncertainty, r.disparity, kw.get("calibration"))
            r.disparity = np.where(over, np.nan, r.disparity).astype(np.float32)
            if mode == "quantized":
                r.labels = np.where(over, 255, r.labels).astype(np.uint8)
        return r

    def _infer(self, mode: str, left: np.ndarray, right: np.ndarray, **kw: Any) -> Result:
        """`upscale` (binary, quantized): "auto", or a whole factor (default 1: the input's size). `head`
        (quantized: argmax or sgm; selective, full: sgm or regnet): default the bundle's."""
        if mode not in self.modes:
            raise ValueError(f"bundle {self.manifest['name']!r} does not support mode {mode!r} ({self.modes})")
        upscale = kw.get("upscale", 1)
        if mode == "binary":
            plane = self.rules("binary").snap(float(kw["disparity"]))
            p, s = self.prepare_scaled(left, right, [plane], upscale)
            return self.binary(p, plane, s)
        head = kw.get("head") or self.default_head(mode)
        if mode == "quantized":
            used = self.quantized_planes(kw.get("levels"), kw.get("planes"))
            p, s = self.prepare_scaled(left, right, used, upscale)
            return self.quantized(p, planes=used, cdf=kw.get("cdf") or "monotone", scale=s, head=head)
        if upscale not in (1, "1"):
            raise ValueError(f"upscale applies to binary and quantized; {mode} runs at the input's size")
        p = self.prepare(left, right)
        cdf = kw.get("cdf") or "monotone"
        if cdf == "paper" and not kw.get("head"):
            head = "regnet"  # the paper's reading is the learned head's (the server's rule)
        if mode == "selective":
            return self.selective(p, float(kw["min"]), float(kw["max"]), cdf, head)
        if mode == "full":
            return self.full(p, cdf, head)
        raise ValueError(f"unknown mode {mode!r}")


CDF_MODES = ("monotone", "paper")


def quantize(conf: np.ndarray, planes: list[int], max_disparity: int, cdf: str = "monotone") -> tuple[np.ndarray, np.ndarray]:
    """CDF bins (paper eq. 5-6): conf [N,H,W] of "closer than d_i" -> (level index [H,W], bin-midpoint disparity).

    cdf="monotone" (the default, as the server's) first makes the confidences non-increasing over the
    ascending planes with a running minimum from the nearest plane; cdf="paper" uses them raw."""
    if cdf not in CDF_MODES:
        raise ValueError(f"cdf must be one of {CDF_MODES}, got {cdf!r}")
    n, h, w = conf.shape
    conf = conf.astype(np.float32)
    if cdf == "monotone":
        conf = np.minimum.accumulate(conf, axis=0)
    s = np.concatenate([np.ones((1, h, w), np.float32), conf, np.zeros((1, h, w), np.float32)])
    cdf = 1.0 - s
    pdf = cdf[1:] - cdf[:-1]
    labels = np.argmax(pdf, axis=0).astype(np.uint8)
    mids = np.asarray(bin_midpoints(planes, max_disparity), np.float32)
    return labels, mids[labels]


def range_labels(cmin: np.ndarray, cmax: np.ndarray) -> np.ndarray:
    """Selective labels: closer if the confidence stays >= 0.5 over the whole range, farther if it stays < 0.5."""
    labels = np.full(cmin.shape, LABEL_IN_RANGE, np.uint8)
    labels[cmin >= 0.5] = LABEL_CLOSER
    labels[cmax < 0.5] = LABEL_FARTHER
    return labels
