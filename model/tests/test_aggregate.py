"""The aggregated head: its integer arithmetic, what aggregation buys over the raw curve, its checks, and
the reference pipeline's head=sgm on an exported bundle."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from bi3d_model.aggregate import SgmParams, auc, bin_costs, sgm
from bi3d_model.evaluate import disparity_metrics
from bi3d_model.export import set_aggregated
from bi3d_model.pipeline import Bundle

from conftest import random_pair

PLANES = list(range(0, 193, 3))


def curve(disp: np.ndarray, width: float) -> np.ndarray:
    """Confidences [N,H,W] of a pixel at disparity `disp`: a logistic step of `width` px at it."""
    d = np.asarray(PLANES, np.float32)[:, None, None]
    return (0.5 * (1.0 - np.tanh((d - disp[None]) / (2 * width)))).astype(np.float32)


def test_costs_are_minus_log_mass_in_units():
    p = SgmParams()
    cmax = p.units(p.max_cost)
    assert cmax == 288
    conf = np.array([1.0, 0.5, 0.5, 0.0], np.float32).reshape(4, 1, 1)
    c = bin_costs(conf, p)[0, 0]
    # bins: [1-1, 1-.5, .5-.5, .5-0, 0-0] = [0, .5, 0, .5, 0]
    half = math.floor(-math.log(0.5) * 32 + 0.5)
    assert list(c) == [cmax, half, cmax, half, cmax]
    rng = np.random.default_rng(0)
    m = rng.uniform(1e-3, 1, 1000).astype(np.float32)
    exact = np.floor(-np.log(m.astype(np.float64)) * 32 + 0.5)
    # the first bin of a curve that falls from 1 to 1 - m
    got = bin_costs(np.stack([np.ones_like(m) - m, np.zeros_like(m)])[:, None, :], p)[0, :, 0]
    assert np.abs(got - exact).max() <= 1
    # a mass of nothing, or of less than the largest cost's worth, costs the most
    tiny = bin_costs(np.array([1.0, 1.0 - 1e-6, 0.0], np.float32).reshape(3, 1, 1), p)[0, 0]
    assert tiny[0] == cmax and tiny[1] == cmax


def test_aggregation_fills_a_textureless_wall_that_the_curve_gets_wrong():
    # a wall at 60 px whose middle third the network is unsure about (a flat curve), and a box at 120 px
    h, w = 48, 96
    gt = np.full((h, w), 60.0, np.float32)
    gt[10:30, 60:85] = 120.0
    conf = curve(gt, 1.0)
    unsure = np.zeros((h, w), bool)
    unsure[:, 30:55] = True
    flat = np.linspace(1, 0, len(PLANES), dtype=np.float32)[:, None]
    conf[:, unsure] = flat
    image = np.full((h, w, 3), 0.5, np.float32)
    image[10:30, 60:85] = 0.9  # the box has an edge
    r = sgm(conf, PLANES, 192, image, SgmParams())
    a = auc(conf, PLANES)
    err_sgm = np.abs(r.disparity - gt)[unsure].mean()
    err_auc = np.abs(a - gt)[unsure].mean()
    assert err_auc > 20 and err_sgm < 2, (err_auc, err_sgm)
    # and the confident box keeps its edges
    assert disparity_metrics(r.disparity[:, 60:], gt[:, 60:], 192)["d1"] < 2.0
    assert not r.invalid.any()


def test_the_parabola_finds_the_sub_bin_offset():
    h, w = 8, 16
    gt = np.full((h, w), 61.0, np.float32)  # a third into the bin [60, 63]
    r = sgm(curve(gt, 1.0), PLANES, 192, np.full((h, w, 3), 0.5, np.float32), SgmParams())
    assert np.all(r.bins == 21)
    assert np.abs(r.disparity - 61.0).max() < 1.0


def test_checks_mark_ambiguous_pixels_and_the_fill_takes_the_curve():
    h, w = 16, 32
    gt = np.full((h, w), 30.0, np.float32)
    conf = curve(gt, 1.0)
    # two equally likely disparities far apart at one pixel: half the mass at 30, half at 150
    d = np.asarray(PLANES, np.float32)
    conf[:, 8, 16] = 0.25 * (1 - np.tanh((d - 30) / 2)) + 0.25 * (1 - np.tanh((d - 150) / 2))
    image = np.full((h, w, 3), 0.5, np.float32)
    r = sgm(conf, PLANES, 192, image, SgmParams(p1=0.0, p2=0.0, uniqueness=10))
    assert r.invalid[8, 16] and r.invalid.sum() == 1
    assert abs(r.disparity[8, 16] - auc(conf, PLANES)[8, 16]) < 1e-4
    r = sgm(conf, PLANES, 192, image, SgmParams(p1=0.0, p2=0.0, uniqueness=10, fill="background"))
    assert r.disparity[8, 16] == min(r.disparity[8, 15], r.disparity[8, 17])


def test_parameters_are_checked():
    with pytest.raises(ValueError):
        SgmParams(paths=6).check()
    with pytest.raises(ValueError):
        SgmParams(p1=4.0, p2=1.0).check()
    with pytest.raises(ValueError):
        SgmParams(scale=1000).check()  # 16-bit sums overflow
    SgmParams().check()


def test_the_reference_pipeline_serves_head_sgm(small_bundle, tmp_path):
    import shutil

    b_dir = tmp_path / "bundle"
    shutil.copytree(small_bundle, b_dir)
    with pytest.raises(ValueError):
        Bundle(b_dir).full(Bundle(b_dir).prepare(*random_pair(96, 128)), head="sgm")
    set_aggregated(b_dir, SgmParams().spec(), ["selective", "full"], "test")
    m = json.loads((b_dir / "manifest.json").read_text())
    assert m["heads"]["aggregated"]["default_modes"] == ["selective", "full"]
    b = Bundle(b_dir, threads=2)
    assert b.default_head("full") == "sgm" and b.default_head("quantized") == "argmax"
    left, right = random_pair(96, 128, shift=9)
    full = b.infer("full", left, right)
    assert full.disparity.shape == (96, 128) and np.isfinite(full.disparity).all()
    sel = b.infer("selective", left, right, min=6, max=30)
    inside = sel.labels == 1
    assert np.all((sel.disparity[inside] >= 6) & (sel.disparity[inside] <= 30))
    assert np.isnan(sel.disparity[~inside]).all()
    q = b.infer("quantized", left, right, levels=8, head="sgm")
    assert q.labels.max() <= 7 and q.planes == [24, 48, 72, 96, 120, 144, 168]
    with pytest.raises(ValueError):
        set_aggregated(b_dir, SgmParams().spec(), ["full"])
