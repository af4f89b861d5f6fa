"""Whole pipelines: the bundle (FeatNet once, planes batched) against the straightforward reference."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from bi3d_model.pipeline import LABEL_CLOSER, LABEL_FARTHER, LABEL_IN_RANGE, Bundle, quantize, range_labels
from bi3d_model.planes import bin_midpoints

from conftest import random_pair

H, W = 250, 330  # pads to 288x384 (top 38, left 54)


@pytest.fixture(scope="module")
def bundle(small_bundle):
    return Bundle(small_bundle, threads=2)


@pytest.fixture(scope="module")
def pair():
    return random_pair(H, W, shift=9, seed=11)


def _reference_confidence(model, prepared, planes):
    """Reference quantized/binary demo: one full forward (features recomputed) per plane."""
    left = torch.from_numpy(prepared.left)
    right = torch.from_numpy(prepared.right)
    out = []
    with torch.no_grad():
        for d in planes:
            _, refined = model.binary_model()(left, right, [d])
            out.append(prepared.crop(refined[0, 0].numpy()))
    return np.stack(out)


def test_binary_equals_reference(bundle, small_model, pair):
    p = bundle.prepare(*pair)
    assert (p.pad_top, p.pad_left) == (38, 54)
    r = bundle.binary(p, 31.0)
    assert r.planes == [30]
    want = _reference_confidence(small_model, p, [30])[0]
    assert r.confidence.shape == (H, W)
    assert np.abs(r.confidence - want).max() <= 1e-4
    assert np.array_equal(r.labels, (want >= 0.5).astype(np.uint8))


def test_quantized_equals_reference(bundle, small_model, pair):
    p = bundle.prepare(*pair)
    r = bundle.quantized(p, levels=8, cdf="paper")
    assert r.planes == [24, 48, 72, 96, 120, 144, 168]
    conf = _reference_confidence(small_model, p, r.planes)
    assert np.abs(r.confidence - conf).max() <= 1e-4
    # reference CDF bins written out longhand
    s = np.concatenate([np.ones((1, H, W)), conf, np.zeros((1, H, W))])
    f = 1 - s
    pdf = f[1:] - f[:-1]
    labels = pdf.argmax(0)
    mids = np.array(bin_midpoints(r.planes, 192))
    decided = np.sort(pdf, 0)[-1] - np.sort(pdf, 0)[-2] > 1e-4  # ignore near-ties the 1e-4 noise could flip
    assert np.array_equal(r.labels[decided], labels[decided])
    assert np.allclose(r.disparity[decided], mids[labels][decided])


@pytest.mark.parametrize("cdf", ["monotone", "paper"])
def test_full_equals_reference(bundle, small_model, pair, cdf):
    p = bundle.prepare(*pair)
    r = bundle.full(p, cdf)
    assert r.planes == list(range(0, 193, 3))
    with torch.no_grad():
        _, disp = small_model.continuous_model()(torch.from_numpy(p.left), torch.from_numpy(p.right), 0, 192, monotone=cdf == "monotone")
    want = p.crop(disp[0, 0].numpy())
    assert r.disparity.shape == (H, W)
    assert np.isfinite(r.disparity).all()
    assert np.abs(r.disparity - want).max() <= 1e-3


@pytest.mark.parametrize("cdf", ["monotone", "paper"])
def test_selective_equals_reference_and_labels_out_of_range(bundle, small_model, pair, cdf):
    p = bundle.prepare(*pair)
    r = bundle.selective(p, 17, 61, cdf)
    assert (r.planes[0], r.planes[-1]) == (15, 63)
    with torch.no_grad():
        prob, disp = small_model.continuous_model()(
            torch.from_numpy(p.left), torch.from_numpy(p.right), 15, 63, monotone=cdf == "monotone"
        )
    want = p.crop(disp[0, 0].numpy())
    d, cmin, cmax = bundle.continuous(p, 15, 63, cdf=cdf)
    assert np.abs(d - want).max() <= 1e-3
    assert np.abs(cmin - p.crop(prob.amin(1)[0].numpy())).max() <= 1e-4
    assert np.abs(cmax - p.crop(prob.amax(1)[0].numpy())).max() <= 1e-4
    labels = range_labels(cmin, cmax)
    assert np.array_equal(r.labels, labels)
    assert np.array_equal(np.isnan(r.disparity), labels != LABEL_IN_RANGE)
    inr = labels == LABEL_IN_RANGE
    assert np.array_equal(r.disparity[inr], d[inr])


def test_coarser_plane_step_equals_reference(bundle, small_model, pair):
    """Adaptive depth spreads a plane budget over a wider range: planes every 6 px instead of 3."""
    p = bundle.prepare(*pair)
    d, _, _ = bundle.continuous(p, 12, 60, step=6)
    with torch.no_grad():
        _, disp = small_model.continuous_model()(torch.from_numpy(p.left), torch.from_numpy(p.right), 12, 60, step=6, monotone=True)
    assert np.abs(d - p.crop(disp[0, 0].numpy())).max() <= 1e-3
    assert d.min() >= 12 - 1 - 1e-4 and d.max() <= 60 + 1 + 1e-4


def test_quantize_and_labels_by_hand():
    conf = np.array([[[0.9]], [[0.8]], [[0.1]]], np.float32)  # closer than 24 and 48, not 96
    labels, disp = quantize(conf, [24, 48, 96], 192)
    assert labels[0, 0] == 2 and disp[0, 0] == 72.0
    # a pixel "farther" than 48 yet "closer" than 96: the paper's argmax puts it in the far-off bin
    # 96-144; made monotone it is farther than 96 too and lands in 0-24 (the same case as the Rust test)
    conf = np.array([[[0.45, 0.9]], [[0.1, 0.8]], [[0.95, 0.6]], [[0.05, 0.1]]], np.float32)
    paper, _ = quantize(conf, [24, 48, 96, 144], 192, "paper")
    mono, disp = quantize(conf, [24, 48, 96, 144], 192)
    assert paper.tolist() == [[3, 3]] and mono.tolist() == [[0, 3]] and disp.tolist() == [[12.0, 120.0]]
    with pytest.raises(ValueError, match="cdf"):
        quantize(conf, [24, 48, 96, 144], 192, "cummax")
    lab = range_labels(np.array([[0.6, 0.1, 0.2]]), np.array([[0.9, 0.4, 0.8]]))
    assert lab.tolist() == [[LABEL_CLOSER, LABEL_FARTHER, LABEL_IN_RANGE]]


def test_infer_cli_writes_input_sized_arrays(small_bundle, tmp_path, pair):
    from PIL import Image

    from bi3d_model.__main__ import main

    lp, rp = tmp_path / "l.png", tmp_path / "r.png"
    Image.fromarray((pair[0] * 255).astype(np.uint8)).save(lp)
    Image.fromarray((pair[1] * 255).astype(np.uint8)).save(rp)
    for mode, extra in [
        ("binary", ["--disparity", "20"]),
        ("quantized", ["--levels", "4"]),
        ("quantized", ["--planes", "10,20,40"]),
        ("selective", ["--min", "10", "--max", "40"]),
    ]:
        out = tmp_path / f"{mode}.npy"
        assert main(["infer", "--bundle", str(small_bundle), "--left", str(lp), "--right", str(rp), "--mode", mode,
                     "--out", str(out), *extra]) == 0
        a = np.load(out)
        assert a.shape == (H, W) and a.dtype == np.float32
    assert main(["infer", "--bundle", str(small_bundle), "--left", str(lp), "--right", str(rp), "--mode", "quantized",
                 "--planes", "20,10", "--out", str(tmp_path / "x.npy")]) == 2
