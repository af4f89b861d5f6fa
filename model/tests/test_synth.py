"""The generator's ground truth, verified by warping the right view back onto the left."""

from __future__ import annotations

import numpy as np

from bi3d_model.synth import SceneGenerator, occlusion_mask


def _warp_right_to_left(right: np.ndarray, disp: np.ndarray) -> np.ndarray:
    h, w, _ = right.shape
    xs = np.arange(w)[None, :] - disp  # x_r = x_l - d
    x0 = np.clip(np.floor(xs).astype(np.int64), 0, w - 2)
    f = np.clip(xs - x0, 0, 1)[..., None]
    rows = np.arange(h)[:, None]
    return right[rows, x0] * (1 - f) + right[rows, x0 + 1] * f


def _interior(mask: np.ndarray) -> np.ndarray:
    """Visible pixels whose 3x3 neighbourhood is visible too (away from occlusion edges)."""
    m = mask.copy()
    for dy in (-1, 0, 1):
        for dx in (-1, 0, 1):
            m &= np.roll(np.roll(mask, dy, 0), dx, 1)
    return m


def test_right_view_sampled_at_x_minus_d_reproduces_left():
    gen = SceneGenerator(192, 288, 192.0, photometric=False)
    checked = 0
    for seed in range(6):
        s = gen.sample(seed)
        vis = _interior(occlusion_mask(s["disparity"], s["disparity_right"]))
        assert vis.mean() > 0.3
        warped = _warp_right_to_left(s["right"], s["disparity"])
        err = np.abs(warped - s["left"]).mean(-1)[vis]
        wrong = np.abs(_warp_right_to_left(s["right"], s["disparity"] + 3) - s["left"]).mean(-1)[vis]
        # textures are resampled bilinearly in both views, so agreement is close, not exact
        assert np.median(err) < 0.01, (seed, np.median(err))
        assert err.mean() < 0.03, (seed, err.mean())
        assert wrong.mean() > 2 * err.mean()
        checked += vis.sum()
    assert checked > 100_000


def test_seeded_and_ranged():
    gen = SceneGenerator(96, 192, 192.0)
    a, b = gen.sample(42), gen.sample(42)
    assert all(np.array_equal(a[k], b[k]) for k in a)
    c = gen.sample(43)
    assert not np.array_equal(a["left"], c["left"])
    disp = np.concatenate([gen.sample(i)["disparity"].ravel() for i in range(20)])
    assert disp.min() >= 0 and disp.max() <= 192
    assert np.percentile(disp, 10) < 10 and disp.max() > 100  # both far and near content
    left = a["left"]
    assert left.dtype == np.float32 and left.shape == (96, 192, 3) and 0 <= left.min() and left.max() <= 1


def _local_contrast(img: np.ndarray) -> float:
    """Median absolute difference between horizontal neighbours: how much texture a matcher has to go on."""
    return float(np.median(np.abs(np.diff(img.mean(-1), axis=1))))


def test_low_contrast_surfaces_flatten_texture_and_keep_geometry():
    plain = SceneGenerator(96, 192, 192.0, photometric=False)
    flat = SceneGenerator(96, 192, 192.0, photometric=False, low_contrast=1.0)
    lower = 0
    for seed in range(8):
        a, b = plain.sample(seed), flat.sample(seed)
        # every surface's texture contrast cut to 5-40 %: far less texture, still a true second view
        lower += _local_contrast(b["left"]) < 0.6 * _local_contrast(a["left"])
        warped = _warp_right_to_left(b["right"], b["disparity"])
        vis = _interior(occlusion_mask(b["disparity"], b["disparity_right"]))
        assert np.median(np.abs(warped - b["left"]).mean(-1)[vis]) < 0.01
    assert lower >= 7, lower


def test_textures_hold_no_real_stereo_frame_and_are_all_installed():
    from bi3d_model.machine import missing_textures
    from bi3d_model.synth import _SKIMAGE_TEXTURES

    # the data rule: no real stereo frame but the dev pairs reaches training or selection
    # (scikit-image ships Middlebury 2014's motorcycle pair: motorcycle_left/right.png, motorcycle_disp.npz)
    assert not [n for n in _SKIMAGE_TEXTURES if "motorcycle" in n or "stereo" in n]
    # a missing image would silently shrink the pool and change every scene
    assert missing_textures() == []
