"""Plane planning, on the test vectors the Rust tests read too (tests/data/plane-vectors.json)."""

import json
import math
from pathlib import Path

import pytest

from bi3d_model.planes import PlaneError, PlaneRules, bin_midpoints

VECTORS = json.loads((Path(__file__).resolve().parents[2] / "tests" / "data" / "plane-vectors.json").read_text())
RULES = {k: PlaneRules(**v) for k, v in VECTORS["rules"].items()}
R2 = RULES["R2"]


def check(case: dict, run, key: str):
    if "error" in case:
        with pytest.raises(PlaneError) as e:
            run()
        assert case["error"] in str(e.value)
    else:
        got = run()
        assert (list(got) if isinstance(got, tuple) else got) == case[key]


@pytest.mark.parametrize("case", VECTORS["snap"])
def test_snap(case):
    check(case, lambda: RULES[case["rules"]].snap(case["disparity"]), "plane")


@pytest.mark.parametrize("case", VECTORS["uniform_levels"])
def test_uniform_levels(case):
    check(case, lambda: RULES[case["rules"]].uniform_levels(case["levels"]), "planes")


@pytest.mark.parametrize("case", VECTORS["explicit_planes"])
def test_explicit_planes(case):
    check(case, lambda: RULES[case["rules"]].explicit_planes(case["planes_in"]), "planes")


@pytest.mark.parametrize("case", VECTORS["selective_range"])
def test_selective_range(case):
    check(case, lambda: RULES[case["rules"]].selective_range(case["min"], case["max"]), "range")


@pytest.mark.parametrize("case", VECTORS["bin_midpoints"])
def test_bin_midpoints(case):
    assert bin_midpoints(case["planes"], case["max_disparity"]) == case["midpoints"]


def test_what_json_cannot_hold():
    with pytest.raises(PlaneError):
        R2.snap(math.nan)
    assert R2.max_levels == 64
    assert len(R2.uniform_levels(16)) == 15
    assert R2.uniform_levels(64) == list(range(3, 192, 3))
