"""int8 planes: SegNet and FeatNet quantized statically (QDQ) and calibrated on generated scenes only.

`quantize_bundle` writes `segnet.int8.onnx` and `featnet.int8.onnx` beside the float graphs and names
them in the manifest:

    graphs.segnet_int8        the quantized graph (same inputs and outputs as `segnet`)
    graphs.segnet_canvas_int8 the same for the trunk's canvas graph, where it has one
    graphs.featnet_int8       FeatNet's (same inputs and outputs as `featnet`)
    precisions.int8.graphs    {"featnet": "featnet_int8", "segnet": "segnet_int8", "segnet_canvas":
                              "segnet_canvas_int8"}: what a server running int8 swaps in
    precisions.int8.calibration / .guard   how it was calibrated, and how far it moved the answers

Convolutions and transposed convolutions get int8 weights (per output channel) and uint8
activations (per tensor, MinMax with a moving average over the calibration batches). The first two
convolutions, which read the matching cues, and the last two, which write the logits, stay in float:
quantizing the first and the last is where the decisions moved (binary decisions at 65 planes agreed
with f32 on 99.37 % of the dev pairs' and held-out scenes' pixels with every convolution int8, 99.86 %
with those two kept float). The defaults (24 calibration scenes of 8 planes, two convolutions kept
float at each end) were picked among MinMax / percentile ranges, 12-48 scenes, 4-8 planes and one or
two float convolutions at either end by full-mode EPE on held-out generated scenes the guard does not
read (seeds VALIDATION_SEED+10..+21): the largest change there fell from 0.093 px to 0.083 px and the
mean from 0.026 to 0.011. The calibration data are generated scenes from the training seed range; the
guard reads held-out generated scenes and, when given, folders of pairs (the dev pairs are monitored,
never calibrated or tuned on).

FeatNet is calibrated on the same scenes' network inputs. Its guide branch (full resolution, read only
by the refinement), its three first convolutions (they read the image) and its last one (the 1x1 that
writes the features) stay float: 6 of its 13 convolutions, about 70 % of its arithmetic, are int8.
That split was picked the same way, on the same held-out scenes: with only the first and the last
float, one scene's EPE moved by 1.2 px (the features feed a correlation, where small errors move the
winning plane); with the first three float as well, FeatNet alone moved no scene by more than 0.097 px
(mean 0.000), and with SegNet int8 beside it by no more than 0.117 px (mean 0.026)."""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from .manifest import read_manifest, write_manifest

# generated scenes of the training seed range (train.VALIDATION_SEED and up are held out)
CALIBRATION_SEED = 500_000
INT8_GRAPH = "segnet_int8"
INT8_CANVAS_GRAPH = "segnet_canvas_int8"
INT8_FEATNET_GRAPH = "featnet_int8"
# the convolutions of FeatNet's guide branch (full resolution, read only by the refinement) are named so
GUIDE_CONVS = "/featnethr/"


def _canvas_feeds(d: Path, m: dict, canvas: str, feeds: list[dict[str, np.ndarray]]) -> list[dict[str, np.ndarray]]:
    """SegNet's calibration feeds as its canvas graph takes them: the canvas the server's kernel builds
    (`SegNetGraph.canvas`, from the bundle's weights) and, with a left border, the shifts and paddings."""
    import torch

    from .export import joint_from_bundle, served_segnet

    graph = served_segnet(joint_from_bundle(d), m)
    takes = {i["name"] for i in m["graphs"][canvas]["inputs"]}
    out = []
    with torch.no_grad():
        for f in feeds:
            t = {k: torch.from_numpy(v) for k, v in f.items()}
            c = graph.canvas(t["left_features"], t["right_features"], t["plane_request"], t["plane_shift"], t.get("pair_cost"))
            out.append({"canvas": c.numpy(), **{k: f[k] for k in ("plane_shift", "plane_pad_left") if k in takes}})
    return out


def _segnet_feeds(bundle, scenes: int, seed: int, height: int, width: int, planes: int,
                  images: list[dict[str, np.ndarray]] | None = None) -> list[dict[str, np.ndarray]]:
    """SegNet's calibration feeds: FeatNet's features of generated scenes and `planes` random planes
    each; the scenes' network inputs (FeatNet's calibration feeds) are appended to `images`."""
    from .synth import SceneGenerator

    gen = SceneGenerator(height, width, bundle.max_disparity)
    rng = np.random.default_rng(seed)
    top = bundle.max_disparity // bundle.stride
    feeds = []
    for i in range(scenes):
        s = gen.sample(seed + i)
        p = bundle.prepare(s["left"].astype(np.float32), s["right"].astype(np.float32))
        if images is not None:
            images.append({"left": p.left, "right": p.right})
        trunk = bundle.manifest["heads"]["binary"]["trunk"]
        f = bundle.features(trunk, p)
        shifts = np.sort(rng.choice(np.arange(0, top + 1), planes, replace=False)).astype(np.int64)
        feed = {
            "left_features": f["left_features"],
            "right_features": f["right_features"],
            "plane_request": np.zeros(planes, np.int64),
            "plane_shift": shifts,
            "plane_pad_left": np.full(planes, p.pad_left, np.int64),
        }
        for name in bundle.manifest["trunks"][trunk].get("pair_inputs", []):
            feed[name] = f[name]
        feeds.append(feed)
    return feeds


def quantize_bundle(
    bundle_dir: str | os.PathLike,
    scenes: int = 24,
    seed: int = CALIBRATION_SEED,
    height: int = 288,
    width: int = 384,
    planes: int = 8,
    keep_float_first: int = 2,
    keep_float_last: int = 2,
    method: str = "minmax",
    percentile: float = 99.999,
    keep_float: tuple[str, ...] = (),
    featnet: bool = True,
    featnet_keep_float_first: int = 3,
    featnet_keep_float_last: int = 1,
) -> dict[str, Any]:
    """Quantizes the bundle's SegNet in place (see the module doc), and its canvas graph where the trunk
    has one (the same network on the canvas a server builds; their int8 weights are held once, in
    segnet.int8.weights); with `featnet`, FeatNet too (its guide branch and its first and last
    convolutions float, see the module doc); returns the `precisions.int8` entry."""
    import onnx
    import onnxruntime
    from onnxruntime.quantization import CalibrationDataReader, CalibrationMethod, QuantFormat, QuantType, quantize_static

    from .pipeline import Bundle

    d = Path(bundle_dir)
    m = read_manifest(d)
    trunk = m["trunks"][m["heads"]["binary"]["trunk"]]
    seg = trunk["segnet"]
    if any(t["segnet"] != seg or t["featnet"] != trunk["featnet"] for t in m["trunks"].values()):
        raise ValueError("the trunks run different networks; quantize_bundle handles one shared FeatNet and SegNet")
    if method == "minmax":
        calibrate_method, extra_options = CalibrationMethod.MinMax, {"CalibMovingAverage": True}
        activations = "uint8, per tensor, MinMax with a moving average over the batches"
    elif method == "percentile":
        calibrate_method = CalibrationMethod.Percentile
        extra_options = {"CalibPercentile": percentile}
        activations = f"uint8, per tensor, the {percentile} percentile of |x| over the batches"
    else:
        raise ValueError(f"calibration method {method!r}: minmax or percentile")
    b = Bundle(d, threads=os.cpu_count())
    images: list[dict[str, np.ndarray]] = []
    feeds = _segnet_feeds(b, scenes, seed, height, width, planes, images)

    def ends(convs: list[str], first: int, last: int) -> list[str]:
        return convs[:first] + (convs[len(convs) - last :] if last else [])

    def quantize(name: str, graph_feeds: list[dict[str, np.ndarray]], to: str, keep) -> tuple[list[str], int]:
        """Graph `name` quantized on `graph_feeds` into graph `to` (file <stem>.int8.onnx), the
        convolutions `keep(names in graph order)` names kept float; returns those and how many were
        quantized."""
        src = d / m["graphs"][name]["file"]
        dst = d / (src.stem + ".int8.onnx")
        convs = [n.name for n in onnx.load(str(src)).graph.node if n.op_type in ("Conv", "ConvTranspose")]
        kept = keep(convs)

        class Reader(CalibrationDataReader):
            def __init__(self) -> None:
                self.it = iter(graph_feeds)

            def get_next(self):
                return next(self.it, None)

        with tempfile.TemporaryDirectory() as tmp:
            out = Path(tmp) / dst.name
            quantize_static(
                str(src),
                str(out),
                Reader(),
                quant_format=QuantFormat.QDQ,
                per_channel=True,
                activation_type=QuantType.QUInt8,
                weight_type=QuantType.QInt8,
                op_types_to_quantize=["Conv", "ConvTranspose"],
                nodes_to_exclude=kept,
                calibrate_method=calibrate_method,
                extra_options=extra_options,
            )
            shutil.move(str(out), dst)
        data = dst.read_bytes()
        g = dict(m["graphs"][name])
        g.update(file=dst.name, sha256=hashlib.sha256(data).hexdigest(), bytes=len(data), precision="int8")
        g.pop("data", None)
        if name == seg:
            g.pop("kernel", None)  # a canvas graph's kernel entry stays: its input is the same canvas
        m["graphs"][to] = g
        return kept, len(convs) - len(kept)

    def seg_keep(convs: list[str]) -> list[str]:
        kept = ends(convs, keep_float_first, keep_float_last)
        return kept + [c for c in convs if c in keep_float and c not in kept]

    kept, quantized = quantize(seg, feeds, INT8_GRAPH, seg_keep)
    swaps = {seg: INT8_GRAPH}
    canvas = trunk.get("segnet_canvas")
    if canvas:
        swaps[canvas] = INT8_CANVAS_GRAPH
        quantize(canvas, _canvas_feeds(d, m, canvas, feeds), INT8_CANVAS_GRAPH, seg_keep)
    feat: dict[str, Any] = {}
    if featnet:
        def feat_keep(convs: list[str]) -> list[str]:
            guide = [c for c in convs if GUIDE_CONVS in c]
            return ends([c for c in convs if c not in guide], featnet_keep_float_first, featnet_keep_float_last) + guide

        fkept, fquantized = quantize(trunk["featnet"], images, INT8_FEATNET_GRAPH, feat_keep)
        swaps[trunk["featnet"]] = INT8_FEATNET_GRAPH
        feat = {"featnet": {"kept_float": fkept, "quantized_ops": fquantized,
                            "data": "the same scenes' network inputs (both views)"}}
    elif INT8_FEATNET_GRAPH in m["graphs"]:  # an earlier run's, which this entry no longer swaps in
        (d / m["graphs"].pop(INT8_FEATNET_GRAPH)["file"]).unlink(missing_ok=True)
    entry = {
        "graphs": swaps,
        "calibration": {
            "tool": f"onnxruntime.quantization.quantize_static (onnxruntime {onnxruntime.__version__}), QDQ",
            "weights": "int8, per output channel (symmetric)",
            "activations": activations,
            "ops": ["Conv", "ConvTranspose"],
            "kept_float": kept,
            "quantized_ops": quantized,
            "data": (
                f"generated scenes only (bi3d_model.synth, training seed range {seed}..{seed + scenes - 1}, "
                f"{height}x{width}), {planes} random planes each; no real frame"
            ),
            **feat,
        },
    }
    m.setdefault("precisions", {})["int8"] = entry
    write_manifest(d, m)
    if canvas:
        from .export import share_weights

        share_weights(d, [INT8_GRAPH, INT8_CANVAS_GRAPH], "segnet.int8.weights")  # the same int8 weights once
    return read_manifest(d)["precisions"]["int8"]


def guard(
    bundle_dir: str | os.PathLike,
    pairs: list[str | os.PathLike] = (),
    held_out: int = 4,
    height: int = 288,
    width: int = 384,
    max_full_pixels: int = 200_000,
) -> dict[str, Any]:
    """How far int8 moves the answers: binary decisions at every plane of the binary head's step
    agreeing with f32, and full-mode EPE against ground truth (pairs up to `max_full_pixels`: the
    reference pipeline runs a full map's planes at once) on held-out generated scenes and `pairs`
    (folders with left.png, right.png and disp.npy). Written into `precisions.int8.guard`."""
    from .evaluate import disparity_metrics
    from .pipeline import Bundle, load_image
    from .synth import SceneGenerator
    from .train import VALIDATION_SEED

    d = Path(bundle_dir)
    f32 = Bundle(d, threads=os.cpu_count())
    i8 = Bundle(d, threads=os.cpu_count(), precision="int8")
    head = f32.manifest["heads"]["binary"]
    step = int(head["plane_step"])
    planes = list(range(int(head["min_disparity"]), int(head["max_disparity"]) + 1, step))
    todo: list[tuple[str, np.ndarray, np.ndarray, np.ndarray]] = []
    for p in pairs:
        p = Path(p)
        todo.append((p.name, load_image(p / "left.png"), load_image(p / "right.png"), np.load(p / "disp.npy")))
    gen = SceneGenerator(height, width, f32.max_disparity)
    for i in range(held_out):
        s = gen.sample(VALIDATION_SEED + i)
        todo.append((f"held-out {VALIDATION_SEED + i}", s["left"].astype(np.float32), s["right"].astype(np.float32), s["disparity"]))
    per: dict[str, Any] = {}
    agree = total = 0
    for name, left, right, gt in todo:
        a = f32.binary_confidence(f32.prepare(left, right), planes) >= 0.5
        b = i8.binary_confidence(i8.prepare(left, right), planes) >= 0.5
        same = int((a == b).sum())
        agree += same
        total += a.size
        row: dict[str, Any] = {"binary_agree_pct": round(100.0 * same / a.size, 3)}
        if left.shape[0] * left.shape[1] <= max_full_pixels:
            e0 = disparity_metrics(f32.infer("full", left, right).disparity, gt, f32.max_disparity)["epe"]
            e1 = disparity_metrics(i8.infer("full", left, right).disparity, gt, f32.max_disparity)["epe"]
            row.update(full_epe_f32=round(e0, 4), full_epe_int8=round(e1, 4), full_epe_change=round(e1 - e0, 4))
        per[name] = row
    result = {
        "planes": len(planes),
        "binary_agree_pct": round(100.0 * agree / max(total, 1), 3),
        "max_full_epe_change": max((abs(r["full_epe_change"]) for r in per.values() if "full_epe_change" in r), default=None),
        "pairs": per,
        "run_on": "ONNX Runtime's CPU provider (the reference pipeline)",
    }
    m = read_manifest(d)
    m["precisions"]["int8"]["guard"] = result
    write_manifest(d, m)
    return result


def main_quantize(a) -> int:
    entry = quantize_bundle(a.bundle, scenes=a.scenes, seed=a.seed, planes=a.planes,
                           keep_float_first=a.keep_float_first, keep_float_last=a.keep_float_last,
                           method=a.method, percentile=a.percentile, featnet=not a.segnet_only,
                           featnet_keep_float_first=a.featnet_keep_float_first,
                           featnet_keep_float_last=a.featnet_keep_float_last)
    print(json.dumps({"bundle": a.bundle, "int8": entry["calibration"]}, indent=2))
    if a.guard_held_out or a.guard_pairs:
        print(json.dumps(guard(a.bundle, a.guard_pairs, held_out=a.guard_held_out), indent=2))
    return 0
