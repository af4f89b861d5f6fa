import math

import pytest

from bi3d_model.planes import PlaneError, PlaneRules, bin_midpoints

R2 = PlaneRules(plane_step=3, max_disparity=192, range_multiple=3)
R3 = PlaneRules(plane_step=3, max_disparity=192, range_multiple=48)


def test_snap_nearest_multiple_ties_up():
    assert R2.snap(0) == 0
    assert R2.snap(4.4) == 3
    assert R2.snap(4.5) == 6
    assert R2.snap(191) == 192
    with pytest.raises(PlaneError, match="within"):
        R2.snap(193)
    with pytest.raises(PlaneError):
        R2.snap(math.nan)


def test_uniform_levels():
    assert R2.uniform_levels(4) == [48, 96, 144]
    assert R2.uniform_levels(8) == [24, 48, 72, 96, 120, 144, 168]
    assert R2.uniform_levels(5) == [39, 78, 114, 153]
    assert len(R2.uniform_levels(16)) == 15
    assert R2.max_levels == 64
    assert R2.uniform_levels(64) == list(range(3, 192, 3))
    with pytest.raises(PlaneError, match="between 2 and 64, got 1"):
        R2.uniform_levels(1)
    with pytest.raises(PlaneError):
        R2.uniform_levels(65)


def test_explicit_planes():
    assert R2.explicit_planes([10, 20, 40]) == [9, 21, 39]
    with pytest.raises(PlaneError, match="ascending"):
        R2.explicit_planes([20, 10])
    with pytest.raises(PlaneError, match="both snap to 9"):
        R2.explicit_planes([9, 10])
    with pytest.raises(PlaneError, match="within"):
        R2.explicit_planes([10, 500])


def test_selective_range():
    assert R2.selective_range(18, 60) == (18, 60)
    assert R2.selective_range(17, 61) == (15, 63)
    assert R2.selective_range(4, 5) == (3, 6)
    assert R3.selective_range(18, 60) == (18, 66)
    assert R3.selective_range(180, 190) == (144, 192)
    assert R3.selective_range(0, 192) == (0, 192)
    with pytest.raises(PlaneError, match="smaller than max"):
        R2.selective_range(30, 30)


def test_bin_midpoints():
    assert bin_midpoints([24, 36, 54, 96, 144], 192) == [12, 30, 45, 75, 120, 168]
