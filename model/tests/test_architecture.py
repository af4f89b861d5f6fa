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


def _wide_config():
    import dataclasses

    from bi3d_model.config import TINY

    return dataclasses.replace(TINY, name="tiny-wide", segnet_correlation=2, segnet_wide_bands=(2, 4, 8))


def test_wide_cues_point_at_the_side_and_distance_of_the_match():
    import torch

    from bi3d_model.segnet import SegNet2D

    seg = SegNet2D(_wide_config())
    torch.manual_seed(0)
    c = seg.feat_channels
    left = torch.randn(1, c, 8, 64)
    for o, band in ((-6, 1), (-3, 0), (3, 2), (7, 3)):  # closer (4,8], closer (2,4], farther (2,4], farther (4,8]
        right = torch.roll(left, o, 3)  # canvas column j + o of the right features holds left column j
        cues = seg.matching_cues(torch.cat([left, right], 1))
        wide = cues[0, 2 * 2 + 2 :, :, 16:48]  # interior columns, after the 2K+1 local cues and |l - r|
        assert wide.shape[0] == 4
        assert torch.allclose(wide[band], torch.ones_like(wide[band]), atol=1e-4), (o, band)
        others = [i for i in range(4) if i != band]
        assert wide[others].mean() < 0.5, (o, wide[others].mean())


def test_a_checkpoint_without_wide_cues_starts_the_wide_model_where_it_was(tmp_path):
    import dataclasses

    import torch

    from bi3d_model.bi3d import Bi3DJoint
    from bi3d_model.train import Recipe, init_state, save_checkpoint

    cfg = _wide_config()
    narrow = Bi3DJoint(dataclasses.replace(cfg, segnet_wide_bands=()))
    save_checkpoint(tmp_path / "n.pt", narrow, None, 7, Recipe(config="tiny"), {}, [])
    wide = Bi3DJoint(cfg)
    wide.load_state_dict(init_state(wide, tmp_path / "n.pt"))
    assert wide.segnet.conv1[0].weight.shape[1] == narrow.segnet.conv1[0].weight.shape[1] + 4
    torch.manual_seed(1)
    left = torch.rand(1, 3, 96, 192) * 2 - 1
    right = torch.roll(left, -12, 3)
    with torch.no_grad():
        a = narrow.eval().binary_model()(left, right, [6, 12, 30])[1]
        b = wide.eval().binary_model()(left, right, [6, 12, 30])[1]
    assert torch.allclose(a, b, atol=1e-5)
