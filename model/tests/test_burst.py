"""The GPU burst without a GPU: its pieces, its layout rule, its environment check, a dry run on the CPU
(resume, budget stop, the files that come back) and the way back (reassembly, export, the selection rule)."""

from __future__ import annotations

import hashlib
import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from bi3d_model import pieces
from bi3d_model.bi3d import Bi3DJoint
from bi3d_model.config import TINY
from bi3d_model.train import Recipe, SyntheticStereo, WeightAverage, read_checkpoint, save_checkpoint, train_step

REPO = Path(__file__).resolve().parents[2]
SHIPPED_CHECKPOINT = REPO / "model" / "checkpoints" / "bi3d-small-synth.pt"
SHIPPED_BUNDLE = REPO / "models" / "bi3d-small-synth"


def sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def test_pieces_reassemble_byte_exact_and_name_what_is_wrong(tmp_path):
    data = np.random.default_rng(0).bytes(2_500_000)
    m = pieces.split_bytes(data, tmp_path / "out", "blob", 1_000_000)
    assert [p["size"] for p in m["pieces"]] == [1_000_000, 1_000_000, 500_000]
    assert pieces.join(m, tmp_path / "out", tmp_path / "back").read_bytes() == data
    # exact multiples leave no empty last piece
    assert len(pieces.split_bytes(data[:2_000_000], tmp_path / "even", "blob", 1_000_000)["pieces"]) == 2
    # a damaged piece is named, and nothing is written where the file would go
    with open(tmp_path / "out" / "blob.001", "r+b") as f:
        f.seek(10)
        f.write(b"\0" if data[1_000_010] else b"\1")
    with pytest.raises(pieces.PiecesError, match=r"blob\.001: sha256 differs"):
        pieces.join(m, tmp_path / "out", tmp_path / "again")
    assert not (tmp_path / "again").exists()


def test_pieces_are_kept_across_runs_until_all_arrived(tmp_path):
    data = np.random.default_rng(1).bytes(300_000)
    pieces.split_bytes(data, tmp_path / "all", "blob", 100_000)
    manifest = tmp_path / "all" / "blob.json"
    store = tmp_path / "store"
    for i in range(3):  # each run carries the manifest and one piece
        run = tmp_path / f"run{i}"
        run.mkdir()
        shutil.copy(manifest, run)
        shutil.copy(tmp_path / "all" / f"blob.{i:03d}", run)
        left = pieces.receive(run / "blob.json", run, store)
        assert len(left) == 2 - i, left
    assert left == []
    assert pieces.join(pieces.read_manifest(store / "blob.json"), store, tmp_path / "back").read_bytes() == data


def test_the_shipped_training_state_splits_under_16_mib_and_reassembles_byte_exact(tmp_path):
    from bi3d_model.burst import OUTPUT_FILE_BYTES, STATE, write_state

    out = tmp_path / "out"
    out.mkdir()
    m = write_state(out, lambda p: shutil.copyfile(SHIPPED_CHECKPOINT, p), 1575)
    assert m["size"] == SHIPPED_CHECKPOINT.stat().st_size > OUTPUT_FILE_BYTES  # one file would not come back
    assert len(m["pieces"]) == 2 and all((out / p["name"]).stat().st_size < OUTPUT_FILE_BYTES for p in m["pieces"])
    back = pieces.join(pieces.read_manifest(out / f"{STATE}.json"), out, tmp_path / "state.pt")
    assert sha256(back) == sha256(SHIPPED_CHECKPOINT)
    assert read_checkpoint(back)["step"] == 1575


def test_the_shipped_training_state_resumes_on_the_burst_recipe():
    from bi3d_model.burst import BURST_SEED, BurstOptions, burst_recipe, resume_training

    ck = read_checkpoint(SHIPPED_CHECKPOINT)
    r = burst_recipe(ck, BurstOptions(out=Path("unused"), batch=32, planes=16), workers=15, bf16=True)
    # the stage-5 data carry over; the burst's crop, layout, seeds and selection replace the rest
    assert (r.uniform_planes, r.low_contrast, r.camera, r.continuous_planes) == (0.5, 0.3, 0.5, (5, 17))
    assert (r.crop_height, r.crop_width, r.batch, r.planes_per_sample, r.seed) == (288, 480, 32, 16, BURST_SEED)
    assert r.validation_offset == 7000 and r.epe_weight == 0.0002 and r.served_like == ""
    model, opt, average = resume_training(ck, r, torch.device("cpu"))
    assert len(opt.state) == len(list(model.parameters()))  # Adam's moments came along
    assert all(torch.equal(model.state_dict()[k], ck["state_dict"][k]) for k in ck["state_dict"])
    assert any(not torch.equal(average.state[k], ck["state_dict"][k]) for k in ck["state_dict"])


def test_the_layout_takes_every_pair_the_workers_make_then_the_most_planes_then_the_smallest_batch():
    from bi3d_model.burst import choose_layout

    gib = 2**30

    def probe(b, k, ms, mem):
        return {"batch": b, "planes": k, "ok": True, "step_s": ms / 1000, "peak_bytes": mem * gib}

    probes = [probe(16, 4, 40, 2), probe(16, 16, 100, 6), probe(32, 4, 60, 4), probe(32, 16, 180, 12),
              probe(64, 4, 100, 8), {"batch": 64, "planes": 16, "ok": False, "step_s": float("inf"), "peak_bytes": 80 * gib}]
    # data-bound (60 pairs/s): batch 16 takes them all even at 16 planes (160 pairs/s at 100 ms)
    slow = choose_layout(probes, 60.0, 40 * gib)
    assert (slow["batch"], slow["planes"]) == (16, 16), slow
    # 300 pairs/s: 16 planes keep up at neither batch; batch 32 keeps up at 8 (100 ms: 320/s), batch 16 only at 6
    fast = choose_layout(probes, 300.0, 40 * gib)
    assert (fast["batch"], fast["planes"]) == (32, 8), fast
    # GPU-bound: the most pairs a second (batch 64 x 4: 640/s) within 90 %, i.e. batch 64
    flood = choose_layout(probes, 10_000.0, 40 * gib)
    assert (flood["batch"], flood["planes"]) == (64, 4), flood
    # memory rules layouts out
    assert choose_layout(probes, 60.0, 3 * gib)["planes"] < 16
    with pytest.raises(ValueError):
        choose_layout([probes[-1]], 60.0, 40 * gib)


def test_the_layout_probe_times_train_step_on_a_copy_of_the_model():
    import time

    from bi3d_model.burst import choose_layout, probe_layouts

    torch.manual_seed(0)
    model = Bi3DJoint(TINY)
    before = {k: v.clone() for k, v in model.state_dict().items()}
    r = Recipe(config="tiny", crop_height=96, crop_width=96, continuous_samples=0, binary_only_steps=0, bf16_trunk=False)
    lines: list[str] = []
    # a peak over the cap (any peak is over -1) ends the larger batches after the first
    probes = probe_layouts(model, r, (1, 2), (2,), -1.0, time.monotonic() + 600, lines.append)
    assert [(p["batch"], p["planes"]) for p in probes] == [(1, 2)] and len(lines) == 1
    assert probes[0]["ok"] and probes[0]["step_s"] > 0
    assert all(torch.equal(before[k], v) for k, v in model.state_dict().items())  # the model itself is untouched
    chosen = choose_layout(probes, 1e9, float("inf"), plane_counts=(2,))
    assert (chosen["batch"], chosen["planes"]) == (1, 2)
    # out of time before the first size: nothing measured, and the layout rule says so
    assert probe_layouts(model, r, (1,), (2,), float("inf"), time.monotonic() - 1, lines.append) == []


def test_a_checkpoint_every_minute_but_not_just_before_the_last():
    from bi3d_model.burst import checkpoint_due

    assert checkpoint_due(now=61.0, due=60.0, reserve=10.0, deadline=480.0)
    assert not checkpoint_due(now=59.0, due=60.0, reserve=10.0, deadline=480.0)
    assert not checkpoint_due(now=470.0, due=460.0, reserve=10.0, deadline=480.0)  # the final one is 10 s away


def test_the_learning_rate_warms_up_and_decays_over_the_training_time():
    from bi3d_model.burst import BurstOptions, burst_lr

    o = BurstOptions(out=Path("unused"), lr=2e-4, lr_final=2e-5, warmup_fraction=0.1)
    assert burst_lr(0.0, o) < 0.1 * o.lr
    assert burst_lr(0.1, o) == pytest.approx(o.lr, rel=0.02)
    assert burst_lr(0.5, o) < burst_lr(0.2, o)
    assert burst_lr(1.0, o) == pytest.approx(o.lr_final, rel=0.02)


def test_the_environment_check_lists_everything_missing_in_seconds(tmp_path):
    # an interpreter without site-packages: no torch, numpy, Pillow or scikit-image
    bare = tmp_path / "python-bare"
    bare.write_text(f"#!/bin/sh\nexec {sys.executable} -S \"$@\"\n")
    bare.chmod(0o755)
    r = subprocess.run(["bash", str(REPO / "model" / "gpu-burst.sh"), "--out", str(tmp_path / "out")],
                       env={**os.environ, "PYTHON": str(bare)}, capture_output=True, text=True, timeout=60)
    assert r.returncode == 3, r.stderr
    for name in ("'torch'", "'numpy'", "'PIL'", "'skimage'"):
        assert name in r.stderr, r.stderr
    assert not (tmp_path / "out").exists()


def test_the_burst_needs_cuda_unless_told_cpu():
    from bi3d_model.machine import burst_problems

    assert burst_problems("cpu") == []
    if not torch.cuda.is_available():
        assert any(p.startswith("CUDA:") for p in burst_problems("cuda"))


def test_the_decision_is_the_model_cards_rule_and_a_tie_keeps_the_shipped_bundle():
    from bi3d_model.burst_return import decide

    shipped = {"val_binary_acc": 0.947, "val_binary_acc_decidable": 0.959, "val_epe": 6.5, "dev_binary_acc": 0.95}
    assert not decide(dict(shipped), shipped)[0]
    better_binary = {**shipped, "val_binary_acc_decidable": 0.961, "val_epe": 7.5}  # +0.2 points, +1 px: 0.9598 > 0.9577
    assert decide(better_binary, shipped)[0]
    better_dev_only = {**shipped, "dev_binary_acc": 0.99}
    assert not decide(better_dev_only, shipped)[0]  # the dev pairs never decide


def test_shipping_replaces_the_default_and_keeps_what_it_replaced(tmp_path):
    from bi3d_model.burst_return import ship

    new, old = tmp_path / "new", tmp_path / "models" / "default"
    new.mkdir()
    old.mkdir(parents=True)
    (new / "manifest.json").write_text("new")
    (old / "manifest.json").write_text("old")
    state, checkpoint = tmp_path / "state.pt", tmp_path / "checkpoints" / "default.pt"
    state.write_bytes(b"new state")
    checkpoint.parent.mkdir()
    checkpoint.write_bytes(b"old state")
    ship(new, state, tmp_path / "run", old, checkpoint)
    assert (old / "manifest.json").read_text() == "new" and checkpoint.read_bytes() == b"new state"
    assert (tmp_path / "run" / "replaced" / "default" / "manifest.json").read_text() == "old"
    assert (tmp_path / "run" / "replaced" / "default.pt").read_bytes() == b"old state"


def test_the_way_back_exports_with_the_makefiles_serving_additions():
    from bi3d_model.burst_return import shipped_serving

    make = (REPO / "Makefile").read_text()
    want = {k: re.search(rf"^{v} := (\S+)$", make, re.M).group(1)
            for k, v in (("guided-filter", "GUIDED_FILTER"), ("upscale", "UPSCALE"), ("left-border", "LEFT_BORDER"))}
    assert shipped_serving(SHIPPED_BUNDLE) == want


def _tiny_checkpoint(path: Path) -> None:
    """A tiny model's training state with an optimizer and a moving average, as a stage leaves it."""
    torch.manual_seed(0)
    model = Bi3DJoint(TINY)
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    r = Recipe(config="tiny", batch=2, crop_height=96, crop_width=192, planes_per_sample=2, continuous_planes=(5, 7),
               full_range_every=0, binary_only_steps=0, ema_decay=0.9, scene_scales=(1.0, 1.5), low_contrast=0.3)
    data = iter(SyntheticStereo(96, 192, 192.0, seed=5))
    samples = [next(data) for _ in range(2)]
    batch = {k: torch.from_numpy(np.stack([s[k] for s in samples])) for k in ("left", "right", "disparity")}
    train_step(model, opt, batch, r, 0, torch.Generator().manual_seed(0))
    save_checkpoint(path, model, opt, 40, r, {}, [], [{"from_step": 0}], WeightAverage(model, 0.9))


def test_a_cpu_dry_run_leaves_what_comes_back_and_the_way_back_scores_it(tmp_path):
    from bi3d_model.burst import OUTPUT_FILE_BYTES, OUTPUT_FILES

    start = tmp_path / "tiny.pt"
    _tiny_checkpoint(start)
    # one dev pair, cut small (monitored only, as the real ones): the top-left 96x192 of tsukuba
    from PIL import Image

    src, dev = REPO / "tests" / "data" / "middlebury2001_tsukuba", tmp_path / "dev"
    (dev / "tsukuba-corner").mkdir(parents=True)
    for name in ("left.png", "right.png"):
        Image.open(src / name).crop((0, 0, 192, 96)).save(dev / "tsukuba-corner" / name)
    np.save(dev / "tsukuba-corner" / "disp.npy", np.load(src / "disp.npy")[:96, :192])
    out = tmp_path / "came-back"
    budget_s = 30
    r = subprocess.run(
        ["bash", str(REPO / "model" / "gpu-burst.sh"), "--out", str(out), "--device", "cpu", "--checkpoint", str(start),
         "--budget-min", str(budget_s / 60), "--crop", "96x192", "--scene-scales", "1,1.5", "--batch", "2", "--planes", "2",
         "--workers", "1", "--validation-scenes", "1", "--validation-size", "96x96", "--dev-pairs", str(dev),
         "--checkpoint-every-s", "6", "--log-every-s", "2", "--piece-mib", "1"],
        env={**os.environ, "PYTHON": sys.executable}, capture_output=True, text=True, timeout=240)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]

    files = {f.name: f.stat().st_size for f in out.iterdir()}
    state_pieces = sorted(n for n in files if re.fullmatch(r"state\.pt\.\d{3}", n))
    assert set(files) == {"weights.pt", "state.pt.json", "burst.log", "validation.json", *state_pieces}, files
    assert len(state_pieces) >= 2 and len(files) <= OUTPUT_FILES
    assert max(files.values()) < OUTPUT_FILE_BYTES
    record = json.loads((out / "validation.json").read_text())
    assert record["stopped"] == "budget" and record["steps"] >= 1
    assert record["burst"]["from_step"] == 40  # resumed, not restarted
    assert record["start"]["val_binary_acc"] >= 0 and "dev_binary_acc" in record["start"]  # dev monitored
    assert record["history"] and all(h["step"] > 40 for h in record["history"])
    w = record["windows"][0]
    assert w["pairs_per_s"] > 0 and w["made_per_s"] > 0 and 0.0 <= w["gpu_wait_fraction"] <= 1.0
    log = (out / "burst.log").read_text()
    assert "waited on data" in log and "workers made" in log and "stopped (budget)" in log

    run = tmp_path / "run"
    untouched = tmp_path / "default"
    r = subprocess.run(
        [sys.executable, "-m", "bi3d_model", "burst-return", "--from", str(out), "--run", str(run), "--selection-scenes", "1",
         "--selection-size", "96x192", "--dev-pairs", str(dev), "--bundle-out", str(untouched / "bundle"),
         "--checkpoint-out", str(untouched / "state.pt")],
        cwd=REPO / "model", capture_output=True, text=True, timeout=240)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    decision = json.loads((run / "decision.json").read_text())
    manifest = json.loads((out / "state.pt.json").read_text())
    assert sha256(run / "state.pt") == manifest["sha256"]  # reassembled byte for byte
    state = read_checkpoint(run / "state.pt")
    assert state["step"] == 40 + record["steps"] and state["optimizer"] is not None
    assert state["stages"][-1]["burst"]["samples"] == record["trained"]["pairs"]
    bundle_manifest = json.loads((run / "bundle" / "manifest.json").read_text())
    assert bundle_manifest["heads"]["binary"]["guided_filter"]["radius"] == 12
    assert {t["left_border"]["margin"] for t in bundle_manifest["trunks"].values()} == {32}
    shipped_heads = json.loads((SHIPPED_BUNDLE / "manifest.json").read_text())["heads"]
    assert bundle_manifest["heads"].get("aggregated") == shipped_heads.get("aggregated")  # what requests get by default
    # a tiny model trained for seconds does not beat the shipped one, so nothing was replaced
    from bi3d_model.burst_return import decide

    assert decision["shipped"] is False and decide(decision["scores"]["burst"], decision["scores"]["shipped"])[0] is False
    assert "dev_binary_acc" in decision["scores"]["shipped"] and not untouched.exists()
