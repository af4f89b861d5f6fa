"""The `paper` config is the reference architecture exactly; the others are reported."""

from bi3d_model.bi3d import Bi3DBinary, Bi3DContinuous, count_parameters
from bi3d_model.config import PAPER, SMALL
from bi3d_model.summary import summarize


def test_paper_parameter_counts():
    assert count_parameters(Bi3DBinary(PAPER)) == 36_375_209
    assert count_parameters(Bi3DContinuous(PAPER, "2d")) == 36_483_330
    assert count_parameters(Bi3DContinuous(PAPER, "3d")) == 37_176_035


def test_paper_state_dict_keys_are_the_reference_keys():
    b = Bi3DBinary(PAPER).state_dict()
    assert len(b) == 75
    assert b["featnet.firstconv.0.0.weight"].shape == (32, 3, 3, 3)
    assert b["featnet.lastconv.1.weight"].shape == (32, 64, 1, 1)
    assert b["featnethr.conv1.2.weight"].shape == (16, 16, 1, 1)
    assert b["segnet.deconv5.0.weight"].shape == (512, 512, 4, 4)
    assert b["segnet.deconv3.0.weight"].shape == (512, 256, 4, 4)
    assert b["refinenet.conv1.0.0.weight"].shape == (8, 17, 3, 3)
    assert b["refinenet.classif1.weight"].shape == (1, 8, 3, 3)
    c = Bi3DContinuous(PAPER, "3d").state_dict()
    assert len(c) == 135
    assert len(Bi3DContinuous(PAPER, "2d").state_dict()) == 95
    assert c["refinenet.residual_astrous_blocks.5.conv2.0.weight"].shape == (32, 32, 3, 3)
    assert c["refinenet3d.layer3d.l33.0.weight"].shape == (64, 32, 3, 3, 3)
    assert c["refinenet3d.layer3d.l37.weight"].shape == (1, 16, 3, 3, 3)


def test_paper_macs_match_the_reference_counts():
    s = summarize(PAPER, "binary", 576, 960)["modules"]
    assert abs(s["featnet"]["macs"] - 9.240e9) < 5e6
    assert abs(s["segnet"]["macs"] - 45.832e9) < 5e6
    assert abs(s["featnethr"]["macs"] - 1.654e9) < 5e6
    assert abs(s["segrefine"]["macs"] - 0.717e9) < 5e6
    c = summarize(PAPER, "continuous3d", 576, 960)["modules"]
    assert abs(c["disprefine"]["macs"] - 61.949e9) < 5e6
    assert abs(c["regnet3d"]["macs"] - 174.4e9) < 0.1e9


def test_small_is_much_cheaper_than_paper():
    p = summarize(PAPER, "binary", 384, 1248)["totals"]["binary_macs"]
    s = summarize(SMALL, "binary", 384, 1248)["totals"]["binary_macs"]
    assert s < p / 10
    assert SMALL.pad_multiple == 96 and PAPER.pad_multiple == 96
