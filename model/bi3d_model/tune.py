"""Saved plane confidences for choosing the aggregated head's parameters on generated scenes.

`plane-cache` runs a bundle's binary head once per scene at every plane of the continuous range and saves
what the aggregated head reads, so a grid of parameter sets costs only the aggregation
(`bi3d-aggregate --scenes DIR --grid GRID`, the server's own implementation). Layout of `out`:
`planes.json`, and per scene `conf.npy` (float32 [N,H,W], made monotone), `left.npy` (float32 [H,W,3]
in [0, 1]) and `gt.npy` (float32 [H,W], NaN where unknown).
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np


def plane_cache(bundle_dir: str, pairs: list[str], out: str, threads: int | None = None) -> list[str]:
    """Caches every pair of `pairs` (folders of pairs, as `eval` takes them); returns the scene names."""
    from .evaluate import list_pairs
    from .pipeline import Bundle, load_image

    b = Bundle(bundle_dir, threads=threads)
    rules = b.rules("continuous") if "continuous" in b.manifest["heads"] else b.rules("binary")
    planes = rules.range_planes(0, rules.max_disparity)
    root = Path(out)
    root.mkdir(parents=True, exist_ok=True)
    (root / "planes.json").write_text(json.dumps(planes) + "\n")
    names = []
    for folder in pairs:
        for pair in list_pairs(folder):
            dst = root / pair.name
            names.append(pair.name)
            if (dst / "conf.npy").exists():
                continue
            dst.mkdir(exist_ok=True)
            left, right = load_image(pair / "left.png"), load_image(pair / "right.png")
            t = time.perf_counter()
            conf = b.binary_confidence(b.prepare(left, right), planes)
            np.save(dst / "conf.npy", np.minimum.accumulate(conf, axis=0).astype(np.float32))
            np.save(dst / "left.npy", left.astype(np.float32))
            np.save(dst / "gt.npy", np.load(pair / "disp.npy").astype(np.float32))
            print(json.dumps({"scene": pair.name, "planes": len(planes), "s": round(time.perf_counter() - t, 1)}), flush=True)
    return names


# The aggregated head's search: coordinate descent from the untuned start, one parameter at a time over
# these values, twice over, each round keeping the best set by the rule below. Written down before the
# search ran (README model card, "The aggregated head").
START = {"p1": 0.5, "p2": 4.0, "paths": 8, "tau": 0.0, "scale": 32, "max_cost": 9.0,
         "uniqueness": 0, "lr_max_diff": 0.0, "fill": "auc"}
SEARCH: dict[str, list] = {
    "p1": [0.125, 0.25, 0.5, 1.0, 2.0],
    "p2": [1.0, 2.0, 4.0, 8.0, 16.0, 32.0],
    "tau": [0.0, 2.0, 4.0, 8.0, 16.0, 32.0],
    "paths": [4, 8],
    "max_cost": [3.0, 4.5, 6.0, 9.0],
    "uniqueness": [0, 5, 10, 20],
    "lr_max_diff": [0.0, 1.0, 2.0, 4.0],
    "fill": ["auc", "background"],
}
TIE_D1 = 0.1  # points of D1 within which the lower EPE wins


def better(a: dict, b: dict | None) -> bool:
    """The rule: lower mean D1; within TIE_D1 points, lower mean EPE."""
    if b is None:
        return True
    if abs(a["d1"] - b["d1"]) <= TIE_D1:
        return a["epe"] < b["epe"]
    return a["d1"] < b["d1"]


def run_grid(binary: str, scenes: str, grid: list[dict]) -> list[dict]:
    """Scores every parameter set of `grid` on the cached scenes with the server's implementation."""
    import subprocess
    import tempfile

    with tempfile.NamedTemporaryFile("w", suffix=".json", delete=False) as f:
        json.dump(grid, f)
    out = subprocess.run([binary, "--scenes", scenes, "--grid", f.name], check=True, capture_output=True, text=True)
    Path(f.name).unlink()
    return [json.loads(line) for line in out.stdout.splitlines() if line.startswith("{")]


def tune_sgm(binary: str, scenes: str, rounds: int = 2, log=print) -> dict:
    """Coordinate descent over SEARCH from START; returns the best set's scores (and every step's)."""
    best_params = dict(START)
    best = run_grid(binary, scenes, [best_params])[0]
    history = [best]
    log(json.dumps({"start": best}))
    for r in range(rounds):
        for name, values in SEARCH.items():
            grid = [{**best_params, name: v} for v in values if v != best_params[name]]
            for res in run_grid(binary, scenes, grid):
                history.append(res)
                if better(res, best):
                    best, best_params = res, dict(res["params"])
            log(json.dumps({"round": r, "parameter": name, "best": best}))
    return {"best": best, "history": history}


# σ's scale per head, fitted on generated scenes: the quantile of |error| / σ (σ at scale 1) at 68.27 %,
# so a calibrated Gaussian's share of pixels lands within 1σ. Quantized bins are fitted at 8 levels.
SCALE_HEADS = {"aggregated": ("full", "sgm"), "continuous": ("full", "regnet"), "binary": ("quantized", "argmax")}


def fit_uncertainty(bundle_dir: str, pairs: list[str], limit: int | None = None, log=print) -> dict:
    """Fits each head's `uncertainty_scale` on the pairs (generated scenes only) -> {head: scale, ...}."""
    import copy
    import shutil
    import tempfile

    from .evaluate import list_pairs
    from .manifest import read_manifest, write_manifest
    from .pipeline import Bundle, load_image
    from .uncertainty import fit_scale

    # σ at scale 1: a copy of the bundle without scales
    tmp = Path(tempfile.mkdtemp(prefix="bi3d-fit-"))
    try:
        shutil.copytree(bundle_dir, tmp / "b")
        m = read_manifest(tmp / "b")
        for h in m["heads"].values():
            h.pop("uncertainty_scale", None)
        write_manifest(tmp / "b", m)
        b = Bundle(tmp / "b")
        pairs_list = [p for f in pairs for p in list_pairs(f)][:limit]
        errs: dict[str, list] = {k: [] for k in SCALE_HEADS}
        sigs: dict[str, list] = {k: [] for k in SCALE_HEADS}
        for pair in pairs_list:
            left, right = load_image(pair / "left.png"), load_image(pair / "right.png")
            gt = np.load(pair / "disp.npy").astype(np.float32)
            ok = np.isfinite(gt)
            for name, (mode, head) in SCALE_HEADS.items():
                if head == "sgm" and b.aggregation is None:
                    continue
                kw = {"levels": 8} if mode == "quantized" else {}
                r = b.infer(mode, left, right, head=head, **kw)
                errs[name].append(np.abs(r.disparity - gt)[ok])
                sigs[name].append(r.uncertainty[ok])
            log(json.dumps({"scene": pair.name}))
        scales = {k: fit_scale(np.concatenate(errs[k]), np.concatenate(sigs[k])) for k in SCALE_HEADS if errs[k]}
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return scales


def set_uncertainty_scales(bundle_dir: str, scales: dict[str, float], note: str) -> dict:
    from .manifest import read_manifest, write_manifest

    m = read_manifest(bundle_dir)
    for head, s in scales.items():
        if head in m["heads"]:
            m["heads"][head]["uncertainty_scale"] = round(float(s), 4)
    m.setdefault("provenance", {})["uncertainty"] = note
    write_manifest(bundle_dir, m)
    return m
