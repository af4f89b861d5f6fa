from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from bi3d_model.bi3d import Bi3DJoint
from bi3d_model.config import SMALL, TINY
from bi3d_model.export import BundleSpec, export_bundle

DEV = Path(__file__).resolve().parents[2] / "tests" / "data"


@pytest.fixture(scope="session", autouse=True)
def _threads():
    torch.set_num_threads(2)


@pytest.fixture(scope="session")
def small_model() -> Bi3DJoint:
    torch.manual_seed(0)
    return Bi3DJoint(SMALL).eval()


@pytest.fixture(scope="session")
def small_bundle(tmp_path_factory, small_model) -> Path:
    out = tmp_path_factory.mktemp("bundle_small")
    export_bundle(BundleSpec.from_joint(small_model, "test-small", "random", "n/a"), out)
    return out


@pytest.fixture(scope="session")
def tiny3d_model() -> Bi3DJoint:
    torch.manual_seed(1)
    return Bi3DJoint(TINY, "3d").eval()


@pytest.fixture(scope="session")
def tiny3d_bundle(tmp_path_factory, tiny3d_model) -> Path:
    out = tmp_path_factory.mktemp("bundle_tiny3d")
    export_bundle(BundleSpec.from_joint(tiny3d_model, "test-tiny3d", "random", "n/a"), out)
    return out


def random_pair(h: int, w: int, shift: int = 6, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    left = rng.random((h, w, 3), dtype=np.float32)
    right = np.roll(left, -shift, axis=1)
    return left, right
