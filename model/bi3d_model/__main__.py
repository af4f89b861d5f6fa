"""`python -m bi3d_model <command>`: summary, export, convert, infer, synth, train, eval, burst, burst-return."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from .machine import cpu_has_bf16


def _planes(text: str) -> list[float]:
    try:
        return [float(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"planes must be comma-separated numbers, got {text!r}") from None


def cmd_summary(a: argparse.Namespace) -> int:
    from .config import get_config
    from .summary import summarize

    print(json.dumps(summarize(get_config(a.config), a.variant, a.height, a.width), indent=2))
    return 0


def cmd_export(a: argparse.Namespace) -> int:
    import torch

    from .bi3d import Bi3DJoint
    from .config import get_config
    from .export import BundleSpec, export_bundle
    from .refine import GuidedFilter
    from .upscale import UpscaleRule

    if a.weights:
        from .train import load_joint

        model, ck = load_joint(a.weights)
        if a.config and model.cfg.name != a.config:
            print(f"error: {a.weights} holds config {model.cfg.name!r}, not {a.config!r}", file=sys.stderr)
            return 2
        weights = f"trained by bi3d_model train ({Path(a.weights).name}, step {ck.get('step')})"
        licence = a.licence or "Apache-2.0 (weights trained by the bi3d-serve project on synthetic data)"
        seed = None
    else:
        torch.manual_seed(a.seed)
        model = Bi3DJoint(get_config(a.config or "small"), a.regularization)
        weights = f"random initialisation (torch.manual_seed({a.seed}))"
        licence = a.licence or "Apache-2.0"
        seed = str(a.seed)
    try:
        gf = GuidedFilter.parse(a.guided_filter) if a.guided_filter else None
        up = UpscaleRule.parse(a.upscale).spec() if a.upscale else None
        lb = _left_border(a.left_border)
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    spec = BundleSpec.from_joint(
        model.eval(), a.name or Path(a.out).name, weights, licence, a.description or "", gf, up, lb
    )
    manifest = export_bundle(spec, a.out, seed_note=seed)
    print(json.dumps({"bundle": a.out, "graphs": {k: v["file"] for k, v in manifest["graphs"].items()},
                      "modes": manifest["modes"]}, indent=2))
    return 0


def _left_border(text: str | None) -> int | None:
    """--left-border: a margin in pixels (>= 0), or "none"/absent for no left border."""
    if text is None or text == "none":
        return None
    try:
        margin = int(text)
    except ValueError:
        raise ValueError(f"--left-border: a whole number of pixels or none, got {text!r}") from None
    if margin < 0:
        raise ValueError(f"--left-border must be >= 0 px, got {margin}")
    return margin


def cmd_upgrade(a: argparse.Namespace) -> int:
    from .export import dropped_note, read_manifest, stale_precisions, upgrade_bundle
    from .refine import GuidedFilter
    from .upscale import UpscaleRule

    try:
        gf = "keep" if a.guided_filter is None else None if a.guided_filter == "none" else GuidedFilter.parse(a.guided_filter)
        up = "keep" if a.upscale is None else None if a.upscale == "none" else UpscaleRule.parse(a.upscale).spec()
        lb = "keep" if a.left_border is None else _left_border(a.left_border)
        dropped = stale_precisions(read_manifest(a.bundle))
        m = upgrade_bundle(a.bundle, a.out or a.bundle, gf, up, lb)
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(json.dumps({"bundle": a.out or a.bundle, "format_version": m["format_version"],
                      "trunks": m["trunks"]}, indent=2))
    if dropped:
        print("note: " + dropped_note(dropped), file=sys.stderr)
    return 0


def cmd_aggregated(a: argparse.Namespace) -> int:
    from .export import set_aggregated

    params = None if a.params == "none" else json.loads(Path(a.params).read_text() if Path(a.params).exists() else a.params)
    try:
        m = set_aggregated(a.bundle, params, [d for d in a.default_modes.split(",") if d], a.chosen or "")
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(json.dumps({"bundle": a.bundle, "aggregated": m["heads"].get("aggregated")}, indent=2))
    return 0


def cmd_convert(a: argparse.Namespace) -> int:
    from .config import get_config
    from .convert import ConversionError, convert

    try:
        manifest = convert(a.binary, a.continuous, a.out, get_config(a.config), a.name)
    except ConversionError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(json.dumps({"bundle": a.out, "modes": manifest["modes"], "shared_trunk": manifest["shared_trunk"]}, indent=2))
    return 0


def cmd_infer(a: argparse.Namespace) -> int:
    import numpy as np

    from .pipeline import Bundle, load_image
    from .planes import PlaneError

    b = Bundle(a.bundle, threads=a.threads)
    left, right = load_image(a.left), load_image(a.right)
    kw: dict = {}
    if a.mode == "binary":
        if a.disparity is None:
            print("error: binary mode needs --disparity", file=sys.stderr)
            return 2
        kw["disparity"] = a.disparity
    elif a.mode == "quantized":
        if a.planes is None and a.levels is None:
            print("error: quantized mode needs --levels or --planes", file=sys.stderr)
            return 2
        kw["levels"], kw["planes"] = a.levels, a.planes
    elif a.mode == "selective":
        if a.min is None or a.max is None:
            print("error: selective mode needs --min and --max", file=sys.stderr)
            return 2
        kw["min"], kw["max"] = a.min, a.max
    if a.mode != "binary":
        kw["cdf"] = a.cdf
        kw["head"] = a.head
        kw.update(max_uncertainty_px=a.max_uncertainty_px, max_uncertainty_m=a.max_uncertainty_m, keep=a.keep)
        if a.focal_px is not None:
            kw["calibration"] = (a.focal_px, a.baseline_m, a.doffs)
    if a.upscale != "1":
        kw["upscale"] = a.upscale if a.upscale == "auto" else int(a.upscale)
    try:
        r = b.infer(a.mode, left, right, **kw)
    except (PlaneError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    out = r.confidence if a.mode == "binary" else r.disparity
    np.save(a.out, np.ascontiguousarray(out, dtype=np.float32))
    if a.labels:
        np.save(a.labels, r.labels)
    if a.uncertainty:
        np.save(a.uncertainty, np.ascontiguousarray(r.uncertainty, dtype=np.float32))
    print(json.dumps({"mode": r.mode, "planes": r.planes, "upscale": r.upscale, "shape": list(out.shape),
                      "timings_ms": {k: round(v, 2) for k, v in r.timings_ms.items()}}))
    return 0


def cmd_synth(a: argparse.Namespace) -> int:
    import numpy as np
    from PIL import Image

    from .synth import SceneGenerator
    from .train import VALIDATION_SEED

    gen = SceneGenerator(a.height, a.width, a.max_disparity)
    out = Path(a.out)
    start = VALIDATION_SEED + a.offset if a.held_out else a.offset
    f = a.downscale
    if f < 1 or a.height % f or a.width % f:
        print(f"error: --downscale must be a whole factor of the height and width, got {f}", file=sys.stderr)
        return 2
    for i in range(a.count):
        seed = start + i
        s = gen.sample(seed)
        if f > 1:
            # a sensor with f times fewer pixels a side: each pixel the mean of its f x f block; the
            # disparity (in the small image's pixels) sampled at the block's centre
            h, w = a.height // f, a.width // f
            s = {
                "left": s["left"].reshape(h, f, w, f, 3).mean(axis=(1, 3)),
                "right": s["right"].reshape(h, f, w, f, 3).mean(axis=(1, 3)),
                "disparity": s["disparity"][f // 2 :: f, f // 2 :: f] / f,
            }
        d = out / f"synth_{seed}"
        d.mkdir(parents=True, exist_ok=True)
        Image.fromarray((s["left"] * 255).round().astype(np.uint8)).save(d / "left.png")
        Image.fromarray((s["right"] * 255).round().astype(np.uint8)).save(d / "right.png")
        np.save(d / "disp.npy", s["disparity"].astype(np.float32))
        (d / "meta.json").write_text(json.dumps({"source": "bi3d_model.synth", "seed": seed,
                                                 "height": a.height // f, "width": a.width // f,
                                                 **({"downscale": f} if f > 1 else {})}) + "\n")
    print(json.dumps({"out": str(out), "count": a.count, "first_seed": start}))
    return 0


def cmd_train(a: argparse.Namespace) -> int:
    from .train import Recipe, train

    r = Recipe()
    for k in ("config", "regularization", "steps", "batch", "lr", "seed", "threads", "workers", "validate_every",
              "validation_scenes", "patience", "checkpoint_every", "max_hours", "planes_per_sample",
              "continuous_samples", "full_range_every", "binary_only_steps", "uniform_planes", "init_from", "warmup_steps", "stop_at",
              "low_contrast", "ema_decay", "camera", "boundary_weight", "boundary_radius", "served_like",
              "validation_offset", "epe_weight"):
        v = getattr(a, k, None)
        if v is not None:
            setattr(r, k, v)
    if a.crop:
        r.crop_height, r.crop_width = (int(x) for x in a.crop.lower().split("x"))
    if a.validation_size:
        r.validation_size = tuple(int(x) for x in a.validation_size.lower().split("x"))
    if a.scene_scales:
        r.scene_scales = tuple(float(x) for x in a.scene_scales.split(","))
    r.bf16_trunk = cpu_has_bf16() if a.trunk_precision == "auto" else a.trunk_precision == "bf16"
    result = train(r, a.out, resume=a.resume, progress=not a.no_progress)
    print(json.dumps({"step": result["step"], "best": result["best"]}, default=str))
    return 0


def cmd_plane_cache(a: argparse.Namespace) -> int:
    from .tune import plane_cache

    names = plane_cache(a.bundle, a.pairs, a.out, a.threads)
    print(json.dumps({"out": a.out, "scenes": len(names)}))
    return 0


def _size(text: str) -> tuple[int, int]:
    try:
        h, w = (int(x) for x in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"a size is HxW, got {text!r}") from None
    return h, w


def cmd_burst(a: argparse.Namespace) -> int:
    import time

    from .machine import burst_problems, burst_warnings

    started = time.monotonic()
    problems = burst_problems(a.device, from_bundle=bool(a.from_bundle))
    if problems:
        print("burst: this machine lacks what the burst needs:\n  " + "\n  ".join(problems), file=sys.stderr)
        return 3
    for w in burst_warnings():
        print(f"burst: warning: {w} is missing: the scenes differ from those made where it is installed", file=sys.stderr)
    from .burst import BurstOptions, run_burst

    o = BurstOptions(
        out=Path(a.out), budget_s=a.budget_min * 60, device=a.device, checkpoint=a.checkpoint, from_bundle=a.from_bundle or "",
        batch=a.batch, planes=a.planes, crop=a.crop, scene_scales=tuple(float(x) for x in a.scene_scales.split(",")),
        workers=a.workers, lr=a.lr, lr_final=a.lr_final, ema_decay=a.ema_decay, checkpoint_every_s=a.checkpoint_every_s,
        log_every_s=a.log_every_s, validation_scenes=a.validation_scenes, validation_size=a.validation_size,
        monitor_dev=not a.no_dev, dev_root=a.dev_pairs or "", max_steps=a.max_steps, started=started,
        piece_bytes=int(a.piece_mib * 2**20),
    )
    try:
        record = run_burst(o)
    except ValueError as e:
        print(f"burst: {e}", file=sys.stderr)
        return 2
    return 0 if record.get("steps") else 1


def cmd_burst_return(a: argparse.Namespace) -> int:
    from .burst_return import burst_return

    try:
        burst_return(a)
    except FileNotFoundError as e:
        print(f"burst-return: {e}", file=sys.stderr)
        return 2
    return 0


def cmd_tune_sgm(a: argparse.Namespace) -> int:
    from .tune import tune_sgm

    result = tune_sgm(a.aggregate_bin, a.scenes, a.rounds)
    if a.json:
        Path(a.json).write_text(json.dumps(result, indent=1) + "\n")
    print(json.dumps(result["best"]))
    return 0


def cmd_fit_uncertainty(a: argparse.Namespace) -> int:
    from .tune import fit_uncertainty, set_uncertainty_scales

    scales = fit_uncertainty(a.bundle, a.pairs, a.limit)
    note = (f"uncertainty_scale per head fitted on {', '.join(a.pairs)} (generated scenes; {a.limit or 'all'} of them): "
            "68.27 % of |error| / σ")
    if a.write:
        set_uncertainty_scales(a.bundle, scales, note)
    print(json.dumps({"scales": scales, "written": a.write}))
    return 0


def cmd_eval(a: argparse.Namespace) -> int:
    from .evaluate import evaluate_command

    return evaluate_command(a)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m bi3d_model", description=__doc__)
    sub = p.add_subparsers(dest="command", required=True)

    s = sub.add_parser("summary", help="parameter counts and MACs per module")
    s.add_argument("--config", default="paper")
    s.add_argument("--variant", default="binary", choices=["binary", "continuous2d", "continuous3d"])
    s.add_argument("--height", type=int, default=576)
    s.add_argument("--width", type=int, default=960)
    s.set_defaults(func=cmd_summary)

    s = sub.add_parser("export", help="export a bundle (random init unless --weights)")
    s.add_argument("--config", default=None, help="paper, small or tiny (default small; taken from --weights)")
    s.add_argument("--out", required=True)
    s.add_argument("--weights", help="a bi3d_model training checkpoint (NVlabs checkpoints: use convert)")
    s.add_argument("--regularization", default="2d", choices=["2d", "3d"])
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--name")
    s.add_argument("--description")
    s.add_argument("--licence")
    s.add_argument("--guided-filter", metavar="R,EPS,S",
                   help="the binary head's guided filter on the left image: radius px, eps, subsample (default: none)")
    s.add_argument("--upscale", metavar="PIXELS,MAX",
                   help="the binary head's rule for upscale=auto: factor round(sqrt(PIXELS / (H*W))), at most MAX (default: none)")
    s.add_argument("--left-border", metavar="PX",
                   help="SegNet's left border: each plane's logits left of its first possible match + PX px come from that column (default: none)")
    s.set_defaults(func=cmd_export)

    s = sub.add_parser("bench-eager", help="time the bundle's networks in PyTorch eager, the reference demo's way")
    s.add_argument("--bundle", required=True)
    s.add_argument("--pair", required=True, help="a folder with left.png and right.png")
    s.add_argument("--repeat", type=int, default=3)
    s.add_argument("--threads", type=int, default=2)
    s.add_argument("--levels", type=int, default=8)
    s.add_argument("--no-full", action="store_true")
    s.set_defaults(func=lambda a: __import__("bi3d_model.bench", fromlist=["bench_command"]).bench_command(a))

    s = sub.add_parser("bench-sgbm", help="time OpenCV StereoSGBM on a pair (the benchmark's yardstick)")
    s.add_argument("--pair", required=True)
    s.add_argument("--repeat", type=int, default=5)
    s.add_argument("--threads", type=int, default=2)
    s.add_argument("--num-disparities", type=int, default=192)
    s.set_defaults(func=lambda a: __import__("bi3d_model.bench", fromlist=["sgbm_command"]).sgbm_command(a))

    s = sub.add_parser("checkpoint-from-bundle", help="a training checkpoint with a bundle's weights, for train --init-from")
    s.add_argument("--bundle", required=True)
    s.add_argument("--out", required=True)
    s.set_defaults(func=lambda a: print(__import__("bi3d_model.train", fromlist=["checkpoint_from_bundle"]).checkpoint_from_bundle(a.bundle, a.out)) or 0)

    s = sub.add_parser("upgrade", help="format-1 bundle -> format 2 (matching cost once per pair), same weights")
    s.add_argument("--bundle", required=True)
    s.add_argument("--out", help="default: upgrade in place")
    s.add_argument("--guided-filter", metavar="R,EPS,S|none", help="the binary head's guided filter (default: as the bundle has it)")
    s.add_argument("--upscale", metavar="PIXELS,MAX|none", help="the binary head's upscale rule (default: as the bundle has it)")
    s.add_argument("--left-border", metavar="PX|none", help="SegNet's left-border margin (default: as the bundle has it)")
    s.set_defaults(func=cmd_upgrade)

    s = sub.add_parser("quantize", help="give a bundle int8 planes: SegNet and FeatNet quantized statically, calibrated on generated scenes")
    s.add_argument("--bundle", required=True)
    s.add_argument("--scenes", type=int, default=24, help="generated calibration scenes (training seed range)")
    s.add_argument("--seed", type=int, default=500_000, help="first calibration seed")
    s.add_argument("--planes", type=int, default=8, help="random planes per calibration scene")
    s.add_argument("--keep-float-first", type=int, default=2, help="SegNet's first convolutions kept float (the cue layers)")
    s.add_argument("--keep-float-last", type=int, default=2, help="SegNet's last convolutions kept float (the logits and the one before)")
    s.add_argument("--segnet-only", action="store_true", help="leave FeatNet float (default: FeatNet is quantized too)")
    s.add_argument("--featnet-keep-float-first", type=int, default=3, help="FeatNet's first convolutions kept float (they read the image)")
    s.add_argument("--featnet-keep-float-last", type=int, default=1, help="FeatNet's last convolutions kept float (they write the features); its guide branch stays float")
    s.add_argument("--method", choices=["minmax", "percentile"], default="minmax", help="activation ranges: MinMax with a moving average, or a percentile of |x|")
    s.add_argument("--percentile", type=float, default=99.999, help="--method percentile: the percentile")
    s.add_argument("--guard-held-out", type=int, default=4, help="held-out generated scenes the accuracy guard reads")
    s.add_argument("--guard-pairs", nargs="*", default=[], help="folders of pairs (left.png, right.png, disp.npy) it also reads")
    s.set_defaults(func=lambda a: __import__("bi3d_model.quantize", fromlist=["main_quantize"]).main_quantize(a))

    s = sub.add_parser("aggregated", help="give a bundle the aggregated head (head=sgm) with these parameters, or none")
    s.add_argument("--bundle", required=True)
    s.add_argument("--params", required=True, help="a JSON object (or a file with one) of SgmParams, or none")
    s.add_argument("--default-modes", default="selective,full", help="modes that read it by default (quantized; selective,full)")
    s.add_argument("--chosen", help="how the parameters were chosen (kept in the manifest)")
    s.set_defaults(func=cmd_aggregated)

    s = sub.add_parser("convert", help="convert NVlabs/Bi3D checkpoints into a bundle")
    s.add_argument("--binary")
    s.add_argument("--continuous")
    s.add_argument("--out", required=True)
    s.add_argument("--config", default="paper")
    s.add_argument("--name")
    s.set_defaults(func=cmd_convert)

    s = sub.add_parser("infer", help="run one mode of a bundle on a stereo pair, write float32 HxW .npy")
    s.add_argument("--bundle", required=True)
    s.add_argument("--left", required=True)
    s.add_argument("--right", required=True)
    s.add_argument("--mode", required=True, choices=["binary", "quantized", "selective", "full"])
    s.add_argument("--disparity", type=float)
    s.add_argument("--levels", type=int)
    s.add_argument("--planes", type=_planes)
    s.add_argument("--cdf", choices=["monotone", "paper"], default="monotone", help="quantized, selective, full: monotone confidence curve (default) or the paper's raw one")
    s.add_argument("--min", type=float)
    s.add_argument("--max", type=float)
    s.add_argument("--head", choices=["argmax", "sgm", "regnet"], default=None,
                   help="quantized: argmax or sgm; selective, full: sgm or regnet (default: the bundle's)")
    s.add_argument("--uncertainty", help="also write σ, px (.npy float32; quantized, selective, full)")
    s.add_argument("--max-uncertainty-px", type=float)
    s.add_argument("--max-uncertainty-m", type=float, help="needs --focal-px and --baseline-m")
    s.add_argument("--keep", type=float, help="keep the most certain fraction of the pixels with a disparity")
    s.add_argument("--focal-px", type=float)
    s.add_argument("--baseline-m", type=float)
    s.add_argument("--doffs", type=float, default=0.0)
    s.add_argument("--out", required=True)
    s.add_argument("--labels", help="also write the labels (.npy uint8): quantized level / selective 0,1,2")
    s.add_argument("--upscale", default="1", choices=["auto", "1", "2", "3", "4", "5", "6", "7", "8"],
                   help="binary, quantized: run on the pair upsampled this many times (auto: the bundle's rule; default 1)")
    s.add_argument("--threads", type=int, default=None)
    s.set_defaults(func=cmd_infer)

    s = sub.add_parser("plane-cache", help="save the binary head's monotone confidences at every plane (bi3d-aggregate's input)")
    s.add_argument("--bundle", required=True)
    s.add_argument("--pairs", nargs="+", required=True, help="folders of pairs (left.png, right.png, disp.npy)")
    s.add_argument("--out", required=True)
    s.add_argument("--threads", type=int, default=None)
    s.set_defaults(func=cmd_plane_cache)

    s = sub.add_parser("tune-sgm", help="choose the aggregated head's parameters on cached generated scenes")
    s.add_argument("--scenes", required=True, help="a plane-cache folder of generated scenes (never the dev pairs)")
    s.add_argument("--aggregate-bin", default="target/release/bi3d-aggregate")
    s.add_argument("--rounds", type=int, default=2)
    s.add_argument("--json")
    s.set_defaults(func=cmd_tune_sgm)

    s = sub.add_parser("fit-uncertainty", help="fit each head's uncertainty scale on generated scenes (never the dev pairs)")
    s.add_argument("--bundle", required=True)
    s.add_argument("--pairs", nargs="+", required=True)
    s.add_argument("--limit", type=int)
    s.add_argument("--write", action="store_true", help="store the scales in the bundle's manifest")
    s.set_defaults(func=cmd_fit_uncertainty)

    s = sub.add_parser("synth", help="write generated pairs in the dev-pair layout")
    s.add_argument("--out", required=True)
    s.add_argument("--count", type=int, default=8)
    s.add_argument("--height", type=int, default=384)
    s.add_argument("--width", type=int, default=640)
    s.add_argument("--max-disparity", type=float, default=192.0)
    s.add_argument("--offset", type=int, default=0)
    s.add_argument("--held-out", action="store_true", help="use the validation seed range (never trained on)")
    s.add_argument("--downscale", type=int, default=1,
                   help="render at --height x --width, write f times smaller a side (block means; disparity / f)")
    s.set_defaults(func=cmd_synth)

    s = sub.add_parser("train", help="train a joint (binary + continuous) model on synthetic stereo")
    s.add_argument("--out", required=True)
    s.add_argument("--config")
    s.add_argument("--regularization", choices=["2d", "3d"])
    s.add_argument("--steps", type=int)
    s.add_argument("--batch", type=int)
    s.add_argument("--crop", help="HxW, multiples of 96")
    s.add_argument("--lr", type=float)
    s.add_argument("--seed", type=int)
    s.add_argument("--threads", type=int)
    s.add_argument("--workers", type=int)
    s.add_argument("--planes-per-sample", type=int)
    s.add_argument("--continuous-samples", type=int)
    s.add_argument("--full-range-every", type=int)
    s.add_argument("--binary-only-steps", type=int, help="steps of phase 1 (binary BCE only)")
    s.add_argument("--scene-scales", help="comma-separated canvas scales (x crop) to render pairs at, e.g. 1,1.5,2")
    s.add_argument("--uniform-planes", type=float, help="fraction of planes per sample drawn uniformly over the range")
    s.add_argument("--low-contrast", type=float, help="share of surfaces with their texture contrast cut to 5-40 %%")
    s.add_argument("--init-from", help="start from this checkpoint's weights (fresh optimizer and step count)")
    s.add_argument("--warmup-steps", type=int)
    s.add_argument("--stop-at", type=int, help="end at this step (the lr schedule still spans --steps)")
    s.add_argument("--validation-size", help="HxW of the held-out synthetic scenes that pick the checkpoint")
    s.add_argument("--validate-every", type=int)
    s.add_argument("--validation-scenes", type=int)
    s.add_argument("--validation-offset", type=int,
                   help="the selection scenes take held-out seeds from this offset on (default 0: those eval-default renders)")
    s.add_argument("--epe-weight", type=float,
                   help="checkpoint score = decidable binary accuracy - this x EPE px (default 0.002; 0.0002: binary first)")
    s.add_argument("--patience", type=int)
    s.add_argument("--checkpoint-every", type=int)
    s.add_argument("--camera", type=float,
                   help="share of training pairs with real-camera artefacts: vignetting, sub-pixel vertical misalignment, JPEG (default 0)")
    s.add_argument("--boundary-weight", type=float,
                   help="extra binary-BCE weight on pixels near a change of the plane's label (w = 1 + this; default 0: off)")
    s.add_argument("--boundary-radius", type=int, help="half-width in px of that band (default 8)")
    s.add_argument("--served-like", metavar="BUNDLE",
                   help="train the binary head through this bundle's guided filter and select on its served pipeline "
                        "(its left border, guided filter and upscale rule; EPE from the monotone AUC)")
    s.add_argument("--ema-decay", type=float,
                   help="moving average of the weights (e.g. 0.995), validated beside them; the better becomes best.pt (default 0: off)")
    s.add_argument("--max-hours", type=float)
    s.add_argument("--resume", action="store_true")
    s.add_argument("--no-progress", action="store_true")
    s.add_argument("--trunk-precision", choices=["auto", "bf16", "f32"], default="auto",
                   help="autocast of FeatNet/SegNet: bf16 where the CPU has bf16 arithmetic (AMX, AVX512-BF16),"
                        " else f32 (auto; emulated bf16 is ~20x slower)")
    s.set_defaults(func=cmd_train)

    s = sub.add_parser("burst", help="train on a GPU against a wall-clock budget, leaving files that come back (model/gpu-burst.sh)")
    s.add_argument("--out", required=True, help="an empty folder: weights.pt, state pieces + manifest, burst.log, validation.json")
    s.add_argument("--budget-min", type=float, default=8.0, help="wall-clock minutes for everything, writing included (default 8)")
    s.add_argument("--device", default="cuda", choices=["cuda", "cpu"], help="cpu: the dry run")
    s.add_argument("--checkpoint", default=str(Path(__file__).resolve().parents[1] / "checkpoints" / "bi3d-small-synth.pt"),
                   help="the training state to resume (default: model/checkpoints/bi3d-small-synth.pt)")
    s.add_argument("--from-bundle", help="start from this bundle's weights instead (checkpoint-from-bundle; fresh optimizer)")
    s.add_argument("--batch", type=int, default=0, help="pairs per step (default: chosen by timing on the GPU)")
    s.add_argument("--planes", type=int, default=0, help="planes per pair (default: chosen by timing on the GPU)")
    s.add_argument("--crop", type=_size, default=(288, 480), help="training crop HxW, multiples of 96 (default 288x480)")
    s.add_argument("--scene-scales", default="1,1.5,2", help="canvas scales (x crop) the pairs are cut from (default 1,1.5,2)")
    s.add_argument("--workers", type=int, default=0, help="scene workers (default: one per CPU but one)")
    s.add_argument("--lr", type=float, default=2.5e-4, help="peak learning rate (default 2.5e-4, stage 5's)")
    s.add_argument("--lr-final", type=float, default=2.5e-5)
    s.add_argument("--ema-decay", type=float, default=0.995, help="moving average of the weights per step")
    s.add_argument("--checkpoint-every-s", type=float, default=60.0)
    s.add_argument("--log-every-s", type=float, default=10.0)
    s.add_argument("--validation-scenes", type=int, default=24, help="the burst's own held-out scenes (seeds +7000..)")
    s.add_argument("--validation-size", type=_size, default=(384, 576), help="HxW, multiples of 96 (default 384x576)")
    s.add_argument("--no-dev", action="store_true", help="do not monitor the dev pairs")
    s.add_argument("--dev-pairs", help="folder of dev pairs to monitor (default: tests/data)")
    s.add_argument("--max-steps", type=int, default=0, help="stop after this many steps too (0: the budget alone)")
    s.add_argument("--piece-mib", type=float, default=15.0, help="largest piece of the training state (default 15 MiB)")
    s.set_defaults(func=cmd_burst)

    s = sub.add_parser("burst-return", help="verify, export and score what a GPU burst brought back; ship it only if it wins")
    repo = Path(__file__).resolve().parents[2]
    s.add_argument("--from", dest="came_back", required=True, help="the burst's folder as it came back from the GPU machine")
    s.add_argument("--run", help="where to keep it (default runs/burst/<now>-step<N>)")
    s.add_argument("--baseline", default=str(repo / "models" / "bi3d-small-synth"), help="the shipped bundle to beat")
    s.add_argument("--guided-filter", default="", metavar="R,EPS,S", help="default: the baseline's (make passes GUIDED_FILTER)")
    s.add_argument("--upscale", default="", metavar="PIXELS,MAX", help="default: the baseline's (make passes UPSCALE)")
    s.add_argument("--left-border", default="", metavar="PX", help="default: the baseline's (make passes LEFT_BORDER)")
    s.add_argument("--selection-scenes", type=int, default=96, help="the model card's rule: 96 (fewer only for a dry run)")
    s.add_argument("--selection-size", default="384x640", help="the model card's rule: 384x640")
    s.add_argument("--dev-pairs", default=str(repo / "tests" / "data"), help="monitored only ('' for none)")
    s.add_argument("--processes", type=int, default=2, help="processes rendering the selection scenes")
    s.add_argument("--threads", type=int, default=None, help="ONNX Runtime threads")
    s.add_argument("--bundle-out", default=str(repo / "models" / "bi3d-small-synth"), help="what a winning bundle replaces")
    s.add_argument("--checkpoint-out", default=str(repo / "model" / "checkpoints" / "bi3d-small-synth.pt"),
                   help="what a winning training state replaces")
    s.add_argument("--no-ship", action="store_true", help="score and decide, replace nothing")
    s.set_defaults(func=cmd_burst_return)

    s = sub.add_parser("eval", help="evaluate a bundle (and StereoSGBM) on folders of pairs")
    s.add_argument("--bundle", required=True)
    s.add_argument("--pairs", required=True, action="append", help="a folder of pair folders (repeatable)")
    s.add_argument("--json", help="write the results here")
    s.add_argument("--threads", type=int, default=None)
    s.add_argument("--no-sgbm", action="store_true")
    s.add_argument("--write-metrics", action="store_true", help="store the summary in the bundle's manifest")
    s.add_argument("--metrics-key", help="name of this evaluation in manifest metrics (default: folder name)")
    s.set_defaults(func=cmd_eval)

    a = p.parse_args(argv)
    return int(a.func(a))


if __name__ == "__main__":
    sys.exit(main())
