"""bi3d_model quantize: the int8 SegNet and FeatNet it writes, what the manifest says of them, and that they run."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np

from bi3d_model.manifest import read_manifest
from bi3d_model.pipeline import Bundle
from bi3d_model.quantize import INT8_CANVAS_GRAPH, INT8_FEATNET_GRAPH, INT8_GRAPH, quantize_bundle
from bi3d_model.synth import SceneGenerator

SHIPPED = Path(__file__).resolve().parents[2] / "models" / "bi3d-small-synth"


def test_quantize_writes_a_guarded_int8_segnet(tmp_path):
    b = tmp_path / "b"
    shutil.copytree(SHIPPED, b)
    entry = quantize_bundle(b, scenes=2, height=96, width=192, planes=2)
    m = read_manifest(b)
    seg = m["trunks"]["binary"]["segnet"]
    assert entry["graphs"] == {seg: INT8_GRAPH, "segnet_canvas": INT8_CANVAS_GRAPH, "featnet": INT8_FEATNET_GRAPH}
    assert m["precisions"]["int8"] == entry
    g, f = m["graphs"][INT8_GRAPH], m["graphs"][seg]
    assert (b / g["file"]).is_file() and g["bytes"] == (b / g["file"]).stat().st_size
    assert [i["name"] for i in g["inputs"]] == [i["name"] for i in f["inputs"]] and g["outputs"] == f["outputs"]
    # generated scenes only, and the two cue-reading and the two logit-writing convolutions float
    assert "generated scenes only" in entry["calibration"]["data"]
    assert entry["calibration"]["kept_float"] == [
        "/conv1/conv1.0/Conv", "/conv1_1/conv1_1.0/Conv", "/deconv1_1/deconv1_1.0/Conv", "/last_conv/Conv"
    ]
    assert entry["calibration"]["quantized_ops"] == 17 and "MinMax" in entry["calibration"]["activations"]
    # FeatNet: the image-reading, feature-writing and guide convolutions float, the middle int8
    fe = entry["calibration"]["featnet"]
    assert fe["quantized_ops"] == 6 and len(fe["kept_float"]) == 7
    assert fe["kept_float"][:3] == [f"/featnet/firstconv/firstconv.{i}/firstconv.{i}.0/Conv" for i in range(3)]
    assert "/featnet/lastconv/lastconv.1/Conv" in fe["kept_float"]
    assert all(c.startswith("/featnethr/") for c in fe["kept_float"][4:])
    gf, ff = m["graphs"][INT8_FEATNET_GRAPH], m["graphs"]["featnet"]
    assert gf["file"] == "featnet.int8.onnx" and gf["inputs"] == ff["inputs"] and gf["outputs"] == ff["outputs"]
    # the int8 graph is smaller and answers close to the float one on a held-out scene
    size = lambda g: g["bytes"] + g.get("data", {}).get("bytes", 0)  # noqa: E731
    assert size(g) < size(f) / 2
    # the canvas graph's stand-in: the same tensors and canvas kernel, its int8 weights shared
    c, fc = m["graphs"][INT8_CANVAS_GRAPH], m["graphs"]["segnet_canvas"]
    assert c["inputs"] == fc["inputs"] and c["outputs"] == fc["outputs"] and c["kernel"] == fc["kernel"]
    assert c["data"]["file"] == g["data"]["file"] == "segnet.int8.weights" and c["bytes"] < 200_000
    s = SceneGenerator(96, 192, 192).sample(1_000_000_123)
    l, r = s["left"].astype(np.float32), s["right"].astype(np.float32)
    f32, i8 = Bundle(b, threads=2), Bundle(b, threads=2, precision="int8")
    assert i8.manifest["trunks"]["binary"]["segnet"] == INT8_GRAPH
    assert i8.manifest["trunks"]["binary"]["featnet"] == INT8_FEATNET_GRAPH
    planes = [6, 24, 48]
    a = f32.binary_confidence(f32.prepare(l, r), planes) >= 0.5
    c = i8.binary_confidence(i8.prepare(l, r), planes) >= 0.5
    assert (a == c).mean() >= 0.98
    # quantize --segnet-only leaves FeatNet float
    entry = quantize_bundle(b, scenes=2, height=96, width=192, planes=2, featnet=False)
    assert "featnet" not in entry["graphs"] and "featnet" not in entry["calibration"]
    assert INT8_FEATNET_GRAPH not in read_manifest(b)["graphs"] and not (b / "featnet.int8.onnx").exists()


def test_a_quantized_bundle_still_gives_back_its_float_weights():
    from bi3d_model.export import joint_from_bundle

    # the shipped bundle carries the int8 SegNet; its float weights come from the float graphs only
    assert "segnet_int8" in read_manifest(SHIPPED)["graphs"]
    joint_from_bundle(SHIPPED)  # strict: a missing or extra tensor raises
