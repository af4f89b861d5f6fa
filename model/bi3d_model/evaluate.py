"""Evaluation on folders of stereo pairs (`left.png`, `right.png`, `disp.npy` with NaN = no ground truth).

Metrics, per pair and averaged over pairs, on pixels with ground truth in [0, max_disparity]:
- EPE (mean |d - gt|), bad-1/2/3 (% with error > 1/2/3 px), KITTI D1 (% with error > 3 px and > 5 % of gt),
  all from full mode;
- binary accuracy at the planes nearest the 25th/50th/75th percentile of the pair's ground truth;
- quantized mIoU at 4/8/16 uniform levels over [0, max_disparity]: classes are the bins between the
  planes, a pixel's true class is the number of planes it is closer than (gt > d_i);
- runtime per mode.
The same table is computed for OpenCV StereoSGBM, the baseline a user would otherwise pick; its invalid
pixels are filled KITTI-devkit style (each hole takes the smaller of its nearest valid neighbours on the
row), and its density is reported.
"""

from __future__ import annotations

import json
import math
import time
from pathlib import Path
from typing import Any, Callable

import numpy as np

from .planes import PlaneRules
from .upscale import upsample


def disparity_metrics(pred: np.ndarray, gt: np.ndarray, max_disparity: float) -> dict[str, float]:
    valid = np.isfinite(gt) & (gt >= 0) & (gt <= max_disparity)
    if not valid.any():
        return {k: float("nan") for k in ("epe", "bad1", "bad2", "bad3", "d1")}
    p = pred[valid].astype(np.float64)
    g = gt[valid].astype(np.float64)
    bad_pred = ~np.isfinite(p)
    err = np.where(bad_pred, np.inf, np.abs(p - g))
    finite = np.where(np.isfinite(err), err, max_disparity)
    return {
        "epe": float(finite.mean()),
        "bad1": float((err > 1).mean() * 100),
        "bad2": float((err > 2).mean() * 100),
        "bad3": float((err > 3).mean() * 100),
        "d1": float(((err > 3) & (err > 0.05 * g)).mean() * 100),
    }


def binary_accuracy(closer: np.ndarray, gt: np.ndarray, plane: float) -> float:
    valid = np.isfinite(gt)
    return float(((closer[valid]) == (gt[valid] > plane)).mean())


def true_levels(gt: np.ndarray, planes: list[int]) -> np.ndarray:
    lv = np.zeros(gt.shape, np.int64)
    g = np.nan_to_num(gt, nan=-1.0)
    for d in planes:
        lv += g > d
    return lv


def miou(pred_levels: np.ndarray, gt: np.ndarray, planes: list[int]) -> float:
    valid = np.isfinite(gt)
    t = true_levels(gt, planes)[valid]
    p = pred_levels[valid].astype(np.int64)
    ious = []
    for c in range(len(planes) + 1):
        inter = np.sum((t == c) & (p == c))
        union = np.sum((t == c) | (p == c))
        if union:
            ious.append(inter / union)
    return float(np.mean(ious)) if ious else float("nan")


def percentile_planes(gt: np.ndarray, rules: PlaneRules) -> dict[str, int]:
    v = gt[np.isfinite(gt)]
    return {f"p{q}": rules.snap(float(np.clip(np.percentile(v, q), 0, rules.max_disparity))) for q in (25, 50, 75)}


def _timed(f: Callable[[], Any], repeat: int = 1) -> tuple[Any, float]:
    best = math.inf
    out = None
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = f()
        best = min(best, time.perf_counter() - t0)
    return out, best * 1e3


def evaluate_pair_bundle(
    bundle, left: np.ndarray, right: np.ndarray, gt: np.ndarray, cdf: str = "monotone", head: str = "regnet"
) -> dict[str, Any]:
    """The learned heads (`head`: selective and full's; quantized reads the CDF bins' argmax)."""
    rules = bundle.rules("binary")
    md = bundle.max_disparity
    p = bundle.prepare(left, right)
    res: dict[str, Any] = {"runtime_ms": {}}
    planes = percentile_planes(gt, rules)
    conf, _ = _timed(lambda: bundle.binary_confidence(p, sorted(set(planes.values()))))
    order = sorted(set(planes.values()))
    res["binary_planes"] = planes
    res["binary_acc"] = {k: binary_accuracy(conf[order.index(v)] >= 0.5, gt, v) for k, v in planes.items()}
    _, res["runtime_ms"]["binary"] = _timed(lambda: bundle.binary(p, planes["p50"]), 2)
    res["miou"] = {}
    for levels in (4, 8, 16):
        used = rules.uniform_levels(levels)
        r, ms = _timed(lambda: bundle.quantized(p, levels=levels, cdf=cdf))
        res["miou"][str(levels)] = miou(r.labels, gt, used)
        res["runtime_ms"][f"quantized{levels}"] = ms
    full, ms = _timed(lambda: bundle.full(p, cdf, head))
    res["runtime_ms"]["full"] = ms
    res.update(disparity_metrics(full.disparity, gt, md))
    if full.uncertainty is not None:
        res["uncertainty"] = uncertainty_figures(full, gt, md)
    v = gt[np.isfinite(gt)]
    lo, hi = float(np.percentile(v, 10)), float(np.percentile(v, 90))
    if hi > lo:
        sel, ms = _timed(lambda: bundle.selective(p, lo, max(hi, lo + 1), cdf, head))
        res["runtime_ms"]["selective"] = ms
        res["selective_range"] = [sel.planes[0], sel.planes[-1]]
    return res


def uncertainty_figures(result, gt: np.ndarray, max_disparity: float) -> dict[str, Any]:
    """Whether a full-mode answer's σ is worth believing (`uncertainty.figures`) on pixels with ground
    truth in [0, max]."""
    from .uncertainty import figures

    ok = np.isfinite(gt) & (gt >= 0) & (gt <= max_disparity)
    err = np.abs(result.disparity - gt)[ok]
    return figures(err, result.uncertainty[ok], gt[ok])


def evaluate_pair_aggregated(bundle, left: np.ndarray, right: np.ndarray, gt: np.ndarray, base: dict[str, Any]) -> dict[str, Any]:
    """The aggregated head (`head=sgm`) on the same pair: full-mode figures from semi-global aggregation
    over the binary head's confidences at every plane, quantized mIoU from the aggregated bins; binary
    accuracy is the binary head's (`base`'s, an `evaluate_pair_bundle` result)."""
    p = bundle.prepare(left, right)
    res: dict[str, Any] = {"runtime_ms": {}, "binary_acc": base["binary_acc"], "binary_planes": base["binary_planes"]}
    full, ms = _timed(lambda: bundle.full(p, head="sgm"))
    res["runtime_ms"]["full"] = ms
    res["head_ms"] = full.timings_ms.get("head", float("nan"))
    res.update(disparity_metrics(full.disparity, gt, bundle.max_disparity))
    res["uncertainty"] = uncertainty_figures(full, gt, bundle.max_disparity)
    rules = bundle.rules("binary")
    res["miou"] = {}
    for levels in (4, 8, 16):
        used = rules.uniform_levels(levels)
        r, ms = _timed(lambda: bundle.quantized(p, levels=levels, head="sgm"))
        res["miou"][str(levels)] = miou(r.labels, gt, used)
        res["runtime_ms"][f"quantized{levels}"] = ms
    return res


def evaluate_pair_upscaled(bundle, left: np.ndarray, right: np.ndarray, gt: np.ndarray, base: dict[str, Any]) -> dict[str, Any]:
    """The binary planes of `base` (an `evaluate_pair_bundle` result) again with `upscale=auto`, each
    plane at the factor a binary request for it runs at. The quantized levels span 0..max_disparity,
    which no factor above 1 fits, and selective/full run at the input's size: those figures are
    `base`'s."""
    planes = base["binary_planes"]
    h, w = gt.shape
    factor = {v: bundle.upscale_factor(h, w, [v], "auto") for v in set(planes.values())}
    # FeatNet once per factor for the planes that run at it, as the base row runs it once
    conf: dict[int, np.ndarray] = {}
    prepared = {}
    for s in sorted(set(factor.values())):
        vs = sorted(v for v, f in factor.items() if f == s)
        prepared[s] = bundle.prepare(upsample(left, s), upsample(right, s))
        conf.update(zip(vs, bundle.binary_confidence(prepared[s], vs, scale=s)))
    res = {k: v for k, v in base.items() if k not in ("binary_acc", "runtime_ms")}
    res["binary_acc"] = {k: binary_accuracy(conf[v] >= 0.5, gt, v) for k, v in planes.items()}
    res["upscale"] = {k: factor[v] for k, v in planes.items()}
    s50 = res["upscale"]["p50"]
    _, ms = _timed(lambda: bundle.binary(prepared[s50], planes["p50"], s50), 2)
    res["runtime_ms"] = {"binary": ms}
    return res


def sgbm_disparity(left: np.ndarray, right: np.ndarray, num_disparities: int) -> tuple[np.ndarray, float]:
    import cv2

    nd = int(math.ceil(max(16, num_disparities) / 16) * 16)
    # OpenCV needs the search range to fit inside the image (a multiple of 16 below its width).
    nd = max(16, min(nd, (left.shape[1] - 1) // 16 * 16))
    block = 5
    sgbm = cv2.StereoSGBM_create(
        minDisparity=0,
        numDisparities=nd,
        blockSize=block,
        P1=8 * 3 * block * block,
        P2=32 * 3 * block * block,
        disp12MaxDiff=1,
        uniquenessRatio=10,
        speckleWindowSize=100,
        speckleRange=2,
        mode=cv2.STEREO_SGBM_MODE_SGBM_3WAY,
    )
    l8 = (left * 255).round().astype(np.uint8)[:, :, ::-1]
    r8 = (right * 255).round().astype(np.uint8)[:, :, ::-1]
    t0 = time.perf_counter()
    raw = sgbm.compute(l8, r8).astype(np.float32) / 16.0
    ms = (time.perf_counter() - t0) * 1e3
    return raw, ms


def fill_invalid(disp: np.ndarray) -> np.ndarray:
    """KITTI-devkit style background interpolation of holes (value < 0): min of the nearest valid left/right."""
    out = disp.copy()
    h, w = disp.shape
    for y in range(h):
        row = disp[y]
        valid = row >= 0
        if not valid.any():
            out[y] = 0
            continue
        idx = np.arange(w)
        left_idx = np.maximum.accumulate(np.where(valid, idx, -1))
        right_idx = np.minimum.accumulate(np.where(valid, idx, w)[::-1])[::-1]
        lv = np.where(left_idx >= 0, row[np.clip(left_idx, 0, w - 1)], np.inf)
        rv = np.where(right_idx < w, row[np.clip(right_idx, 0, w - 1)], np.inf)
        out[y] = np.where(valid, row, np.minimum(lv, rv))
    return out


def evaluate_pair_sgbm(left, right, gt, rules: PlaneRules, num_disparities: int) -> dict[str, Any]:
    raw, ms = sgbm_disparity(left, right, num_disparities)
    density = float((raw >= 0).mean())
    d = fill_invalid(raw)
    res: dict[str, Any] = {"runtime_ms": {"full": ms}, "density": density}
    res.update(disparity_metrics(d, gt, rules.max_disparity))
    planes = percentile_planes(gt, rules)
    res["binary_planes"] = planes
    res["binary_acc"] = {k: binary_accuracy(d > v, gt, v) for k, v in planes.items()}
    res["miou"] = {}
    for levels in (4, 8, 16):
        used = rules.uniform_levels(levels)
        res["miou"][str(levels)] = miou(true_levels(d, used), gt, used)
    return res


def list_pairs(folder: str | Path) -> list[Path]:
    root = Path(folder)
    if (root / "left.png").exists():
        return [root]
    return sorted(p for p in root.iterdir() if (p / "left.png").exists() and (p / "disp.npy").exists())


def summarize(per_pair: dict[str, dict[str, Any]]) -> dict[str, Any]:
    def mean(getter) -> float:
        vals = [getter(r) for r in per_pair.values()]
        vals = [v for v in vals if v is not None and not (isinstance(v, float) and math.isnan(v))]
        return float(np.mean(vals)) if vals else float("nan")

    out: dict[str, Any] = {"pairs": len(per_pair)}
    for k in ("epe", "bad1", "bad2", "bad3", "d1"):
        out[k] = mean(lambda r, k=k: r.get(k))
    out["binary_acc"] = {q: mean(lambda r, q=q: r["binary_acc"][q]) for q in ("p25", "p50", "p75")}
    out["binary_acc_p50_min"] = min(r["binary_acc"]["p50"] for r in per_pair.values()) if per_pair else float("nan")
    out["miou"] = {lv: mean(lambda r, lv=lv: r["miou"][lv]) for lv in ("4", "8", "16")}
    if all("uncertainty" in r and r["uncertainty"] for r in per_pair.values()) and per_pair:
        u0 = next(iter(per_pair.values()))["uncertainty"]
        out["uncertainty"] = {
            "coverage": {k: mean(lambda r, k=k: r["uncertainty"]["coverage"][k]) for k in u0["coverage"]},
            "density": {f: {m: mean(lambda r, f=f, m=m: r["uncertainty"]["density"][f][m]) for m in ("epe", "d1")}
                        for f in u0["density"]},
            "ause": mean(lambda r: r["uncertainty"]["ause"]),
            "aurg": mean(lambda r: r["uncertainty"]["aurg"]),
        }
    modes = sorted({m for r in per_pair.values() for m in r.get("runtime_ms", {})})
    out["runtime_ms"] = {m: mean(lambda r, m=m: r["runtime_ms"].get(m)) for m in modes}
    return out


def format_table(results: dict[str, Any]) -> str:
    lines = []
    header = f"{'pair':40s} {'method':6s} {'EPE':>6s} {'bad1':>6s} {'bad2':>6s} {'bad3':>6s} {'D1':>6s} {'acc25':>6s} {'acc50':>6s} {'acc75':>6s} {'mIoU4':>6s} {'mIoU8':>6s} {'mIoU16':>6s} {'full ms':>8s}"
    lines.append(header)
    lines.append("-" * len(header))

    def row(name: str, method: str, r: dict[str, Any]) -> str:
        a = r["binary_acc"]
        m = r["miou"]
        rt = r.get("runtime_ms", {}).get("full", float("nan"))
        return (f"{name[:40]:40s} {method:6s} {r['epe']:6.2f} {r['bad1']:6.1f} {r['bad2']:6.1f} {r['bad3']:6.1f} {r['d1']:6.1f} "
                f"{a['p25'] * 100:6.1f} {a['p50'] * 100:6.1f} {a['p75'] * 100:6.1f} {m['4'] * 100:6.1f} "
                f"{m['8'] * 100:6.1f} {m['16'] * 100:6.1f} {rt:8.0f}")

    methods = [("bi3d_sgm", "sgm"), ("bi3d", "bi3d"), ("bi3d_upscale", "up"), ("bi3d_paper", "paper"), ("sgbm", "sgbm"),
               ("sgbm_tuned", "sgbm*")]
    for name in results["bi3d"]["pairs"]:
        for key, label in methods:
            if key in results:
                lines.append(row(name, label, results[key]["pairs"][name]))
    lines.append("-" * len(header))
    for key, label in methods:
        if key in results:
            lines.append(row("MEAN", label, results[key]["mean"]))
    if "bi3d_upscale" in results:
        factors = [v["upscale"]["p50"] for v in results["bi3d_upscale"]["pairs"].values()]
        lines.append("up: binary planes with upscale=auto (the median plane's factor: "
                     + ", ".join(f"{f}x on {factors.count(f)} pairs" for f in sorted(set(factors)))
                     + "); the other figures are bi3d's")
    if "bi3d_sgm" in results:
        lines.append("sgm: the aggregated head (head=sgm: semi-global aggregation over the binary head's confidences at every "
                     "plane; quantized mIoU from the aggregated bins, binary accuracy the binary head's); bi3d: the learned head")
    if "bi3d_paper" in results:
        lines.append("paper: the same weights read the paper's way (cdf=paper: raw confidences, AUC + DispRefine), as served before")
    if "sgbm" in results:
        lines.append("sgbm: StereoSGBM over the same 0..max_disparity range; sgbm*: range tuned per pair (meta.json)")
    for key, label in (("bi3d_sgm", "sgm"), ("bi3d", "bi3d")):
        if key not in results:
            continue
        lines.append(f"uncertainty ({label}: full mode's σ)        cover 1σ/2σ/3σ   EPE@50/75/90/100 %    D1@50/75/90/100 %   AUSE  AURG")
        rows = list(results[key]["pairs"].items()) + [("MEAN", results[key]["mean"])]
        for name, r in rows:
            u = r.get("uncertainty")
            if not u:
                continue
            c, d = u["coverage"], u["density"]
            lines.append(f"  {name[:40]:40s} {c['1'] * 100:5.1f} {c['2'] * 100:5.1f} {c['3'] * 100:5.1f}  "
                         + " ".join(f"{d[f]['epe']:5.2f}" for f in ("0.5", "0.75", "0.9", "1.0")) + "  "
                         + " ".join(f"{d[f]['d1']:5.1f}" for f in ("0.5", "0.75", "0.9", "1.0"))
                         + f"  {u['ause']:5.2f} {u['aurg']:5.2f}")
    rt = results["bi3d"]["mean"]["runtime_ms"]
    lines.append("bi3d runtime per mode (ms, mean over pairs): " + ", ".join(f"{k} {v:.0f}" for k, v in rt.items()))
    return "\n".join(lines)


def evaluate(
    bundle_dir: str, pair_folders: list[str], threads: int | None = None, sgbm: bool = True, paper: bool = True
) -> dict[str, Any]:
    from .pipeline import Bundle, load_image

    bundle = Bundle(bundle_dir, threads=threads)
    rules = bundle.rules("binary")
    per_bi3d: dict[str, Any] = {}
    per_sgm: dict[str, Any] = {}
    per_paper: dict[str, Any] = {}
    per_up: dict[str, Any] = {}
    per_sgbm: dict[str, Any] = {}
    per_sgbm_tuned: dict[str, Any] = {}
    for folder in pair_folders:
        for pair in list_pairs(folder):
            left = load_image(pair / "left.png")
            right = load_image(pair / "right.png")
            gt = np.load(pair / "disp.npy").astype(np.float32)
            name = pair.name
            per_bi3d[name] = evaluate_pair_bundle(bundle, left, right, gt, head="regnet")
            if bundle.aggregation is not None:
                per_sgm[name] = evaluate_pair_aggregated(bundle, left, right, gt, per_bi3d[name])
            if bundle.upscale_rule is not None:
                per_up[name] = evaluate_pair_upscaled(bundle, left, right, gt, per_bi3d[name])
            if paper:
                per_paper[name] = evaluate_pair_bundle(bundle, left, right, gt, cdf="paper")
            if sgbm:
                # Same search range as Bi3D (0..max_disparity), and the per-pair range from meta.json
                # (a user who knows the scene's range in advance) when the pair has one.
                per_sgbm[name] = evaluate_pair_sgbm(left, right, gt, rules, bundle.max_disparity)
                meta = {}
                if (pair / "meta.json").exists():
                    meta = json.loads((pair / "meta.json").read_text())
                nd = int(meta.get("num_disparities_sgbm", bundle.max_disparity))
                per_sgbm_tuned[name] = evaluate_pair_sgbm(left, right, gt, rules, nd)
    out: dict[str, Any] = {
        "bundle": bundle.manifest["name"],
        "bi3d": {"pairs": per_bi3d, "mean": summarize(per_bi3d)},
    }
    if per_sgm:
        out["bi3d_sgm"] = {"pairs": per_sgm, "mean": summarize(per_sgm), "params": bundle.aggregation.spec()}
    if per_up:
        out["bi3d_upscale"] = {"pairs": per_up, "mean": summarize(per_up), "rule": bundle.upscale_rule.spec()}
    if paper:
        out["bi3d_paper"] = {"pairs": per_paper, "mean": summarize(per_paper)}
    if sgbm:
        out["sgbm"] = {"pairs": per_sgbm, "mean": summarize(per_sgbm), "num_disparities": bundle.max_disparity}
        out["sgbm_tuned"] = {"pairs": per_sgbm_tuned, "mean": summarize(per_sgbm_tuned),
                             "num_disparities": "per pair, from meta.json num_disparities_sgbm"}
    return out


def metrics_entry(results: dict[str, Any], pairs: list[str]) -> dict[str, Any]:
    """What the manifest keeps of an evaluation: each method's means, and per pair the learned and the
    aggregated head's main figures (the uncertainty's per pair only its coverage and AUSE)."""
    entry: dict[str, Any] = {"pairs": pairs, "bi3d": results["bi3d"]["mean"]}
    for method in ("bi3d_sgm", "bi3d_upscale", "bi3d_paper", "sgbm", "sgbm_tuned"):
        if method in results:
            entry[method] = results[method]["mean"]
    entry["per_pair"] = {
        k: {x: v[x] for x in ("epe", "bad3", "d1", "binary_acc", "miou")} for k, v in results["bi3d"]["pairs"].items()
    }
    if "bi3d_sgm" in results:
        entry["per_pair_sgm"] = {
            k: {**{x: v[x] for x in ("epe", "bad1", "bad2", "bad3", "d1", "miou") if x in v},
                **({"uncertainty": {"coverage": v["uncertainty"]["coverage"], "ause": v["uncertainty"]["ause"]}}
                   if v.get("uncertainty") else {})}
            for k, v in results["bi3d_sgm"]["pairs"].items()
        }
    return entry


def evaluate_command(a) -> int:
    from .manifest import read_manifest, write_manifest

    results = evaluate(a.bundle, a.pairs, a.threads, sgbm=not a.no_sgbm)
    print(format_table(results))
    if a.json:
        Path(a.json).write_text(json.dumps(results, indent=1) + "\n")
    if a.write_metrics:
        m = read_manifest(a.bundle)
        key = a.metrics_key or Path(a.pairs[0]).name
        m.setdefault("metrics", {})[key] = metrics_entry(results, a.pairs)
        write_manifest(a.bundle, m)
    return 0
