"""A short training run on the tiny config must lower the loss; checkpoints resume."""

from __future__ import annotations

import numpy as np
import torch

from bi3d_model.bi3d import Bi3DJoint
from bi3d_model.config import TINY
from bi3d_model.train import Recipe, SyntheticStereo, load_joint, train_step


def test_a_few_steps_lower_the_loss():
    torch.manual_seed(0)
    model = Bi3DJoint(TINY)
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    r = Recipe(config="tiny", batch=4, crop_height=96, crop_width=192, planes_per_sample=4, continuous_samples=2,
               continuous_planes=(5, 9), full_range_every=0, binary_only_steps=0)
    data = iter(SyntheticStereo(96, 192, 192.0, seed=5))
    samples = [next(data) for _ in range(4)]
    batch = {k: torch.from_numpy(np.stack([s[k] for s in samples])) for k in ("left", "right", "disparity")}
    gen = torch.Generator().manual_seed(0)
    # the same batch and planes each step: the loss must go down
    losses = []
    for step in range(40):
        gen.manual_seed(0)
        losses.append(train_step(model, opt, batch, r, step, gen)["loss"])
    assert np.mean(losses[-5:]) < 0.75 * np.mean(losses[:3]), losses


def test_train_writes_checkpoints_and_resumes(tmp_path):
    from bi3d_model.train import train

    r = Recipe(config="tiny", steps=4, batch=2, crop_height=96, crop_width=192, validate_every=2, validation_scenes=2,
               checkpoint_every=2, workers=0, continuous_planes=(5, 7), full_range_every=0, binary_only_steps=0, monitor_dev=False)
    out = train(r, tmp_path, progress=False)
    assert out["step"] == 4
    assert (tmp_path / "last.pt").exists() and (tmp_path / "best.pt").exists()
    model, ck = load_joint(tmp_path / "last.pt")
    assert ck["step"] == 4 and model.cfg.name == "tiny"
    r.steps = 6
    out = train(r, tmp_path, resume=True, progress=False)
    assert out["step"] == 6
    assert len(out["history"]) == 3
