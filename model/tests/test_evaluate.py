"""Evaluation metrics on a prediction equal to the ground truth and on known perturbations."""

from __future__ import annotations

import numpy as np

from bi3d_model.evaluate import binary_accuracy, disparity_metrics, fill_invalid, miou, true_levels


def _gt():
    rng = np.random.default_rng(0)
    gt = rng.uniform(1, 150, (60, 80)).astype(np.float32)
    gt[:5] = np.nan
    return gt


def test_perfect_prediction():
    gt = _gt()
    m = disparity_metrics(gt.copy(), gt, 192)
    assert m == {"epe": 0.0, "bad1": 0.0, "bad2": 0.0, "bad3": 0.0, "d1": 0.0}
    assert binary_accuracy(gt > 30, gt, 30) == 1.0
    planes = [48, 96, 144]
    assert miou(true_levels(gt, planes), gt, planes) == 1.0


def test_known_perturbations():
    gt = _gt()
    m = disparity_metrics(gt + 2.5, gt, 192)
    assert abs(m["epe"] - 2.5) < 1e-4
    assert m["bad1"] == 100.0 and m["bad2"] == 100.0 and m["bad3"] == 0.0
    valid = np.isfinite(gt)
    m = disparity_metrics(gt + 4.0, gt, 192)
    assert m["bad3"] == 100.0
    # D1: error > 3 px and > 5 % of gt, i.e. gt < 80 for a 4 px error
    assert abs(m["d1"] - (gt[valid] < 80).mean() * 100) < 1e-6
    # flipping the mask of a quarter of the image costs a quarter of the accuracy
    closer = gt > 30
    closer[5:20] = ~closer[5:20]
    assert abs(binary_accuracy(closer, gt, 30) - 15 / 55) > 0  # sanity: not perfect
    assert abs(binary_accuracy(closer, gt, 30) - (1 - 15 / 55)) < 1e-9
    # swapping two quantization classes entirely drives their IoU to zero
    planes = [48, 96, 144]
    lv = true_levels(gt, planes)
    swapped = lv.copy()
    swapped[lv == 0] = 1
    swapped[lv == 1] = 0
    assert abs(miou(swapped, gt, planes) - 0.5) < 1e-9


def test_fill_invalid_takes_the_background_neighbour():
    d = np.array([[5.0, -1, -1, 9.0, -1]], np.float32)
    assert fill_invalid(d).tolist() == [[5.0, 5.0, 5.0, 9.0, 9.0]]


def test_eval_command_stores_each_evaluation_under_its_own_key(tmp_path, tiny3d_bundle):
    import json
    import shutil

    from bi3d_model.__main__ import main

    bundle = tmp_path / "bundle"
    shutil.copytree(tiny3d_bundle, bundle)
    pairs = tmp_path / "pairs"
    assert main(["synth", "--out", str(pairs), "--count", "1", "--height", "96", "--width", "192", "--held-out"]) == 0
    for key in ("first", "second"):
        assert main(["eval", "--bundle", str(bundle), "--pairs", str(pairs), "--write-metrics", "--metrics-key", key]) == 0
    metrics = json.loads((bundle / "manifest.json").read_text())["metrics"]
    assert {"first", "second"} <= set(metrics)
    for key in ("first", "second"):
        assert metrics[key]["pairs"] == [str(pairs)]
        assert set(metrics[key]) >= {"bi3d", "sgbm", "sgbm_tuned", "per_pair"}
        assert 0.0 <= metrics[key]["bi3d"]["binary_acc"]["p50"] <= 1.0
