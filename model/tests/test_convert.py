"""Converter round trip on checkpoints generated with the reference key names and shapes."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from bi3d_model.bi3d import Bi3DBinary, Bi3DContinuous
from bi3d_model.config import PAPER
from bi3d_model.convert import ConversionError, convert
from bi3d_model.export import read_manifest
from bi3d_model.pipeline import Bundle

from conftest import random_pair


@pytest.fixture(scope="module")
def checkpoints(tmp_path_factory):
    d = tmp_path_factory.mktemp("ckpt")
    torch.manual_seed(10)
    b = Bi3DBinary(PAPER)
    c3 = Bi3DContinuous(PAPER, "3d")
    c2 = Bi3DContinuous(PAPER, "2d")
    paths = {}
    for name, m in (("sf_binary_depth", b), ("sf_continuous_depth_conf_reg", c3), ("sf_continuous_depth_no_conf_reg", c2)):
        p = d / f"{name}.pth.tar"
        # the layout of the public files: a dict with "state_dict" (plus metadata the converter ignores)
        torch.save({"state_dict": m.state_dict(), "epoch": 1000}, p)
        paths[name] = p
    return paths, {"binary": b.eval(), "continuous3d": c3.eval(), "continuous2d": c2.eval()}


def test_binary_plus_continuous_3d_combine_into_one_bundle(checkpoints, tmp_path):
    paths, models = checkpoints
    out = tmp_path / "nvlabs-sf"
    convert(paths["sf_binary_depth"], paths["sf_continuous_depth_conf_reg"], out)
    m = read_manifest(out)
    assert m["shared_trunk"] is False
    assert m["modes"] == ["binary", "quantized", "selective", "full"]
    assert m["trunks"]["binary"] == {"featnet": "featnet_binary", "segnet": "segnet_binary"}
    assert m["trunks"]["continuous"] == {"featnet": "featnet_continuous", "segnet": "segnet_continuous"}
    assert m["heads"]["continuous"]["regularization"] == "3d"
    assert m["heads"]["continuous"]["range_multiple"] == 48
    assert "NVIDIA Source Code License" in m["provenance"]["licence"]
    assert "sf_binary_depth.pth.tar" in m["provenance"]["weights"]
    assert m["input"]["pad"]["multiple"] == 96
    assert m["architecture"]["parameters"] == {"binary": 36_375_209, "continuous": 37_176_035}

    # the converted graphs compute what the original checkpoints compute
    bundle = Bundle(out, threads=2)
    left, right = random_pair(200, 290, seed=3)
    p = bundle.prepare(left, right)
    conf = bundle.binary_confidence(p, [24])
    with torch.no_grad():
        _, want = models["binary"](torch.from_numpy(p.left), torch.from_numpy(p.right), [24])
    assert np.abs(conf[0] - p.crop(want[0, 0].numpy())).max() <= 1e-4
    for cdf in ("monotone", "paper"):
        d, _, _ = bundle.continuous(p, 0, 48, cdf=cdf)
        with torch.no_grad():
            _, disp = models["continuous3d"](torch.from_numpy(p.left), torch.from_numpy(p.right), 0, 48, monotone=cdf == "monotone")
        assert np.abs(d - p.crop(disp[0, 0].numpy())).max() <= 1e-3, cdf


def test_continuous_2d_alone(checkpoints, tmp_path):
    paths, _ = checkpoints
    convert(None, paths["sf_continuous_depth_no_conf_reg"], tmp_path / "c2")
    m = read_manifest(tmp_path / "c2")
    assert m["modes"] == ["selective", "full"]
    assert m["heads"]["continuous"]["regularization"] == "2d"
    assert "binary" not in m["heads"]


def _tampered(paths, tmp_path, mutate):
    sd = torch.load(paths["sf_binary_depth"], map_location="cpu")["state_dict"]
    mutate(sd)
    p = tmp_path / "bad.pth.tar"
    torch.save({"state_dict": sd}, p)
    return p


def test_missing_key_is_named(checkpoints, tmp_path):
    paths, _ = checkpoints
    bad = _tampered(paths, tmp_path, lambda sd: sd.pop("segnet.conv3_1.0.bias"))
    with pytest.raises(ConversionError, match=r"'segnet\.conv3_1\.0\.bias' is missing"):
        convert(bad, None, tmp_path / "out")


def test_misshaped_key_is_named(checkpoints, tmp_path):
    paths, _ = checkpoints
    bad = _tampered(paths, tmp_path, lambda sd: sd.__setitem__("featnet.lastconv.1.weight", torch.zeros(32, 64, 3, 3)))
    with pytest.raises(ConversionError, match=r"'featnet\.lastconv\.1\.weight' has shape \(32, 64, 3, 3\).*\(32, 64, 1, 1\)"):
        convert(bad, None, tmp_path / "out")


def test_unknown_key_is_named(checkpoints, tmp_path):
    paths, _ = checkpoints
    bad = _tampered(paths, tmp_path, lambda sd: sd.__setitem__("segnet.conv6.0.weight", torch.zeros(1)))
    with pytest.raises(ConversionError, match=r"'segnet\.conv6\.0\.weight' does not exist"):
        convert(bad, None, tmp_path / "out")


def test_wrong_variant_is_rejected(checkpoints, tmp_path):
    paths, _ = checkpoints
    with pytest.raises(ConversionError, match="expects a binary checkpoint"):
        convert(paths["sf_continuous_depth_conf_reg"], None, tmp_path / "out")


def test_cli_reports_conversion_errors(checkpoints, tmp_path, capsys):
    from bi3d_model.__main__ import main

    paths, _ = checkpoints
    bad = _tampered(paths, tmp_path, lambda sd: sd.pop("refinenet.classif1.weight"))
    assert main(["convert", "--binary", str(bad), "--out", str(tmp_path / "o")]) == 2
    assert "refinenet.classif1.weight" in capsys.readouterr().err
