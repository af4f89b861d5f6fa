"""Each exported graph against PyTorch at a size other than the export example (192x288)."""

from __future__ import annotations

import numpy as np
import onnxruntime as ort
import torch

from bi3d_model.serving import FeatNetGraph, RegNet2DGraph, RegNet3DGraph, SegNetGraph, SegRefineGraph

TOL = 1e-4


def _session(path):
    return ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])


def _check(name, got, want, tol=TOL):
    diff = float(np.abs(got - want).max())
    print(f"{name}: max abs diff {diff:.3g}")
    assert diff <= tol, f"{name}: max abs diff {diff} > {tol}"


def test_manifest_describes_graphs(small_bundle):
    from bi3d_model.export import read_manifest

    m = read_manifest(small_bundle)
    assert m["shared_trunk"] is True
    assert m["modes"] == ["binary", "quantized", "selective", "full"]
    assert m["input"]["pad"]["multiple"] == 96
    assert m["feature_stride"] == 3 and m["max_disparity"] == 192
    seg = m["graphs"]["segnet"]
    assert [i["name"] for i in seg["inputs"]] == ["left_features", "right_features", "plane_request", "plane_shift"]
    assert seg["inputs"][2]["dtype"] == "int64" and seg["inputs"][2]["shape"] == ["P"]
    assert [o["name"] for o in m["graphs"]["featnet"]["outputs"]] == ["left_features", "right_features", "left_guide"]
    assert m["graphs"]["regnet"]["outputs"][0]["shape"] == ["R", 1, "H", "W"]
    for g in m["graphs"].values():
        assert (small_bundle / g["file"]).exists()
    assert m["heads"]["continuous"]["range_multiple"] == 3


def test_featnet_graph_matches_torch(small_bundle, small_model):
    torch.manual_seed(3)
    left, right = torch.randn(2, 3, 288, 384), torch.randn(2, 3, 288, 384)
    want = FeatNetGraph(small_model.featnet, small_model.featnethr)(left, right)
    got = _session(small_bundle / "featnet.onnx").run(None, {"left": left.numpy(), "right": right.numpy()})
    for n, g, w in zip(("left_features", "right_features", "left_guide"), got, want):
        _check(f"featnet.{n}", g, w.detach().numpy())


def test_segnet_graph_matches_torch_and_reference_canvas(small_bundle, small_model):
    from bi3d_model.bi3d import compute_cost_volume

    torch.manual_seed(4)
    lf, rf = torch.randn(2, 16, 96, 128), torch.randn(2, 16, 96, 128)
    req = torch.tensor([0, 1, 1, 0, 1])
    shift = torch.tensor([0, 3, 64, 17, 40])
    with torch.no_grad():
        want = SegNetGraph(small_model.segnet, 64)(lf, rf, req, shift).numpy()
        # the in-graph shift must equal the reference canvas of each request/plane
        ref = []
        for r, s in zip(req.tolist(), shift.tolist()):
            psv = compute_cost_volume(lf[r : r + 1], rf[r : r + 1], [s], 64)[:, 0]
            ref.append(small_model.segnet(psv)[..., :128].numpy())
        ref = np.concatenate(ref)
    got = _session(small_bundle / "segnet.onnx").run(
        None, {"left_features": lf.numpy(), "right_features": rf.numpy(), "plane_request": req.numpy(), "plane_shift": shift.numpy()}
    )[0]
    _check("segnet.logits vs torch", got, want)
    _check("segnet.logits vs reference canvas", got, ref)


def test_segrefine_graph_matches_torch(small_bundle, small_model):
    torch.manual_seed(5)
    logits = torch.randn(3, 1, 96, 128)
    guide = torch.randn(2, 4, 288, 384)
    req = torch.tensor([1, 0, 1])
    with torch.no_grad():
        want = SegRefineGraph(small_model.segrefine)(logits, guide, req).numpy()
    got = _session(small_bundle / "segrefine.onnx").run(
        None, {"logits": logits.numpy(), "left_guide": guide.numpy(), "plane_request": req.numpy()}
    )[0]
    _check("segrefine.confidence", got, want)


def test_regnet2d_graph_matches_torch(small_bundle, small_model):
    torch.manual_seed(6)
    logits = torch.randn(1, 9, 96, 128) * 3
    img = torch.rand(1, 3, 288, 384) * 2 - 1
    d_min = torch.tensor([12.0])
    d_step = torch.tensor([3.0])
    with torch.no_grad():
        want = RegNet2DGraph(small_model.cfg, small_model.disprefine, None)(logits, img, d_min, d_step)
    got = _session(small_bundle / "regnet.onnx").run(
        None, {"logits": logits.numpy(), "left_image": img.numpy(), "d_min": d_min.numpy(), "d_step": d_step.numpy()}
    )
    levels = 3 * 9 - 2
    # disparity is AUC x levels: compare it in the graph's normalised unit (px / levels)
    _check("regnet.disparity / levels", got[0] / levels, want[0].numpy() / levels)
    _check("regnet.confidence_min", got[1], want[1].numpy())
    _check("regnet.confidence_max", got[2], want[2].numpy())
    assert got[0].min() >= 12 - 0.5 - 1e-4 and got[0].max() <= 12 + levels - 0.5 + 1e-4


def test_regnet3d_graph_matches_torch(tiny3d_bundle, tiny3d_model):
    torch.manual_seed(7)
    n = 17
    logits = torch.randn(1, n, 64, 96) * 3
    img = torch.rand(1, 3, 192, 288) * 2 - 1
    lf = torch.randn(1, 8, 64, 96)
    d_min = torch.tensor([0.0])
    d_step = torch.tensor([3.0])
    with torch.no_grad():
        want = RegNet3DGraph(tiny3d_model.cfg, tiny3d_model.disprefine, tiny3d_model.regnet3d)(logits, img, d_min, d_step, lf)
    got = _session(tiny3d_bundle / "regnet.onnx").run(
        None,
        {"logits": logits.numpy(), "left_image": img.numpy(), "d_min": d_min.numpy(), "d_step": d_step.numpy(), "left_features": lf.numpy()},
    )
    levels = 3 * n - 2
    _check("regnet3d.disparity / levels", got[0] / levels, want[0].numpy() / levels)
    _check("regnet3d.confidence_min", got[1], want[1].numpy())
