"""A short training run on the tiny config must lower the loss; checkpoints resume."""

from __future__ import annotations

import copy
import dataclasses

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


def test_scaled_pairs_are_crops_of_a_larger_render():
    from bi3d_model.synth import SceneGenerator

    data = SyntheticStereo(96, 192, 192.0, seed=5, scales=(2.0,))
    p = data.pair(3)
    assert p["left"].shape == (3, 96, 192) and p["disparity"].shape == (96, 192)
    assert np.array_equal(p["left"], data.pair(3)["left"])  # a pure function of the index
    # the same columns of both views, cut from the 192x384 render of the same seed: disparity unchanged
    full = SceneGenerator(192, 384, 192.0).sample(5 * 100_000_000 + 3)
    disp = full["disparity"]
    hits = [(y, x) for y in range(0, 97) for x in range(0, 193)
            if np.array_equal(disp[y, x : x + 192], p["disparity"][0])
            and np.array_equal(disp[y : y + 96, x : x + 192], p["disparity"])]
    assert len(hits) >= 1
    y, x = hits[0]
    norm = lambda a: np.ascontiguousarray((a.transpose(2, 0, 1) - 0.5) / 0.5, np.float32)  # noqa: E731
    assert np.array_equal(norm(full["left"][y : y + 96, x : x + 192]), p["left"])
    assert np.array_equal(norm(full["right"][y : y + 96, x : x + 192]), p["right"])


def test_resume_under_a_new_validation_set_restarts_selection(tmp_path):
    from bi3d_model.train import train

    r = Recipe(config="tiny", steps=2, batch=2, crop_height=96, crop_width=192, validate_every=2, validation_scenes=2,
               checkpoint_every=2, workers=0, continuous_planes=(5, 7), full_range_every=0, binary_only_steps=0,
               monitor_dev=False)
    first = train(r, tmp_path, progress=False)
    assert first["best"]["step"] == 2
    r.steps, r.validation_scenes, r.scene_scales, r.uniform_planes = 4, 3, (1.0, 1.5), 0.5
    out = train(r, tmp_path, resume=True, progress=False)
    stages = out["stages"]
    assert len(stages) == 1 and stages[0]["from_step"] == 2 and stages[0]["recipe"]["scene_scales"] == [1.0, 1.5]
    assert all("step" in h for h in out["history"])  # history holds validations only
    assert out["best"]["step"] == 4  # the step-2 score was on another held-out set, so it does not compete


def test_the_selection_scenes_move_with_their_offset_and_the_score_weighs_epe_as_asked(tmp_path):
    from bi3d_model.train import train, validation_scenes

    r = Recipe(config="tiny", steps=2, batch=2, crop_height=96, crop_width=192, validate_every=2, validation_scenes=2,
               checkpoint_every=2, workers=0, continuous_planes=(5, 7), full_range_every=0, binary_only_steps=0,
               monitor_dev=False, epe_weight=0.0)
    moved = dataclasses.replace(r, validation_offset=1)
    base, shifted = validation_scenes(r, TINY), validation_scenes(moved, TINY)
    assert np.array_equal(base[1]["left"], shifted[0]["left"])  # the same seeds, one further on
    assert not np.array_equal(base[0]["left"], shifted[0]["left"])
    first = train(r, tmp_path, progress=False)
    h = first["history"][0]
    assert h["score"] == h["val_binary_acc_decidable"]  # epe_weight 0: binary accuracy alone
    r.steps, r.epe_weight = 4, 0.5
    out = train(r, tmp_path, resume=True, progress=False)
    h = out["history"][-1]
    assert abs(h["score"] - (h["val_binary_acc_decidable"] - 0.5 * h["val_epe"])) < 1e-12
    assert out["best"]["step"] == 4  # another score: selection restarts
    r.steps, r.validation_offset = 6, 1
    out = train(r, tmp_path, resume=True, progress=False)
    assert out["best"]["step"] == 6 and out["stages"][-1]["recipe"]["validation_offset"] == 1


def test_bf16_autocast_only_where_the_cpu_does_bf16():
    from bi3d_model.__main__ import cpu_has_bf16

    amd = "processor\t: 0\nflags\t\t: fpu sse sse2 avx avx2 fma\n"
    xeon = "processor\t: 0\nflags\t\t: fpu avx2 avx512f avx512_bf16 amx_bf16 amx_tile\n"
    assert not cpu_has_bf16(amd)
    assert cpu_has_bf16(xeon)
    assert not cpu_has_bf16("")


def test_weight_average_follows_the_weights_and_resumes(tmp_path):
    from bi3d_model.train import WeightAverage, read_checkpoint, train

    # the average by hand: d * a + (1 - d) * w, integer buffers copied
    m = torch.nn.Linear(2, 1)
    avg = WeightAverage(m, 0.75)
    before = m.weight.detach().clone()
    with torch.no_grad():
        m.weight.add_(4.0)
    avg.update(m)
    assert torch.allclose(avg.state["weight"], before + 1.0)

    r = Recipe(config="tiny", steps=4, batch=2, crop_height=96, crop_width=192, validate_every=2, validation_scenes=2,
               checkpoint_every=2, workers=0, continuous_planes=(5, 7), full_range_every=0, binary_only_steps=0,
               monitor_dev=False, ema_decay=0.5)
    out = train(r, tmp_path, progress=False)
    # both sets of weights were validated, and the chosen one is recorded
    assert all("avg_score" in h and "score" in h for h in out["history"])
    assert out["best"]["weights"] in ("raw", "average")
    ck = read_checkpoint(tmp_path / "last.pt")
    state, ema = ck["state_dict"], ck["ema_state"]
    assert ema.keys() == state.keys()
    assert any(not torch.equal(ema[k], state[k]) for k in state if state[k].is_floating_point())
    best = read_checkpoint(tmp_path / "best.pt")
    chosen = ema if out["best"]["weights"] == "average" and out["best"]["step"] == 4 else None
    if chosen is not None:
        assert all(torch.equal(best["state_dict"][k], chosen[k]) for k in chosen)
    # a resume carries the average on instead of restarting it from the weights
    r.steps = 6
    train(r, tmp_path, resume=True, progress=False)
    ck = read_checkpoint(tmp_path / "last.pt")
    assert ck["step"] == 6
    assert any(not torch.equal(ck["ema_state"][k], ck["state_dict"][k]) for k in ck["state_dict"]
               if ck["state_dict"][k].is_floating_point())


def test_camera_artifacts_change_the_views_not_the_ground_truth():
    plain = SyntheticStereo(96, 192, 192.0, seed=5, scales=(1.0, 2.0))
    cam = SyntheticStereo(96, 192, 192.0, seed=5, scales=(1.0, 2.0), camera=1.0)
    a, b = plain.pair(7), cam.pair(7)
    assert np.array_equal(a["disparity"], b["disparity"])  # the same scene and crop
    assert not np.array_equal(a["left"], b["left"]) and not np.array_equal(a["right"], b["right"])
    assert b["left"].dtype == np.float32 and b["left"].min() >= -1 and b["left"].max() <= 1
    # small changes of the picture, not a different one
    assert np.abs(a["left"] - b["left"]).mean() < 0.25
    assert np.array_equal(b["right"], cam.pair(7)["right"])  # a pure function of the index
    # a vignette darkens corners more than the centre
    from bi3d_model.train import camera_artifacts

    flat = np.full((64, 96, 3), 0.8, np.float32)
    for seed in range(20):
        out = camera_artifacts(np.random.default_rng(seed), flat, flat)["left"]
        assert out[0, 0].mean() <= out[32, 48].mean() + 0.02


def test_boundary_band_marks_both_sides_of_a_label_change():
    from bi3d_model.train import boundary_band

    target = torch.zeros(1, 1, 4, 20)
    target[..., 10:] = 1.0  # "closer" from column 10 on
    band = boundary_band(target, 3)[0, 0]
    assert band[:, 7:13].all(), band[0]
    assert not band[:, :7].any() and not band[:, 13:].any(), band[0]
    assert not boundary_band(torch.ones(1, 1, 4, 20), 3).any()


def test_boundary_weight_puts_the_loss_on_the_edge_band():
    from bi3d_model.train import weighted_bce

    target = torch.zeros(1, 1, 1, 20)
    target[..., 10:] = 1.0
    # right everywhere except two pixels beside the edge, which are confidently wrong
    logits = torch.where(target > 0, 4.0, -4.0)
    logits[..., 8:10] = 4.0
    plain = weighted_bce(logits, target, None)
    band = torch.zeros_like(target, dtype=torch.bool)
    band[..., 7:13] = True
    weighted = weighted_bce(logits, target, 1.0 + 3.0 * band.float())
    # the wrong pixels sit in the band, so weighting it raises their share of the (normalised) loss
    assert weighted > 1.5 * plain, (weighted, plain)
    # uniform weights change nothing
    assert torch.allclose(weighted_bce(logits, target, torch.full_like(target, 2.0)), plain)


def test_boundary_weighted_training_steps_run_and_report_the_band():
    torch.manual_seed(0)
    model = Bi3DJoint(TINY)
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    r = Recipe(config="tiny", batch=2, crop_height=96, crop_width=192, planes_per_sample=4, continuous_samples=0,
               binary_only_steps=0, boundary_weight=3.0, boundary_radius=4)
    data = iter(SyntheticStereo(96, 192, 192.0, seed=5))
    samples = [next(data) for _ in range(2)]
    batch = {k: torch.from_numpy(np.stack([s[k] for s in samples])) for k in ("left", "right", "disparity")}
    stats = train_step(model, opt, batch, r, 0, torch.Generator().manual_seed(0))
    assert np.isfinite(stats["loss"]) and 0.0 <= stats["band_acc"] <= 1.0, stats


def test_served_validation_scores_what_the_exported_bundle_answers(tmp_path):
    """`validate(served=...)` exports the weights with a bundle's serving additions and scores the served
    pipeline: its EPE is full mode's (the monotone AUC), its accuracy the bordered, filtered binary head's."""
    from bi3d_model.export import BundleSpec, export_bundle, serving_additions
    from bi3d_model.manifest import read_manifest
    from bi3d_model.pipeline import Bundle
    from bi3d_model.refine import GuidedFilter
    from bi3d_model.synth import SceneGenerator
    from bi3d_model.train import VALIDATION_SEED, validate

    torch.manual_seed(3)
    model = Bi3DJoint(TINY).eval()
    ref = tmp_path / "ref"
    export_bundle(BundleSpec.from_joint(model, "ref", "random", "n/a", "", GuidedFilter(4, 1e-3, 2).spec(), None, 8), ref)
    served = serving_additions(read_manifest(ref))
    assert served["guided_filter"]["radius"] == 4 and served["left_border"] == 8 and served["upscale"] is None
    scenes = [SceneGenerator(96, 192, 192.0).sample(VALIDATION_SEED + i) for i in range(2)]
    v = validate(model, scenes, None, served)
    bundle = Bundle(ref)
    epe = np.mean([
        np.abs(bundle.full(bundle.prepare(s["left"], s["right"])).disparity - s["disparity"])[np.isfinite(s["disparity"])].mean()
        for s in scenes
    ])
    # the same float32 errors, averaged in another order: equal to float32 rounding (relative 1e-6)
    assert abs(v["val_epe"] - epe) < 1e-6 * max(1.0, epe), (v["val_epe"], epe)
    # the training graphs (RegNet/DispRefine for EPE, no border or filter) answer differently
    plain = validate(model, scenes)
    assert abs(plain["val_epe"] - v["val_epe"]) > 1e-3
    assert 0.0 <= v["val_binary_acc"] <= 1.0 and 0.0 <= v["val_binary_acc_decidable"] <= 1.0


def test_training_through_the_guided_filter_lowers_the_filtered_loss():
    from bi3d_model.refine import GuidedFilter

    torch.manual_seed(0)
    model = Bi3DJoint(TINY)
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    r = Recipe(config="tiny", batch=2, crop_height=96, crop_width=192, planes_per_sample=4, continuous_samples=0,
               binary_only_steps=0)
    data = iter(SyntheticStereo(96, 192, 192.0, seed=5))
    samples = [next(data) for _ in range(2)]
    batch = {k: torch.from_numpy(np.stack([s[k] for s in samples])) for k in ("left", "right", "disparity")}
    gen = torch.Generator()
    gf = GuidedFilter(4, 1e-3, 2)
    losses = []
    for step in range(30):
        gen.manual_seed(0)
        losses.append(train_step(model, opt, batch, r, step, gen, gf)["bin_bce"])
    assert np.mean(losses[-5:]) < 0.8 * np.mean(losses[:3]), losses
    # the same weights, batch and planes: the filter changes what the refined term is taken on
    after = {}
    for name, f in (("plain", None), ("filtered", gf)):
        m = copy.deepcopy(model)
        gen.manual_seed(0)
        after[name] = train_step(m, torch.optim.Adam(m.parameters(), lr=0.0), batch, r, 0, gen, f)["bin_bce"]
    assert abs(after["plain"] - after["filtered"]) > 1e-3, after


def test_a_run_served_like_a_bundle_selects_on_its_pipeline_and_a_change_restarts_selection(tmp_path):
    from bi3d_model.export import BundleSpec, export_bundle
    from bi3d_model.refine import GuidedFilter
    from bi3d_model.train import train

    torch.manual_seed(3)
    ref = tmp_path / "ref"
    export_bundle(BundleSpec.from_joint(Bi3DJoint(TINY).eval(), "ref", "random", "n/a", "", GuidedFilter(4, 1e-3, 2).spec(),
                                        None, 8), ref)
    r = Recipe(config="tiny", steps=2, batch=2, crop_height=96, crop_width=192, validate_every=2, validation_scenes=2,
               checkpoint_every=2, workers=0, continuous_planes=(5, 7), full_range_every=0, binary_only_steps=0,
               monitor_dev=False, served_like=str(ref))
    first = train(r, tmp_path / "run", progress=False)
    assert first["best"]["step"] == 2 and np.isfinite(first["history"][0]["val_epe"])
    r.steps, r.served_like = 4, ""
    out = train(r, tmp_path / "run", resume=True, progress=False)
    assert out["stages"][-1]["from_step"] == 2 and out["stages"][-1]["recipe"]["served_like"] == ""
    assert out["best"]["step"] == 4  # the step-2 score measured another pipeline, so it does not compete
