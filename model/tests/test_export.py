"""Each exported graph against PyTorch at a size other than the export example (192x288)."""

from __future__ import annotations

import numpy as np
import onnxruntime as ort
import torch

from bi3d_model.export import BundleSpec, export_bundle
from bi3d_model.serving import (
    FeatNetGraph,
    PairCostGraph,
    RegNet2DGraph,
    RegNet3DGraph,
    SegNetGraph,
    SegRefineGraph,
    matching_cost,
)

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
    assert m["format_version"] == 2
    seg = m["graphs"]["segnet"]
    assert [i["name"] for i in seg["inputs"]] == ["left_features", "right_features", "plane_request", "plane_shift", "pair_cost"]
    assert seg["inputs"][2]["dtype"] == "int64" and seg["inputs"][2]["shape"] == ["P"]
    assert [o["name"] for o in m["graphs"]["featnet"]["outputs"]] == ["left_features", "right_features", "left_guide"]
    cost = m["graphs"]["paircost"]
    assert [i["name"] for i in cost["inputs"]] == ["left_features", "right_features"]
    # the matching cost holds every disparity a plane 0..64 meets at the cue offsets -64..64 columns
    assert [o["name"] for o in cost["outputs"]] == ["pair_cost"] and cost["outputs"][0]["shape"] == ["R", 193, "h", "w"]
    # what it computes, for a server with its own kernel: channel j at disparity d_hi - j
    assert cost["kernel"] == {"op": "cosine_cost", "output": "pair_cost", "d_lo": -64, "d_hi": 128, "eps": 1e-6}
    # SegRefine's kernel entry: its convolutions' weights exactly as the graph holds them
    import onnx
    from onnx import numpy_helper

    refine = m["graphs"]["segrefine"]
    k = refine["kernel"]
    guided = "guided_filter" in m["heads"]["binary"]
    assert (k["op"], k["output"], k["slope"], k["image_channels"]) == ("segrefine", "confidence", 0.1, 3 if guided else 0)
    held = {i.name: numpy_helper.to_array(i) for i in onnx.load(small_bundle / refine["file"]).graph.initializer}
    for name, key in (("conv1", "segrefine.conv1.0.0"), ("classif1", "segrefine.classif1")):
        w = held[f"{key}.weight"]
        assert k[name]["shape"] == list(w.shape)
        assert np.array_equal(np.array(k[name]["weight"], np.float32), w.flatten())
        assert ("bias" in k[name]) == (f"{key}.bias" in held)
    assert k["conv1"]["shape"][1] == 1 + refine["inputs"][1]["shape"][1] - k["image_channels"]
    assert np.array_equal(np.array(k["conv1"]["bias"], np.float32), held["segrefine.conv1.0.0.bias"])
    for t in m["trunks"].values():
        assert t["pair_graph"] == "paircost" and t["pair_inputs"] == ["pair_cost"]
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
    with torch.no_grad():
        cost = PairCostGraph(small_model.segnet, small_model.cfg.max_shift)(want[0], want[1]).numpy()
    got_cost = _session(small_bundle / "paircost.onnx").run(None, {"left_features": got[0], "right_features": got[1]})[0]
    _check("paircost.pair_cost", got_cost, cost)


def test_matching_cost_is_the_cosine_at_every_disparity():
    torch.manual_seed(8)
    lf, rf = torch.randn(2, 6, 3, 64), torch.randn(2, 6, 3, 64)
    d_lo, d_hi = -5, 40
    got = matching_cost(lf, rf, d_lo, d_hi)
    assert got.shape == (2, d_hi - d_lo + 1, 3, 64)
    ln = lf / (lf.norm(dim=1, keepdim=True) + 1e-6)
    rn = rf / (rf.norm(dim=1, keepdim=True) + 1e-6)
    for j in range(d_hi - d_lo + 1):
        d = d_hi - j
        want = torch.zeros(2, 3, 64)
        for x in range(max(0, d), min(64, 64 + d)):
            want[..., x] = (ln[..., x] * rn[..., x - d]).sum(1)
        _check(f"cost d={d}", got[:, j].numpy(), want.numpy(), 1e-5)


def test_segnet_graph_matches_torch_and_reference_canvas(small_bundle, small_model):
    from bi3d_model.bi3d import compute_cost_volume

    torch.manual_seed(4)
    lf, rf = torch.randn(2, 16, 96, 128), torch.randn(2, 16, 96, 128)
    req = torch.tensor([0, 1, 1, 0, 1])
    shift = torch.tensor([0, 3, 64, 17, 40])
    with torch.no_grad():
        # the in-graph shift must equal the reference canvas of each request/plane
        ref = []
        for r, s in zip(req.tolist(), shift.tolist()):
            psv = compute_cost_volume(lf[r : r + 1], rf[r : r + 1], [s], 64)[:, 0]
            ref.append(small_model.segnet(psv)[..., :128].numpy())
        ref = np.concatenate(ref)
        cost = PairCostGraph(small_model.segnet, 64)(lf, rf)
        want = SegNetGraph(small_model.segnet, 64)(lf, rf, req, shift, cost).numpy()
    feeds = {"left_features": lf.numpy(), "right_features": rf.numpy(), "plane_request": req.numpy(), "plane_shift": shift.numpy()}
    got = _session(small_bundle / "segnet.onnx").run(None, {**feeds, "pair_cost": cost.numpy()})[0]
    _check("segnet.logits vs torch", got, want)
    # the cues gathered from the per-pair cost equal SegNet's own per-plane cues on the reference canvas
    _check("segnet.logits vs reference canvas", got, ref)


def _canvas_by_spec(k, lf, rf, cost, req, shift):
    """The canvas as the manifest's plane_sweep_cues entry describes it, written out in numpy (what a
    server's kernel computes from that description alone)."""
    r, c, h, w = lf.shape
    s = k["max_shift"]
    out = np.zeros((len(req), 2 * c + k["local"] + 1 + len(k["groups"]), h, w + s), np.float32)
    for p, (q, sh) in enumerate(zip(req, shift)):
        sh = int(np.clip(sh, 0, s))
        out[p, :c, :, :w] = lf[q]
        out[p, c : 2 * c, :, sh : sh + w] = rf[q]
        cue = lambda o: cost[q, k["d_hi"] - sh + o]  # noqa: E731
        for i, o in enumerate(k["offsets"][: k["local"]]):
            out[p, 2 * c + i, :, :w] = cue(o)
        left, right = out[p, :c], out[p, c : 2 * c]
        out[p, 2 * c + k["local"]] = np.abs(left - right).mean(0) / (np.abs(left).mean(0) + np.abs(right).mean(0) + k["eps"])
        for g, (a, b) in enumerate(k["groups"]):
            out[p, 2 * c + k["local"] + 1 + g, :, :w] = np.max([cue(o) for o in k["offsets"][a:b]], 0)
    return out


def test_segnet_canvas_graph_gives_segnet_logits_from_the_canvas_its_kernel_entry_describes(small_bundle, small_model, tmp_path):
    from bi3d_model.export import read_manifest

    m = read_manifest(small_bundle)
    assert all(t["segnet_canvas"] == "segnet_canvas" for t in m["trunks"].values())
    g = m["graphs"]["segnet_canvas"]
    k = g["kernel"]
    # without a left border the planes' shifts are all in the canvas
    assert [i["name"] for i in g["inputs"]] == ["canvas"] and g["stage"] == "segnet"
    assert g["inputs"][0]["shape"] == ["P", 2 * 16 + k["local"] + 1 + len(k["groups"]), "h", "w_canvas"]
    assert (k["op"], k["output"], k["max_shift"], k["d_lo"], k["d_hi"]) == ("plane_sweep_cues", "canvas", 64, -64, 128)
    # SegNet's weights are held once, in the file both graphs read
    assert g["data"] == m["graphs"]["segnet"]["data"] and (small_bundle / g["data"]["file"]).stat().st_size == g["data"]["bytes"]
    assert g["bytes"] < 100_000 and m["graphs"]["segnet"]["bytes"] < 100_000
    torch.manual_seed(6)
    lf, rf = torch.randn(2, 16, 96, 128), torch.randn(2, 16, 96, 128)
    lf[:, :, :, :7] = 0  # feature vectors of zero (the cues' eps)
    req, shift = np.array([0, 1, 1, 0, 1]), np.array([0, 3, 64, 17, 40])
    with torch.no_grad():
        cost = PairCostGraph(small_model.segnet, 64)(lf, rf).numpy()
    feeds = {"left_features": lf.numpy(), "right_features": rf.numpy(), "plane_request": req, "plane_shift": shift, "pair_cost": cost}
    want = _session(small_bundle / "segnet.onnx").run(None, feeds)[0]
    canvas = _canvas_by_spec(k, lf.numpy(), rf.numpy(), cost, req, shift)
    with torch.no_grad():
        torch_canvas = SegNetGraph(small_model.segnet, 64).canvas(lf, rf, torch.from_numpy(req), torch.from_numpy(shift), torch.from_numpy(cost)).numpy()
    _check("canvas by the kernel entry vs SegNetGraph.canvas", canvas, torch_canvas, 1e-6)
    got = _session(small_bundle / "segnet_canvas.onnx").run(None, {"canvas": canvas})[0]
    _check("segnet_canvas on the described canvas vs segnet", got, want)


def test_add_segnet_canvas_gives_an_older_bundle_the_same_logits_with_its_weights_once(small_bundle, tmp_path):
    import shutil

    from bi3d_model.export import add_segnet_canvas, read_manifest, write_manifest

    old = tmp_path / "old"
    shutil.copytree(small_bundle, old)
    m = read_manifest(old)
    for t in m["trunks"].values():
        del t["segnet_canvas"]
    del m["graphs"]["segnet_canvas"]
    write_manifest(old, m)
    add_segnet_canvas(old)
    m = read_manifest(old)
    assert m["trunks"]["binary"]["segnet_canvas"] == "segnet_canvas"
    assert m["graphs"]["segnet_canvas"]["data"]["file"] == "segnet.weights"
    torch.manual_seed(7)
    lf, rf = torch.randn(1, 16, 32, 96), torch.randn(1, 16, 32, 96)
    req, shift = np.array([0, 0]), np.array([5, 60])
    cost = matching_cost(lf, rf, -64, 128).numpy()
    feeds = {"left_features": lf.numpy(), "right_features": rf.numpy(), "plane_request": req, "plane_shift": shift, "pair_cost": cost}
    want = _session(small_bundle / "segnet.onnx").run(None, feeds)[0]
    _check("segnet after add_segnet_canvas", _session(old / "segnet.onnx").run(None, feeds)[0], want, 0.0)
    canvas = _canvas_by_spec(m["graphs"]["segnet_canvas"]["kernel"], lf.numpy(), rf.numpy(), cost, req, shift)
    _check("its canvas graph", _session(old / "segnet_canvas.onnx").run(None, {"canvas": canvas})[0], want)


def test_upgraded_format1_bundle_serves_the_same_numbers(tmp_path, small_model):
    """A format-1 bundle (cues computed per plane inside SegNet) upgraded to format 2 without its torch
    weights gives the same logits, from the same FeatNet graph plus the per-pair cost graph."""
    from bi3d_model.export import _export, read_manifest, upgrade_bundle, write_manifest
    from bi3d_model.pipeline import Bundle

    old = tmp_path / "v1"
    export_bundle(BundleSpec.from_joint(small_model, "v1", "random", "n/a"), old)
    # make it format 1: no cost graph, SegNet computing its cues per plane
    m = read_manifest(old)
    legacy = _LegacySegNet(small_model.segnet)
    f = torch.randn(2, 16, 64, 96)
    planes = torch.tensor([0, 1, 1]), torch.tensor([0, 5, 64])
    axes = {"left_features": {0: "R", 2: "h", 3: "w"}, "right_features": {0: "R", 2: "h", 3: "w"}, "plane_request": {0: "P"}, "plane_shift": {0: "P"}, "logits": {0: "P", 2: "h", 3: "w"}}
    m["graphs"]["segnet"].update(_export(legacy, (f, f.clone(), *planes), old / "segnet.onnx", ["left_features", "right_features", "plane_request", "plane_shift"], ["logits"], axes))
    for t in m["trunks"].values():
        t.pop("pair_inputs")
        t.pop("pair_graph")
    m["graphs"].pop("paircost")
    (old / "paircost.onnx").unlink()
    m["format_version"] = 1
    write_manifest(old, m)

    new = tmp_path / "v2"
    upgraded = upgrade_bundle(old, new)
    assert upgraded["format_version"] == 2 and upgraded["trunks"]["binary"]["pair_inputs"] == ["pair_cost"]
    assert (new / "paircost.onnx").exists() and upgraded["trunks"]["continuous"]["pair_graph"] == "paircost"
    a, b = Bundle(old), Bundle(new)
    rng = np.random.default_rng(9)
    left = rng.random((200, 300, 3), dtype=np.float32)
    right = np.roll(left, -12, axis=1)
    pa, pb = a.prepare(left, right), b.prepare(left, right)
    fa, fb = a.features("binary", pa), b.features("binary", pb)
    shifts = [0, 4, 17, 64]
    _check("upgraded logits", b.plane_logits("binary", fb, shifts), a.plane_logits("binary", fa, shifts))
    _check("upgraded quantized confidence", b.binary_confidence(pb, [3, 12, 51]), a.binary_confidence(pa, [3, 12, 51]))


class _LegacySegNet(torch.nn.Module):
    """The format-1 SegNet graph: canvas in the graph and every cue recomputed for each plane."""

    def __init__(self, segnet) -> None:
        super().__init__()
        self.segnet = segnet

    def forward(self, left_features, right_features, plane_request, plane_shift):
        from bi3d_model.serving import plane_sweep_canvas

        w = left_features.shape[3]
        return self.segnet(plane_sweep_canvas(left_features, right_features, plane_request, plane_shift, 64))[..., :w]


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
    feeds = {"logits": logits.numpy(), "left_image": img.numpy(), "d_min": d_min.numpy(), "d_step": d_step.numpy()}
    levels = 3 * 9 - 2
    for graph, monotone in (("regnet", True), ("regnet_paper", False)):
        with torch.no_grad():
            want = RegNet2DGraph(small_model.cfg, small_model.disprefine, None, monotone=monotone)(logits, img, d_min, d_step)
        got = _session(small_bundle / f"{graph}.onnx").run(None, feeds)
        # disparity is AUC x levels: compare it in the graph's normalised unit (px / levels)
        _check(f"{graph}.disparity / levels", got[0] / levels, want[0].numpy() / levels)
        _check(f"{graph}.confidence_min", got[1], want[1].numpy())
        _check(f"{graph}.confidence_max", got[2], want[2].numpy())
        assert got[0].min() >= 12 - 0.5 - 1e-4 and got[0].max() <= 12 + levels - 0.5 + 1e-4


def test_running_min_is_the_prefix_minimum_at_any_length():
    from bi3d_model.serving import running_min

    torch.manual_seed(10)
    for n in (1, 2, 5, 16, 65):
        x = torch.randn(2, n, 3, 4)
        assert torch.equal(running_min(x, 65), torch.cummin(x, 1).values), n


def test_continuous_head_reads_the_monotone_curve(small_model):
    """Hand-made logits over planes 0, 3, ..., 24: pixel (0, 0) is "closer" than 0..6 px, "farther" than
    9 px, but "closer" again at 12..24 px (a far surface answered closer). The monotone head puts it at
    ~9 px and does not call it closer than the range; the paper's raw curve does both wrong."""
    n, h, w = 9, 32, 32
    logits = torch.full((1, n, h, w), -8.0)  # everywhere: farther than every plane
    logits[0, :3] = 8.0  # closer than 0, 3, 6 px (and so is the pixel below)
    logits[0, 4:, 0, 0] = 8.0  # pixel (0, 0) only: "closer" again from 12 px on
    img = torch.zeros(1, 3, 3 * h, 3 * w)
    d_min, d_step = torch.tensor([0.0]), torch.tensor([3.0])
    with torch.no_grad():
        disp, cmin, cmax = RegNet2DGraph(small_model.cfg, None, None)(logits, img, d_min, d_step)
        disp_raw, cmin_raw, _ = RegNet2DGraph(small_model.cfg, small_model.disprefine, None, monotone=False)(logits, img, d_min, d_step)
    # the AUC of a step from 1 to 0 between 6 and 9 px is ~7.5 px; both pixels get it
    assert abs(float(disp[0, 0, 0, 0]) - 7.5) < 1.0 and abs(float(disp[0, 0, 20, 20]) - 7.5) < 1.0
    # labels: neither is closer than the range (the curve's end is < 0.5), neither is farther
    assert float(cmin[0, 0, 0, 0]) < 0.5 and float(cmax[0, 0, 0, 0]) >= 0.5
    # the far "closer" answers moved nothing: the pixel reads like its monotone neighbour, while the
    # raw curve's area (7 of 9 planes "closer") would put it past 15 px
    assert abs(float(disp[0, 0, 0, 0]) - float(disp[0, 0, 20, 20])) < 0.5
    assert float(cmin_raw[0, 0, 0, 0]) < 0.5 and disp_raw.shape == disp.shape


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
        want_paper = RegNet3DGraph(tiny3d_model.cfg, tiny3d_model.disprefine, tiny3d_model.regnet3d, monotone=False)(
            logits, img, d_min, d_step, lf
        )
    got = _session(tiny3d_bundle / "regnet.onnx").run(
        None,
        {"logits": logits.numpy(), "left_image": img.numpy(), "d_min": d_min.numpy(), "d_step": d_step.numpy(), "left_features": lf.numpy()},
    )
    levels = 3 * n - 2
    _check("regnet3d.disparity / levels", got[0] / levels, want[0].numpy() / levels)
    _check("regnet3d.confidence_min", got[1], want[1].numpy())
    paper = _session(tiny3d_bundle / "regnet_paper.onnx").run(
        None,
        {"logits": logits.numpy(), "left_image": img.numpy(), "d_min": d_min.numpy(), "d_step": d_step.numpy(), "left_features": lf.numpy()},
    )
    _check("regnet3d_paper.disparity / levels", paper[0] / levels, want_paper[0].numpy() / levels)


def test_a_bundle_gives_back_its_exact_weights_as_a_training_checkpoint(small_bundle, small_model, tmp_path):
    from bi3d_model.export import joint_from_bundle
    from bi3d_model.train import checkpoint_from_bundle, load_joint

    model = joint_from_bundle(small_bundle)
    want = small_model.state_dict()
    assert set(model.state_dict()) == set(want)
    for k, v in model.state_dict().items():
        assert torch.equal(v, want[k]), k
    checkpoint_from_bundle(small_bundle, tmp_path / "ck.pt")
    again, ck = load_joint(tmp_path / "ck.pt")
    assert ck["stages"][0]["from_bundle"] == "test-small" and ck["optimizer"] is None
    assert all(torch.equal(v, want[k]) for k, v in again.state_dict().items())


def test_guided_filter_snaps_a_misplaced_transition_to_the_colour_edge():
    from bi3d_model.refine import GuidedFilter

    h, w, edge = 96, 192, 96
    rng = np.random.default_rng(0)
    img = np.empty((1, 3, h, w), np.float32)
    img[..., :edge] = np.array([0.8, 0.3, 0.2], np.float32)[:, None, None]
    img[..., edge:] = np.array([0.2, 0.4, 0.7], np.float32)[:, None, None]
    img += rng.normal(0, 0.01, img.shape).astype(np.float32)
    # a coarse network's "closer" region spilling 6 px over the background (foreground fattening)
    conf = np.zeros((1, 1, h, w), np.float32)
    conf[..., : edge + 6] = 0.9
    gf = GuidedFilter(12, 1e-3, 4)
    with torch.no_grad():
        out = gf(torch.from_numpy(conf), torch.from_numpy(img)).numpy()
        flat = gf(torch.full((1, 1, h, w), 0.7), torch.from_numpy(img)).numpy()
    closer = out[0, 0] >= 0.5
    assert closer[:, : edge - 1].all() and not closer[:, edge + 1 :].any(), closer[h // 2, edge - 4 : edge + 8]
    assert out.min() >= 0 and out.max() <= 1
    np.testing.assert_allclose(flat, 0.7, atol=1e-3)  # a uniform confidence stays as it is


def test_guided_filter_rejects_a_bad_spec():
    import pytest

    from bi3d_model.refine import GuidedFilter

    assert GuidedFilter.parse("12,0.001,4")["radius"] == 12
    for bad in ("12,0.001", "10,0.001,4", "12,0,4", "a,b,c"):
        with pytest.raises(ValueError):
            GuidedFilter.parse(bad)


def test_bundle_with_guided_filter_matches_torch_and_keeps_it_on_upgrade(small_model, tmp_path):
    from bi3d_model.export import read_manifest, upgrade_bundle
    from bi3d_model.refine import GuidedFilter

    spec = GuidedFilter.parse("12,0.001,4")
    out = tmp_path / "gf"
    export_bundle(BundleSpec.from_joint(small_model, "test-gf", "random", "n/a", guided_filter=spec), out)
    m = read_manifest(out)
    assert m["heads"]["binary"]["guided_filter"] == spec
    assert m["graphs"]["featnet"]["outputs"][2]["shape"] == ["R", 7, "H", "W"]
    torch.manual_seed(7)
    left, right = torch.rand(1, 3, 288, 384) * 2 - 1, torch.rand(1, 3, 288, 384) * 2 - 1
    guide = _session(out / "featnet.onnx").run(None, {"left": left.numpy(), "right": right.numpy()})[2]
    _check("featnet.left_guide image", guide[:, 4:], (left * 0.5 + 0.5).numpy(), 1e-6)
    logits = torch.randn(3, 1, 96, 128) * 4
    req = torch.tensor([0, 0, 0])
    with torch.no_grad():
        want = SegRefineGraph(small_model.segrefine, GuidedFilter.from_spec(spec))(logits, torch.from_numpy(guide), req).numpy()
        plain = SegRefineGraph(small_model.segrefine)(logits, torch.from_numpy(guide[:, :4]), req).numpy()
    got = _session(out / "segrefine.onnx").run(None, {"logits": logits.numpy(), "left_guide": guide, "plane_request": req.numpy()})[0]
    _check("segrefine+guided filter", got, want)
    assert float(np.abs(got - plain).max()) > 0.05  # the filter is in the graph
    kept = upgrade_bundle(out, tmp_path / "kept")
    assert kept["heads"]["binary"]["guided_filter"] == spec
    dropped = upgrade_bundle(out, tmp_path / "dropped", guided_filter=None)
    assert "guided_filter" not in dropped["heads"]["binary"]
    assert dropped["graphs"]["featnet"]["outputs"][2]["shape"] == ["R", 4, "H", "W"]


def test_left_border_fills_each_plane_from_its_first_possible_match_and_survives_upgrade(small_bundle, small_model, tmp_path):
    from bi3d_model.export import read_manifest, upgrade_bundle

    out = tmp_path / "border"
    export_bundle(BundleSpec.from_joint(small_model, "test-border", "random", "n/a", left_border=8), out)
    m = read_manifest(out)
    assert all(t["left_border"] == {"margin": 8} for t in m["trunks"].values())
    seg = m["graphs"]["segnet"]
    assert [i["name"] for i in seg["inputs"]][-2:] == ["pair_cost", "plane_pad_left"]
    assert seg["inputs"][-1]["shape"] == ["P"] and seg["inputs"][-1]["dtype"] == "int64"
    assert seg["outputs"][0]["shape"] == ["P", 1, "h", "w"]
    torch.manual_seed(5)
    lf, rf = torch.randn(2, 16, 96, 128), torch.randn(2, 16, 96, 128)
    req = np.array([0, 1, 1, 0, 1])
    shift = np.array([0, 3, 64, 17, 40])
    pad = np.array([30, 0, 7, 2, 54])
    with torch.no_grad():
        cost = PairCostGraph(small_model.segnet, 64)(lf, rf).numpy()
    feeds = {"left_features": lf.numpy(), "right_features": rf.numpy(), "plane_request": req, "plane_shift": shift, "pair_cost": cost}
    plain = _session(small_bundle / "segnet.onnx").run(None, feeds)[0]
    got = _session(out / "segnet.onnx").run(None, {**feeds, "plane_pad_left": pad})[0]
    # by hand: left of feature column ceil((pad + 3 * shift + 8) / 3), that column, for shift > 0
    want = plain.copy()
    for i, (s, p) in enumerate(zip(shift, pad)):
        first = min(-(-(p + 3 * s + 8) // 3), 127)
        if s > 0:
            want[i, :, :, :first] = plain[i, :, :, first : first + 1]
    _check("segnet with a left border", got, want, 0.0)
    assert np.array_equal(got[0], plain[0])  # shift 0: nothing to fill
    # shift 64, pad 7: columns from ceil((7 + 192 + 8) / 3) = 69 on are the network's
    assert np.array_equal(got[2, ..., 69:], plain[2, ..., 69:]) and not np.array_equal(got[2, ..., :69], plain[2, ..., :69])
    # the canvas graph fills the same border from the canvas
    canvas = _canvas_by_spec(m["graphs"]["segnet_canvas"]["kernel"], lf.numpy(), rf.numpy(), cost, req, shift)
    assert [i["name"] for i in m["graphs"]["segnet_canvas"]["inputs"]] == ["canvas", "plane_shift", "plane_pad_left"]
    from_canvas = _session(out / "segnet_canvas.onnx").run(None, {"canvas": canvas, "plane_shift": shift, "plane_pad_left": pad})[0]
    _check("segnet_canvas with a left border", from_canvas, got)
    kept = upgrade_bundle(out, tmp_path / "kept")
    assert kept["trunks"]["binary"]["left_border"] == {"margin": 8}
    dropped = upgrade_bundle(out, tmp_path / "dropped", left_border=None)
    assert "left_border" not in dropped["trunks"]["binary"]
    assert "plane_pad_left" not in [i["name"] for i in dropped["graphs"]["segnet"]["inputs"]]


def test_upgrade_drops_quantized_graphs_it_would_leave_stale(small_model, tmp_path):
    """int8 graphs were quantized from the old float graphs: an upgrade drops them, says so, and in place
    removes their files (the float graphs it writes again are the ones `bi3d_model quantize` reads)."""
    import shutil

    from bi3d_model.export import read_manifest, upgrade_bundle, write_manifest

    b = tmp_path / "b"
    export_bundle(BundleSpec.from_joint(small_model, "q", "random", "n/a"), b)
    m = read_manifest(b)
    shutil.copy(b / "segnet.onnx", b / "segnet.int8.onnx")
    m["graphs"]["segnet_int8"] = {**m["graphs"]["segnet"], "file": "segnet.int8.onnx", "precision": "int8"}
    m["precisions"] = {"int8": {"graphs": {"segnet": "segnet_int8"}, "calibration": {}}}
    write_manifest(b, m)
    copy = upgrade_bundle(b, tmp_path / "copy")
    assert "precisions" not in copy and "segnet_int8" not in copy["graphs"]
    assert "int8 graphs were dropped" in copy["provenance"]["upgraded"]
    assert (b / "segnet.int8.onnx").exists()  # the source bundle is left as it was
    here = upgrade_bundle(b, b)
    assert "precisions" not in here and not (b / "segnet.int8.onnx").exists()
    assert (b / "segnet.onnx").exists() and "precisions" not in read_manifest(b)
