"""Export the serving graphs as ONNX and write the bundle (`manifest.json` + `*.onnx`).

The manifest is the contract with the Rust server: graph files and their input/output names and shapes,
normalisation, padding, feature stride, max disparity, plane step and range rules of each head, modes,
provenance and metrics. Nothing about a model is known to the server unless it is written here.
"""

from __future__ import annotations

import hashlib
import os
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import onnx
import torch

from .bi3d import Bi3DBinary, Bi3DContinuous, Bi3DJoint, count_parameters
from .config import ModelConfig
from .refine import GuidedFilter
from .summary import macs_per_pixel
from .manifest import FORMAT, FORMAT_VERSION, read_manifest, write_manifest  # noqa: F401 (re-exported)
from .serving import IMAGE_GUIDE_CHANNELS, FeatNetGraph, PairCostGraph, matching_cost, RegNet2DGraph, RegNet3DGraph, SegNetCanvasGraph, SegNetGraph, SegRefineGraph
from .upscale import UpscaleRule

OPSET = 17


@dataclass
class BundleSpec:
    """What goes into a bundle: a binary model and/or a continuous model.

    When both share the same FeatNet and SegNet objects the bundle gets one trunk; otherwise (the public
    checkpoints) each head gets its own trunk and the manifest says so.
    """

    cfg: ModelConfig
    binary: Bi3DBinary | None
    continuous: Bi3DContinuous | None
    name: str
    weights: str
    licence: str
    description: str = ""
    # the binary head's guided filter ({"radius", "eps", "subsample"}, refine.GuidedFilter), or none
    guided_filter: dict[str, Any] | None = None
    # the binary head's rule for upscaling small pairs ({"reference_pixels", "max_factor"},
    # upscale.UpscaleRule), or none
    upscale: dict[str, Any] | None = None
    # SegNet's left border (serving.SegNetGraph): the margin in input pixels, or none
    left_border: int | None = None

    @staticmethod
    def from_joint(
        model: Bi3DJoint, name: str, weights: str, licence: str, description: str = "",
        guided_filter: dict[str, Any] | None = None, upscale: dict[str, Any] | None = None, left_border: int | None = None,
    ) -> "BundleSpec":
        return BundleSpec(
            model.cfg, model.binary_model(), model.continuous_model(), name, weights, licence, description, guided_filter,
            upscale, left_border,
        )

    @property
    def shared_trunk(self) -> bool:
        return (
            self.binary is not None
            and self.continuous is not None
            and self.binary.featnet is self.continuous.featnet
            and self.binary.segnet is self.continuous.segnet
        )


def _io(model: onnx.ModelProto) -> dict[str, list[dict[str, Any]]]:
    def describe(values) -> list[dict[str, Any]]:
        out = []
        for v in values:
            t = v.type.tensor_type
            dims: list[Any] = []
            for d in t.shape.dim:
                dims.append(d.dim_param if d.dim_param else int(d.dim_value))
            out.append({"name": v.name, "dtype": onnx.helper.tensor_dtype_to_np_dtype(t.elem_type).name, "shape": dims})
        return out

    init = {i.name for i in model.graph.initializer}
    return {"inputs": describe([i for i in model.graph.input if i.name not in init]), "outputs": describe(model.graph.output)}


def _export(
    module: torch.nn.Module,
    args: tuple,
    path: Path,
    inputs: list[str],
    outputs: list[str],
    axes: dict,
    fixed: dict[str, dict[int, int]] | None = None,
) -> dict:
    """Export one graph; `fixed` pins output dims the tracer could not prove constant (e.g. a channel of 1)."""
    module.eval()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        with torch.no_grad():
            torch.onnx.export(
                module,
                args,
                str(path),
                input_names=inputs,
                output_names=outputs,
                dynamic_axes=axes,
                opset_version=OPSET,
                do_constant_folding=True,
                dynamo=False,
            )
    model = onnx.load(str(path))
    if fixed:
        for out_value in model.graph.output:
            for axis, value in fixed.get(out_value.name, {}).items():
                out_value.type.tensor_type.shape.dim[axis].dim_value = value
        onnx.save(model, str(path))
    onnx.checker.check_model(model)
    info = _io(model)
    info["file"] = path.name
    info["sha256"] = hashlib.sha256(path.read_bytes()).hexdigest()
    info["bytes"] = path.stat().st_size
    return info


def _export_pair_cost(path: Path, cost: PairCostGraph, c: int, h: int, w: int) -> dict:
    """The per-pair matching cost graph (left_features, right_features) -> pair_cost [R, D, h, w]. The
    server runs it in the FeatNet stage right after FeatNet, once per pair; it is a graph of its own so
    that a provider can run it where it is fastest (OpenVINO's CPU plugin moves these reshapes and
    transposes at half the speed of ONNX Runtime's kernels, so the server keeps it on the latter), and
    its `kernel` entry says what it computes, so a server on host memory computes it with its own
    kernel instead."""
    axes = {"left_features": {0: "R", 2: "h", 3: "w"}, "right_features": {0: "R", 2: "h", 3: "w"}, "pair_cost": {0: "R", 2: "h", 3: "w"}}
    info = _export(
        cost, (torch.randn(2, c, h, w), torch.randn(2, c, h, w)), path, ["left_features", "right_features"], ["pair_cost"], axes,
        fixed={"pair_cost": {1: cost.d_hi - cost.d_lo + 1}},
    )
    info["stage"] = "featnet"
    info["kernel"] = cost.kernel()
    return info


def _export_segnet(graph: SegNetGraph, path: Path, c: int, h: int, w: int) -> dict:
    """Export a SegNet graph (with its `pair_cost` input when it gathers the cues from it, and its
    `plane_pad_left` input when it has a left border)."""
    feats, rfeats = torch.randn(2, c, h, w), torch.randn(2, c, h, w)
    planes = torch.tensor([0, 1, 1], dtype=torch.int64), torch.tensor([0, 5, graph.max_shift], dtype=torch.int64)
    args: tuple = (feats, rfeats, *planes)
    names = ["left_features", "right_features", "plane_request", "plane_shift"]
    if graph.uses_cost:
        with torch.no_grad():
            args = args + (matching_cost(feats, rfeats, graph.d_lo, graph.d_hi),)
        names.append("pair_cost")
    if graph.left_border is not None:
        args = args + (torch.tensor([0, 7, 2], dtype=torch.int64),)
        names.append("plane_pad_left")
    axes = {
        "left_features": {0: "R", 2: "h", 3: "w"},
        "right_features": {0: "R", 2: "h", 3: "w"},
        "plane_request": {0: "P"},
        "plane_shift": {0: "P"},
        "pair_cost": {0: "R", 2: "h", 3: "w"},
        "plane_pad_left": {0: "P"},
        "logits": {0: "P", 2: "h", 3: "w"},
    }
    info = _export(graph, args, path, names, ["logits"], axes, fixed={"logits": {1: 1}})
    info["stage"] = "segnet"
    return info


def _export_segnet_canvas(graph: SegNetGraph, path: Path, c: int, h: int, w: int) -> dict:
    """Export the U-Net of a SegNet graph with matching cues on the canvas a server builds
    (`SegNetCanvasGraph`), with the `kernel` entry that says what that canvas holds."""
    feats, rfeats = torch.randn(2, c, h, w), torch.randn(2, c, h, w)
    req, shift = torch.tensor([0, 1, 1], dtype=torch.int64), torch.tensor([0, 5, graph.max_shift], dtype=torch.int64)
    with torch.no_grad():
        canvas = graph.canvas(feats, rfeats, req, shift, matching_cost(feats, rfeats, graph.d_lo, graph.d_hi))
    args: tuple = (canvas, shift)
    names = ["canvas", "plane_shift"]
    if graph.left_border is not None:
        args = args + (torch.tensor([0, 7, 2], dtype=torch.int64),)
        names.append("plane_pad_left")
    axes = {
        "canvas": {0: "P", 2: "h", 3: "w_canvas"},
        "plane_shift": {0: "P"},
        "plane_pad_left": {0: "P"},
        "logits": {0: "P", 2: "h", 3: "w"},
    }
    info = _export(SegNetCanvasGraph(graph), args, path, names, ["logits"], axes, fixed={"logits": {1: 1}})
    info["stage"] = "segnet"
    info["kernel"] = graph.canvas_kernel()
    return info


def share_weights(bundle_dir: str | os.PathLike, names: list[str], weights: str) -> None:
    """The graphs `names` of a bundle with their large tensors in one external-data file `weights`
    beside them (ONNX external data, which ONNX Runtime reads relative to the graph's file): the first
    graph's tensors are written there, and a later graph's tensor with the same bytes points at the
    same place (SegNet and its canvas graph hold the same weights; the bundle carries them once). Each
    graph's manifest entry gets `sha256`/`bytes` of its file again and `data`: {file, sha256, bytes}."""
    import onnx
    from onnx import numpy_helper
    from onnx.external_data_helper import set_external_data

    d = Path(bundle_dir)
    m = read_manifest(d)
    models = [onnx.load(str(d / m["graphs"][n]["file"])) for n in names]  # external data loaded too
    blob = bytearray()
    at: dict[bytes, tuple[int, int]] = {}
    for model in models:
        for t in model.graph.initializer:
            raw = numpy_helper.to_array(t).tobytes()
            if len(raw) < 1024:
                continue
            key = hashlib.sha256(raw).digest()
            if key not in at:
                blob += b"\0" * (-len(blob) % 64)  # aligned, as onnx's own writer aligns
                at[key] = (len(blob), len(raw))
                blob += raw
            offset, length = at[key]
            t.raw_data = raw
            for field in ("float_data", "int32_data", "int64_data", "double_data"):
                t.ClearField(field)
            set_external_data(t, weights, offset=offset, length=length)
            t.data_location = onnx.TensorProto.EXTERNAL
            t.ClearField("raw_data")
    (d / weights).write_bytes(bytes(blob))
    data = {"file": weights, "sha256": hashlib.sha256(blob).hexdigest(), "bytes": len(blob)}
    for n, model in zip(names, models):
        path = d / m["graphs"][n]["file"]
        onnx.save_model(model, str(path))
        onnx.checker.check_model(str(path))
        m["graphs"][n].update(sha256=hashlib.sha256(path.read_bytes()).hexdigest(), bytes=path.stat().st_size, data=data)
    write_manifest(d, m)


def served_segnet(model: Bi3DJoint, manifest: dict[str, Any]) -> SegNetGraph:
    """The SegNet graph a bundle serves, on `model`'s SegNet (`joint_from_bundle`): its max shift,
    feature stride and the manifest's left border."""
    cfg = model.cfg
    return SegNetGraph(model.segnet, cfg.max_shift, serving_additions(manifest)["left_border"], cfg.feature_stride)


def add_segnet_canvas(bundle_dir: str | os.PathLike) -> dict[str, Any]:
    """Gives a bundle whose SegNet gathers matching cues from the pair's cost the canvas graph
    (`segnet_canvas.onnx`, `trunks.*.segnet_canvas`) from the weights it already holds
    (`joint_from_bundle`); the other graphs stay as they are. Returns the graph's manifest entry."""
    d = Path(bundle_dir)
    m = read_manifest(d)
    model = joint_from_bundle(d)
    cfg = model.cfg
    seg = {t["segnet"] for t in m["trunks"].values()}
    if len(seg) != 1:
        raise ValueError("the trunks run different SegNets; add_segnet_canvas handles one shared SegNet")
    graph = served_segnet(model, m)
    if not graph.uses_cost:
        raise ValueError("this bundle's SegNet computes no matching cues from a pair cost: it has no canvas to build")
    hh, ww = _example(cfg)
    s = cfg.feature_stride
    name = "segnet_canvas"
    info = _export_segnet_canvas(graph, d / f"{name}.onnx", cfg.feat_channels, hh // s, ww // s)
    m["graphs"][name] = info
    for t in m["trunks"].values():
        t["segnet_canvas"] = name
    write_manifest(d, m)
    share_weights(d, [next(iter(seg)), name], "segnet.weights")
    return read_manifest(d)["graphs"][name]


def _example(cfg: ModelConfig) -> tuple[int, int]:
    """Smallest legal image size: export traces here and tests check other sizes."""
    m = cfg.min_input_size
    return m, m + cfg.pad_multiple


def export_bundle(spec: BundleSpec, out_dir: str | os.PathLike, seed_note: str | None = None) -> dict[str, Any]:
    cfg = spec.cfg
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    for old in [*out.glob("*.onnx"), *out.glob("*.weights")]:
        old.unlink()
    hh, ww = _example(cfg)
    s = cfg.feature_stride
    h, w = hh // s, ww // s
    c = cfg.feat_channels
    img = torch.randn(1, 3, hh, ww)
    graphs: dict[str, dict] = {}
    trunks: dict[str, dict[str, Any]] = {}
    trunk_pair: dict[str, list[str]] = {}
    shared = spec.shared_trunk
    gf = GuidedFilter.from_spec(spec.guided_filter) if spec.guided_filter and spec.binary is not None else None

    def trunk(kind: str, featnet, featnethr, segnet) -> None:
        suffix = "" if shared else f"_{kind}"
        fname, sname = f"featnet{suffix}", f"segnet{suffix}"
        if fname not in graphs:
            outs = ["left_features", "right_features"] + (["left_guide"] if featnethr is not None else [])
            axes = {
                "left": {0: "R", 2: "H", 3: "W"},
                "right": {0: "R", 2: "H", 3: "W"},
                "left_features": {0: "R", 2: "h", 3: "w"},
                "right_features": {0: "R", 2: "h", 3: "w"},
                "left_guide": {0: "R", 2: "H", 3: "W"},
            }
            graphs[fname] = _export(
                FeatNetGraph(featnet, featnethr, image_guide=gf is not None and featnethr is not None), (img, img.clone()), out / f"{fname}.onnx", ["left", "right"], outs, axes
            )
            graphs[fname]["stage"] = "featnet"
            seg_graph = SegNetGraph(segnet, cfg.max_shift, spec.left_border, s)
            pair = ["pair_cost"] if seg_graph.uses_cost else []
            if pair:
                pname = f"paircost{suffix}"
                graphs[pname] = _export_pair_cost(out / f"{pname}.onnx", PairCostGraph(segnet, cfg.max_shift), c, h, w)
            graphs[sname] = _export_segnet(seg_graph, out / f"{sname}.onnx", c, h, w)
            if pair:
                graphs[f"segnet_canvas{suffix}"] = _export_segnet_canvas(seg_graph, out / f"segnet_canvas{suffix}.onnx", c, h, w)
            trunk_pair[fname] = pair
        trunks[kind] = {"featnet": fname, "segnet": sname}
        if trunk_pair[fname]:
            # the same logits from a canvas the server builds (its kernel entry says what it holds)
            trunks[kind]["segnet_canvas"] = f"segnet_canvas{suffix}"
        if trunk_pair[fname]:
            # the per-pair graph run after FeatNet, and its outputs SegNet takes (bundle format 2)
            trunks[kind]["pair_graph"] = f"paircost{suffix}"
            trunks[kind]["pair_inputs"] = trunk_pair[fname]
        if spec.left_border is not None:
            # SegNet takes plane_pad_left and fills each plane's columns left of its first possible
            # match (+ margin px) from that column (serving.SegNetGraph)
            trunks[kind]["left_border"] = {"margin": spec.left_border}

    heads: dict[str, dict[str, Any]] = {}
    modes: list[str] = []
    if spec.binary is not None:
        b = spec.binary
        trunk("binary", b.featnet, b.featnethr, b.segnet)
        axes = {
            "logits": {0: "P", 2: "h", 3: "w"},
            "left_guide": {0: "R", 2: "H", 3: "W"},
            "plane_request": {0: "P"},
            "confidence": {0: "P", 2: "H", 3: "W"},
        }
        refine = SegRefineGraph(b.refinenet, gf)
        graphs["segrefine"] = _export(
            refine,
            (torch.randn(3, 1, h, w), torch.randn(2, cfg.guide_channels + (IMAGE_GUIDE_CHANNELS if gf else 0), hh, ww), torch.tensor([0, 1, 1])),
            out / "segrefine.onnx",
            ["logits", "left_guide", "plane_request"],
            ["confidence"],
            axes,
            fixed={"confidence": {1: 1}},
        )
        graphs["segrefine"]["stage"] = "segrefine"
        # what it computes, for a server that runs it with its own kernel
        graphs["segrefine"]["kernel"] = refine.kernel()
        heads["binary"] = {
            "trunk": "binary",
            "graph": "segrefine",
            "plane_step": s,
            "min_disparity": 0,
            "max_disparity": cfg.max_disparity,
            "output": "confidence of 'closer than the plane' at full padded resolution",
        }
        if gf is not None:
            # in the graph: the guide's last 3 channels are the left image's colour
            heads["binary"]["guided_filter"] = gf.spec()
        if spec.upscale:
            heads["binary"]["upscale"] = UpscaleRule.from_spec(spec.upscale).spec()
        modes += ["binary", "quantized"]
    if spec.continuous is not None:
        m = spec.continuous
        featnethr = None
        if shared and spec.binary is not None:
            featnethr = spec.binary.featnethr
        trunk("continuous", m.featnet, featnethr, m.segnet)
        three_d = m.regularization == "3d"
        n = cfg.regnet_plane_multiple + 1 if three_d else 5
        args: tuple = (torch.randn(1, n, h, w), img, torch.tensor([6.0]), torch.tensor([float(s)]))
        names = ["logits", "left_image", "d_min", "d_step"]
        axes = {
            "logits": {0: "R", 1: "N", 2: "h", 3: "w"},
            "left_image": {0: "R", 2: "H", 3: "W"},
            "d_min": {0: "R"},
            "d_step": {0: "R"},
            "left_features": {0: "R", 2: "h", 3: "w"},
            "disparity": {0: "R", 2: "H", 3: "W"},
            "confidence_min": {0: "R", 2: "H", 3: "W"},
            "confidence_max": {0: "R", 2: "H", 3: "W"},
        }
        if three_d:
            args = args + (torch.randn(1, c, h, w),)
            names.append("left_features")
        # the default head (monotone curve, its AUC) and the paper's (raw curve, AUC + DispRefine)
        for gname, monotone in (("regnet", True), ("regnet_paper", False)):
            cls = RegNet3DGraph if three_d else RegNet2DGraph
            graph = cls(cfg, m.refinenet, m.refinenet3d if three_d else None, monotone=monotone)
            graphs[gname] = _export(
                graph,
                args,
                out / f"{gname}.onnx",
                names,
                ["disparity", "confidence_min", "confidence_max"],
                axes,
                fixed={k: {1: 1} for k in ("disparity", "confidence_min", "confidence_max")},
            )
            graphs[gname]["stage"] = "regnet"
        step_multiple = cfg.regnet_plane_multiple * s if three_d else s
        heads["continuous"] = {
            "trunk": "continuous",
            "graph": "regnet",
            # cdf=paper: the paper's head on the raw confidences, for comparison
            "paper_graph": "regnet_paper",
            "regularization": m.regularization,
            "plane_step": s,
            # (d_max - d_min) must be a multiple of this; RegNet3D halves the plane axis 4 times.
            "range_multiple": step_multiple,
            # the graph takes d_step: planes may also be spaced at multiples of plane_step (adaptive depth
            # keeps its plane budget over a wider range that way); trained at plane_step
            "coarser_steps": not three_d,
            "min_disparity": 0,
            "max_disparity": cfg.max_disparity,
            "output": "disparity px: area under the monotone plane-confidence curve, in [d_min - 0.5, d_max + 0.5]; "
            "paper_graph: AUC of the raw curve + DispRefine",
        }
        modes += ["selective", "full"]

    params: dict[str, int] = {}
    if spec.binary is not None:
        params["binary"] = count_parameters(spec.binary)
    if spec.continuous is not None:
        params["continuous"] = count_parameters(spec.continuous)

    manifest: dict[str, Any] = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "name": spec.name,
        "description": spec.description,
        "opset": OPSET,
        "input": {
            "color": "RGB",
            "layout": "NCHW",
            "dtype": "float32",
            "scale": "divide by the pixel type's maximum (255 or 65535)",
            "mean": [0.5, 0.5, 0.5],
            "std": [0.5, 0.5, 0.5],
            "pad": {
                "multiple": cfg.pad_multiple,
                "side": "top_left",
                "value": 0.0,
                "min_height": cfg.min_input_size,
                "min_width": cfg.min_input_size,
            },
        },
        "feature_stride": s,
        "feature_channels": c,
        "max_disparity": cfg.max_disparity,
        "max_shift": cfg.max_shift,
        "shared_trunk": shared,
        "graphs": graphs,
        "trunks": trunks,
        "heads": heads,
        "modes": modes,
        "architecture": {"config": cfg.to_dict(), "parameters": params, "macs": macs_per_pixel(cfg)},
        "provenance": {
            "config": cfg.name,
            "weights": spec.weights,
            "licence": spec.licence,
            "exporter": f"torch {torch.__version__} torch.onnx (TorchScript), opset {OPSET}",
        },
        "metrics": {},
    }
    if seed_note:
        manifest["provenance"]["seed"] = seed_note
    write_manifest(out, manifest)
    for t in {(t["segnet"], t["segnet_canvas"]) for t in trunks.values() if "segnet_canvas" in t}:
        share_weights(out, list(t), f"{t[0]}.weights")  # SegNet's weights once for both graphs
    return read_manifest(out)


def joint_from_bundle(bundle_dir: str | os.PathLike) -> Bi3DJoint:
    """The PyTorch model of a shared-trunk bundle, from its graphs' initializers: the networks have no
    batch norm, so every parameter is exported under its module name as it is (`featnet.*`,
    `featnethr.*`, `segnet.*`, `segrefine.*`, `disprefine.*`, `regnet3d.*`). Strict: a missing or
    extra tensor is an error. For re-exporting a bundle whose checkpoint is not at hand, and for
    starting a training run from a shipped model."""
    from onnx import numpy_helper

    d = Path(bundle_dir)
    m = read_manifest(d)
    if not m.get("shared_trunk"):
        raise ValueError(f"{d}: only shared-trunk bundles hold one joint model")
    cfg = ModelConfig.from_dict(m["architecture"]["config"])
    model = Bi3DJoint(cfg, m["heads"]["continuous"].get("regularization") or "2d")
    wanted = set(model.state_dict())
    state: dict[str, torch.Tensor] = {}
    for g in m["graphs"].values():
        if "precision" in g:  # a quantized stand-in (bi3d_model.quantize): the float graph has the weights
            continue
        for init in onnx.load(str(d / g["file"])).graph.initializer:
            if init.name in wanted:
                state[init.name] = torch.from_numpy(numpy_helper.to_array(init).copy())
    model.load_state_dict(state, strict=True)
    return model.eval()


def serving_additions(manifest: dict[str, Any]) -> dict[str, Any]:
    """What a bundle adds to its network's weights when it serves, as `BundleSpec` takes them: the binary
    head's guided filter and upscale rule, SegNet's left-border margin (None where the bundle has none)."""
    binary = manifest.get("heads", {}).get("binary", {})
    return {
        "guided_filter": binary.get("guided_filter"),
        "upscale": binary.get("upscale"),
        "left_border": next((t["left_border"]["margin"] for t in manifest.get("trunks", {}).values() if "left_border" in t), None),
    }


def graph_files(g: dict[str, Any]) -> list[str]:
    """A manifest graph entry's files: the graph, and its external weights where it has them."""
    return [f for f in (g["file"], g.get("data", {}).get("file")) if f]


def stale_precisions(manifest: dict[str, Any]) -> list[str]:
    """The precisions `upgrade_bundle` drops from a bundle with this manifest: all of them, as their
    graphs were quantized from the float graphs it exports again."""
    return sorted(manifest.get("precisions", {}))


def dropped_note(dropped: list[str]) -> str:
    """What `upgrade_bundle` says of the precisions it dropped (provenance, and the command's stderr)."""
    return f"the {', '.join(dropped)} graphs were dropped (made from the old float graphs): bi3d_model quantize makes them again"


def upgrade_bundle(
    src: str | os.PathLike, out_dir: str | os.PathLike, guided_filter: dict[str, Any] | None | str = "keep",
    upscale: dict[str, Any] | None | str = "keep", left_border: int | None | str = "keep",
) -> dict[str, Any]:
    """A bundle exported by an older version of this package -> the current format and graphs, with the
    same weights (`joint_from_bundle`): the per-pair matching cost, the monotone continuous head and
    its paper variant. Name, description, provenance and measured metrics carry over; outputs of the
    graphs that did not change equal the old bundle's within float rounding (tests/test_export.py).
    `guided_filter`: the binary head's filter; "keep" (default) keeps the old bundle's, None drops it.
    `upscale`: the binary head's upscale rule, and `left_border`: SegNet's left-border margin, the same way."""
    src, out = Path(src), Path(out_dir)
    old = read_manifest(src)
    model = joint_from_bundle(src)
    prov = old.get("provenance", {})
    kept = serving_additions(old)
    if guided_filter == "keep":
        guided_filter = kept["guided_filter"]
    if upscale == "keep":
        upscale = kept["upscale"]
    if left_border == "keep":
        left_border = kept["left_border"]
    spec = BundleSpec.from_joint(
        model, old["name"], prov.get("weights", "unknown"), prov.get("licence", "unknown"), old.get("description", ""),
        guided_filter, upscale, left_border,
    )
    m = export_bundle(spec, out, seed_note=prov.get("seed"))
    m["provenance"] = {**prov, "exporter": m["provenance"]["exporter"]}
    m["provenance"]["upgraded"] = (
        f"format {old['format_version']} -> {FORMAT_VERSION} by bi3d_model upgrade (torch {torch.__version__}), same weights"
        + (f", binary head's guided filter {guided_filter['radius']},{guided_filter['eps']},{guided_filter['subsample']}" if guided_filter else "")
        + (f", SegNet left border {left_border} px" if left_border is not None else "")
    )
    m["metrics"] = old.get("metrics", {})
    if "aggregated" in old.get("heads", {}):
        m["heads"]["aggregated"] = old["heads"]["aggregated"]
    dropped = stale_precisions(old)
    if dropped:
        m["provenance"]["upgraded"] += "; " + dropped_note(dropped)
        if out.resolve() == src.resolve():
            used = {f for g in m["graphs"].values() for f in graph_files(g)}
            for g in old["graphs"].values():
                for f in graph_files(g):
                    if f not in used:
                        (out / f).unlink(missing_ok=True)
    write_manifest(out, m)
    return m


def set_aggregated(bundle_dir: str | os.PathLike, params: dict[str, Any] | None, default_modes: list[str],
                   chosen: str = "") -> dict[str, Any]:
    """Gives a bundle the aggregated head (`heads.aggregated`: semi-global aggregation over the binary
    head's confidences, `head=sgm`) with `params` (an `aggregate.SgmParams` spec), read by default in
    `default_modes` (quantized; selective with full); None removes it. Only the manifest changes."""
    from .aggregate import SgmParams

    m = read_manifest(bundle_dir)
    if params is None:
        m["heads"].pop("aggregated", None)
    else:
        if "binary" not in m["heads"]:
            raise ValueError("the aggregated head reads the binary head's confidences: this bundle has none")
        sp = SgmParams.from_manifest(params)
        sp.check()
        bad = [d for d in default_modes if d not in ("quantized", "selective", "full")]
        if bad or (("selective" in default_modes) != ("full" in default_modes)):
            raise ValueError(f"default modes are quantized, and selective with full; got {default_modes}")
        m["heads"]["aggregated"] = {**sp.spec(), "default_modes": list(default_modes),
                                    **({"chosen": chosen} if chosen else {})}
    write_manifest(bundle_dir, m)
    return m
