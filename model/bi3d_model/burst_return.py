"""The way back from a GPU burst: verify what came back, export it, score it the way the default was
chosen, and ship it only if it wins.

    python -m bi3d_model burst-return --from DIR      # DIR: the burst's folder as it came back

1. The training state is reassembled from its pieces (every piece and the whole checked against the
   sha256 of `state.pt.json`) into the run folder (runs/burst/<start>-<step>/state.pt).
2. `weights.pt` (the burst's best) is exported as `make train-default` exports the default: the
   guided filter, upscale rule and left border of the shipped bundle (the Makefile's GUIDED_FILTER,
   UPSCALE, LEFT_BORDER, which `make burst-return` passes); the shipped bundle's aggregated head
   (`heads.aggregated`) is carried over as it is.
3. The selection rule of the model card, fixed before any burst ran: 96 held-out synthetic scenes of
   their own (seeds VALIDATION_SEED + 5000..5095, which nothing trains, tunes or picks a checkpoint on;
   384x640), served as a request is (the exported graphs through the served pipeline: left border,
   guided filter, full mode's monotone AUC), score = decidable binary accuracy - 0.0002 x EPE px. The
   shipped bundle is scored on the same scenes in the same sitting. The dev pairs are scored too and
   reported, never used to decide.
4. If the burst's bundle scores higher, it replaces models/bi3d-small-synth and the reassembled state
   replaces model/checkpoints/bi3d-small-synth.pt (the replaced files are kept in the run folder);
   otherwise both stay and decision.json says why.
"""

from __future__ import annotations

import argparse
import json
import shutil
import time
from pathlib import Path
from typing import Any

from . import pieces
from .burst import STATE, VALIDATION, WEIGHTS, held_out_scenes, scene_fingerprint, write_json

REPO = Path(__file__).resolve().parents[2]
# the model card's rule (`python -m bi3d_model burst-return` takes the scene count and size for dry runs)
SELECTION_OFFSET = 5000
SELECTION_SCENES = 96
SELECTION_SIZE = (384, 640)
SELECTION_EPE_WEIGHT = 0.0002


def reassemble_state(came_back: Path, run: Path) -> tuple[Path | None, str]:
    """-> (the reassembled state.pt, what happened). None when the pieces are not all there intact
    (a run killed while writing them): the burst's weights.pt is still whole and usable."""
    manifest = came_back / f"{STATE}.json"
    if not manifest.exists():
        return None, f"no {manifest.name}: the burst was stopped while writing its state; weights.pt alone came back whole"
    try:
        m = pieces.read_manifest(manifest)
        path = pieces.join(m, came_back, run / STATE)
    except pieces.PiecesError as e:
        return None, f"state not reassembled: {e}"
    return path, f"{STATE}: {len(m['pieces'])} pieces, {m['size']} bytes, sha256 {m['sha256'][:16]}... verified (step {m.get('step')})"


def decide(candidate: dict[str, float], shipped: dict[str, float], epe_weight: float = SELECTION_EPE_WEIGHT) -> tuple[bool, str]:
    """The rule: ship only on a higher score on the selection scenes (a tie keeps the shipped bundle)."""
    from .train import selection_score

    c, s = selection_score(candidate, epe_weight), selection_score(shipped, epe_weight)
    figures = (f"burst {c:.4f} (binary {candidate['val_binary_acc'] * 100:.2f} %, decidable "
               f"{candidate['val_binary_acc_decidable'] * 100:.2f} %, EPE {candidate['val_epe']:.2f} px) vs shipped {s:.4f} "
               f"(binary {shipped['val_binary_acc'] * 100:.2f} %, decidable {shipped['val_binary_acc_decidable'] * 100:.2f} %, "
               f"EPE {shipped['val_epe']:.2f} px)")
    if c > s:
        return True, f"the burst's bundle wins on the selection scenes: {figures}"
    return False, f"the burst's bundle does not beat the shipped one on the selection scenes: {figures}"


def export_candidate(weights: Path, out: Path, serving: dict[str, str], description: str) -> None:
    """`python -m bi3d_model export` as `make train-default` runs it on its best checkpoint."""
    from .__main__ import main

    args = ["export", "--weights", str(weights), "--out", str(out), "--name", "bi3d-small-synth", "--description", description]
    for flag in ("guided-filter", "upscale", "left-border"):
        if serving.get(flag):
            args += [f"--{flag}", serving[flag]]
    if main(args) != 0:
        raise RuntimeError(f"export of {weights} failed")


def shipped_serving(bundle: Path) -> dict[str, str]:
    """The shipped bundle's serving additions as `export` flags (the values `make train-default` passes)."""
    from .export import serving_additions
    from .manifest import read_manifest

    s = serving_additions(read_manifest(bundle))
    gf, up = s["guided_filter"], s["upscale"]
    return {"guided-filter": f"{gf['radius']},{gf['eps']},{gf['subsample']}" if gf else "",
            "upscale": f"{up['reference_pixels']},{up['max_factor']}" if up else "",
            "left-border": "" if s["left_border"] is None else str(s["left_border"])}


def carry_aggregated(baseline: Path, bundle: Path) -> dict | None:
    """The baseline's aggregated head (`heads.aggregated`: the SGM parameters and the modes that read it
    by default) onto the exported bundle, so that shipping it changes the weights and nothing of what a
    request gets by default. Its parameters were tuned on the baseline's confidences (`tune-sgm` can
    tune them again for the new weights). -> the spec carried, or None where the baseline has none."""
    from .export import set_aggregated
    from .manifest import read_manifest, write_manifest

    heads = read_manifest(baseline)["heads"]
    spec = dict(heads.get("aggregated") or {})
    if not spec:
        return None
    modes, chosen = spec.pop("default_modes", []), spec.pop("chosen", "")
    spec.pop("uncertainty_scale", None)
    set_aggregated(bundle, spec, modes, chosen)
    # each head's sigma scale too (fit-uncertainty's, on the baseline's confidences), so sigma means
    # what it meant
    m = read_manifest(bundle)
    for name, head in heads.items():
        if "uncertainty_scale" in head and name in m["heads"]:
            m["heads"][name]["uncertainty_scale"] = head["uncertainty_scale"]
    write_manifest(bundle, m)
    return m["heads"]["aggregated"]


def ship(bundle: Path, state: Path, run: Path, bundle_dest: Path, checkpoint_dest: Path) -> None:
    """Replace the default bundle and training state; what they replace goes to run/replaced/."""
    keep = run / "replaced"
    keep.mkdir(parents=True, exist_ok=True)
    staged = bundle_dest.with_name(bundle_dest.name + ".incoming")
    shutil.rmtree(staged, ignore_errors=True)
    shutil.copytree(bundle, staged)
    if bundle_dest.exists():
        shutil.move(str(bundle_dest), str(keep / bundle_dest.name))
    staged.rename(bundle_dest)
    if checkpoint_dest.exists():
        shutil.copy2(checkpoint_dest, keep / checkpoint_dest.name)
    checkpoint_dest.parent.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(state, checkpoint_dest.with_suffix(".incoming"))
    checkpoint_dest.with_suffix(".incoming").replace(checkpoint_dest)


def burst_return(a: argparse.Namespace) -> dict[str, Any]:
    from .train import dev_pairs, read_checkpoint, validate_bundle

    came_back = Path(a.came_back)
    weights = came_back / WEIGHTS
    if not weights.exists():
        raise FileNotFoundError(f"{weights}: the burst left no weights (see its burst.log)")
    record = json.loads((came_back / VALIDATION).read_text()) if (came_back / VALIDATION).exists() else {}
    ck = read_checkpoint(weights)
    step = int(ck["step"])
    run = Path(a.run) if a.run else REPO / "runs" / "burst" / f"{time.strftime('%Y%m%d-%H%M%S')}-step{step}"
    run.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(weights, run / WEIGHTS)
    for name in (VALIDATION, "burst.log"):
        if (came_back / name).exists():
            shutil.copyfile(came_back / name, run / name)
    state, state_note = reassemble_state(came_back, run)
    print(state_note)
    burst = record.get("burst", {})
    here = scene_fingerprint()
    same_scenes = burst.get("scene_fingerprint") == here
    if burst and not same_scenes:
        print(f"note: the GPU machine generated other scenes than here (fingerprint {burst.get('scene_fingerprint')} vs {here}):"
              " its in-run validation figures do not compare with figures made here; the decision below uses scenes made here")

    bundle = run / "bundle"
    serving = {"guided-filter": a.guided_filter, "upscale": a.upscale, "left-border": a.left_border}
    if not all(serving.values()):
        serving = {k: v or shipped_serving(Path(a.baseline))[k] for k, v in serving.items()}
    trained = record.get("trained", {})
    description = (f"Bi3D (CVPR 2020) config {ck['config']['name']}, trained on synthetic stereo only: the 5 CPU stages of "
                   f"make train-default and train-stage5, then a GPU burst ({burst.get('gpu') or 'a CPU dry run'}, "
                   f"{trained.get('seconds', 0) / 60:.1f} min, {record.get('steps', '?')} steps of batch "
                   f"{record.get('layout', {}).get('batch', '?')}) to step {step}; binary head is the product, see the README model card")
    export_candidate(run / WEIGHTS, bundle, serving, description)
    if carry_aggregated(Path(a.baseline), bundle) is not None:
        print(f"{bundle}: the aggregated head of {a.baseline} carried over (the default of its modes stays)")

    size = tuple(int(x) for x in a.selection_size.lower().split("x"))
    t = time.monotonic()
    scenes = held_out_scenes(size, SELECTION_OFFSET, a.selection_scenes, processes=a.processes)
    dev = dev_pairs(root=a.dev_pairs) if a.dev_pairs else None
    print(f"selection: {len(scenes)} held-out scenes at {size[0]}x{size[1]} (seeds +{SELECTION_OFFSET}..), "
          f"dev pairs {len(dev or [])} (monitored), rendered in {time.monotonic() - t:.0f} s")
    scores = {}
    for name, path in (("burst", bundle), ("shipped", Path(a.baseline))):
        t = time.monotonic()
        scores[name] = validate_bundle(path, scenes, dev, threads=a.threads)
        v = scores[name]
        print(f"{name:8s} binary {v['val_binary_acc'] * 100:.2f} %  decidable {v['val_binary_acc_decidable'] * 100:.2f} %  "
              f"EPE {v['val_epe']:.2f} px" + (f"  | dev binary {v['dev_binary_acc'] * 100:.2f} % (monitored)" if dev else "")
              + f"  ({time.monotonic() - t:.0f} s)")
    ship_it, why = decide(scores["burst"], scores["shipped"])
    if ship_it and state is None:
        why += "; not shipped all the same: the training state did not come back whole (" + state_note + ")"
        ship_it = False
    if ship_it and (a.selection_scenes, size) != (SELECTION_SCENES, SELECTION_SIZE) and \
            Path(a.bundle_out).resolve() == (REPO / "models" / "bi3d-small-synth").resolve():
        why += f"; not shipped: {a.selection_scenes} scenes at {size[0]}x{size[1]} is not the model card's rule (a dry run)"
        ship_it = False
    if ship_it and a.no_ship:
        why += "; not shipped (--no-ship)"
        ship_it = False
    if ship_it:
        ship(bundle, state, run, Path(a.bundle_out), Path(a.checkpoint_out))
        why += f"; shipped: {a.bundle_out} and {a.checkpoint_out} replaced (the old ones are in {run / 'replaced'})"
        (run / "shipped").write_text(a.bundle_out + "\n")
    else:
        why += f"; the burst's bundle stays in {bundle}"
    decision = {"shipped": ship_it, "why": why, "rule": {"scenes": a.selection_scenes, "offset": SELECTION_OFFSET,
                "size": list(size), "epe_weight": SELECTION_EPE_WEIGHT, "served": serving},
                "scores": scores, "state": state_note, "same_scenes_as_gpu": same_scenes, "step": step, "run": str(run),
                "burst": {k: record.get(k) for k in ("burst", "layout", "trained", "steps", "stopped", "best", "start")}}
    write_json(run / "decision.json", decision)
    print(why)
    return decision
