"""Upscaling small pairs: the rule, the resampling, and the pipeline at the input's size."""

from __future__ import annotations

import numpy as np
import pytest

from bi3d_model.export import BundleSpec, export_bundle, read_manifest, upgrade_bundle
from bi3d_model.pipeline import Bundle
from bi3d_model.upscale import UpscaleRule, box_down, choose_factor, upsample

from conftest import random_pair

RULE = UpscaleRule(290_000, 3)


def test_the_rule_picks_the_factor_the_server_does():
    # the same cases as the Rust crate's tests (bi3d-api upscale.rs)
    assert RULE.auto_factor(288, 384) == 2
    assert RULE.auto_factor(383, 434) == 1
    assert RULE.auto_factor(128, 213) == 3
    assert RULE.auto_factor(16, 16) == 3
    assert RULE.auto_factor(2160, 3840) == 1
    assert choose_factor(RULE, "auto", 128, 213, 60, 192) == 3
    assert choose_factor(RULE, "auto", 128, 213, 96, 192) == 2
    assert choose_factor(RULE, "auto", 128, 213, 120, 192) == 1
    assert choose_factor(None, "auto", 128, 213, 6, 192) == 1
    assert choose_factor(RULE, 1, 16, 16, 6, 192) == 1
    assert choose_factor(RULE, 3, 1000, 1000, 63, 192) == 3
    for requested, plane in ((4, 6), (3, 66)):
        with pytest.raises(ValueError):
            choose_factor(RULE, requested, 100, 100, plane, 192)
    with pytest.raises(ValueError, match="no upscale rule"):
        choose_factor(None, 2, 100, 100, 6, 192)


def test_rule_specs_parse_and_bad_ones_are_refused():
    assert UpscaleRule.parse("290000,3") == RULE
    assert UpscaleRule.from_spec(RULE.spec()) == RULE
    for bad in ("290000", "0,3", "290000,0", "290000,9", "a,b"):
        with pytest.raises(ValueError):
            UpscaleRule.parse(bad)


def test_upsampling_interpolates_between_pixel_centres():
    img = np.zeros((1, 2, 3), np.float32)
    img[0, 1] = 1.0
    up = upsample(img, 2)
    assert up.shape == (2, 4, 3) and up.dtype == np.float32
    np.testing.assert_array_equal(up[0, :, 0], [0.0, 0.25, 0.75, 1.0])
    np.testing.assert_array_equal(up[0], up[1])
    np.testing.assert_array_equal(box_down(up[None, :, :, 0], 2)[0], [[0.125, 0.875]])
    # a smooth image: the block means of the upsampled image are the image (away from the edges)
    y, x = np.mgrid[0:12, 0:16].astype(np.float32)
    ramp = np.repeat((0.02 * x + 0.03 * y)[:, :, None], 3, axis=2)
    for s in (2, 3):
        back = box_down(upsample(ramp, s)[None, :, :, 0], s)[0]
        np.testing.assert_allclose(back[1:-1, 1:-1], ramp[1:-1, 1:-1, 0], atol=1e-6)
    assert upsample(ramp, 1) is ramp


@pytest.fixture(scope="module")
def upscale_bundle(tmp_path_factory, small_model):
    out = tmp_path_factory.mktemp("bundle_upscale")
    export_bundle(BundleSpec.from_joint(small_model, "test-up", "random", "n/a", upscale=RULE.spec()), out)
    return out


def test_binary_and_quantized_run_upsampled_and_answer_at_the_input_size(upscale_bundle):
    b = Bundle(upscale_bundle, threads=2)
    left, right = random_pair(120, 150, shift=4, seed=3)
    r = b.infer("binary", left, right, disparity=9, upscale="auto")
    assert r.upscale == 3 and r.confidence.shape == (120, 150)  # sqrt(290000 / 18000) = 4.0 -> at most 3
    # the same as running the upsampled pair by hand, the plane at 3x, averaged back over 3x3 blocks
    p = b.prepare(upsample(left, 3), upsample(right, 3))
    feats = b.features("binary", p)
    logits = b.plane_logits("binary", feats, [27 // b.stride])
    conf = b._run("segrefine", {"logits": logits, "left_guide": feats["left_guide"], "plane_request": np.zeros(1, np.int64)})[0]
    np.testing.assert_allclose(r.confidence, box_down(p.crop(conf[:, 0]), 3)[0], atol=1e-6)
    plain = b.infer("binary", left, right, disparity=9)
    assert plain.upscale == 1
    assert float(np.abs(plain.confidence - r.confidence).max()) > 1e-3
    q = b.infer("quantized", left, right, planes=[3, 9, 30], upscale=2)
    assert q.upscale == 2 and q.labels.shape == (120, 150)
    # 2 x 168 > 192: auto falls back to the input's size for 8 levels
    assert b.infer("quantized", left, right, levels=8, upscale="auto").upscale == 1
    with pytest.raises(ValueError, match="binary and quantized"):
        b.infer("full", left, right, upscale=2)


def test_upgrade_keeps_sets_or_drops_the_rule(upscale_bundle, tmp_path):
    assert read_manifest(upscale_bundle)["heads"]["binary"]["upscale"] == RULE.spec()
    assert upgrade_bundle(upscale_bundle, tmp_path / "kept")["heads"]["binary"]["upscale"] == RULE.spec()
    assert "upscale" not in upgrade_bundle(upscale_bundle, tmp_path / "dropped", upscale=None)["heads"]["binary"]
    other = UpscaleRule(100_000, 2).spec()
    assert upgrade_bundle(upscale_bundle, tmp_path / "set", upscale=other)["heads"]["binary"]["upscale"] == other
