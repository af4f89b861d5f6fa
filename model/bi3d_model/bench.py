"""The same networks in PyTorch eager, run the way the reference demo scripts run them, for a
side-by-side with the server's `bi3d-bench` in one sitting (`make bench`).

- binary: one forward of the binary model (FeatNet on both views, FeatNetHR, SegNet, SegRefine) for the plane;
- quantized N levels: one whole binary forward per plane, N - 1 of them (as the reference's quantized demo);
- full: one forward of the continuous model over 0..max_disparity (the paper's head: AUC + DispRefine).

Weights come from the bundle itself (`joint_from_bundle`), so both sides compute with the same numbers.
Timings are the median of `repeat` runs after one warm-up, on `threads` intra-op threads.
"""

from __future__ import annotations

import statistics
import time
from pathlib import Path

import numpy as np
import torch

from .export import joint_from_bundle
from .pipeline import Bundle, load_image


def _median_ms(f, repeat: int) -> float:
    f()
    times = []
    for _ in range(repeat):
        t = time.perf_counter()
        f()
        times.append((time.perf_counter() - t) * 1e3)
    return statistics.median(times)


def bench_eager(bundle_dir: str, pair: str, repeat: int = 3, threads: int = 2, full: bool = True, levels: int = 8) -> dict[str, float]:
    torch.set_num_threads(threads)
    model = joint_from_bundle(bundle_dir)
    served = Bundle(bundle_dir, threads=threads)
    left, right = load_image(Path(pair) / "left.png"), load_image(Path(pair) / "right.png")
    p = served.prepare(left, right)
    lt, rt = torch.from_numpy(p.left), torch.from_numpy(p.right)
    rules = served.rules("binary")
    binary = model.binary_model().eval()
    continuous = model.continuous_model().eval()
    out: dict[str, float] = {}
    with torch.inference_mode():
        plane = rules.snap(30.0)
        out["binary"] = _median_ms(lambda: binary(lt, rt, [plane]), repeat)
        planes = rules.uniform_levels(levels)
        out[f"quantized {levels} levels"] = _median_ms(lambda: [binary(lt, rt, [d]) for d in planes], max(1, repeat // 2))
        if full:
            out["full 0-192"] = _median_ms(lambda: continuous(lt, rt, 0, served.max_disparity), 1)
    return out


def bench_command(a) -> int:
    res = bench_eager(a.bundle, a.pair, a.repeat, a.threads, not a.no_full, a.levels)
    h, w = np.asarray(load_image(Path(a.pair) / "left.png")).shape[:2]
    print(f"PyTorch {torch.__version__} eager, {Path(a.bundle).name} on {a.pair} ({w}x{h}), {a.threads} threads, median")
    print("| mode | eager ms |")
    print("|---|---:|")
    for k, v in res.items():
        print(f"| {k} | {v:.1f} |")
    return 0


def sgbm_command(a) -> int:
    """StereoSGBM (OpenCV, the evaluation's settings) on the same pair and cores: what a user would pick
    instead, for the benchmark table."""
    import cv2

    from .evaluate import sgbm_disparity

    cv2.setNumThreads(a.threads)
    left, right = load_image(Path(a.pair) / "left.png"), load_image(Path(a.pair) / "right.png")
    times = [sgbm_disparity(left, right, a.num_disparities)[1] for _ in range(a.repeat + 1)][1:]
    h, w = left.shape[:2]
    print(f"OpenCV {cv2.__version__} StereoSGBM (3-way, 5x5, 0..{a.num_disparities} px) on {a.pair} ({w}x{h}), "
          f"{a.threads} threads: whole disparity map {statistics.median(times):.1f} ms (median of {a.repeat})")
    return 0
