"""Convert the public NVlabs/Bi3D checkpoints into a bundle.

Checkpoints are `{"state_dict": ...}` saved from the top-level Bi3DNet module, keys as in the reference
(`featnet.`, `featnethr.`, `segnet.`, `refinenet.`, `refinenet3d.`). `refinenet.` is SegRefine in the
binary checkpoints and DispRefine in the continuous ones. The conversion is strict: every key of the
checkpoint must map onto the architecture, every parameter of the architecture must come from the
checkpoint, and every shape must match; the first key that does not fit is named in the error.

A binary and a continuous checkpoint combine into one bundle with separate trunks (their FeatNet and
SegNet weights differ), which the manifest records.
"""

from __future__ import annotations

import hashlib
import os
from pathlib import Path
from typing import Any, Mapping

import torch

from .bi3d import Bi3DBinary, Bi3DContinuous
from .config import PAPER, ModelConfig
from .export import BundleSpec, export_bundle

NVLABS_LICENCE = (
    "NVIDIA Source Code License for Bi3D (NVlabs/Bi3D LICENSE.md): non-commercial research and evaluation "
    "use only, and only with NVIDIA processors"
)


class ConversionError(ValueError):
    pass


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def load_state_dict(path: str | os.PathLike) -> dict[str, torch.Tensor]:
    p = Path(path)
    if not p.exists():
        raise ConversionError(f"{p}: no such checkpoint")
    try:
        ck = torch.load(p, map_location="cpu", weights_only=False)
    except Exception as e:  # corrupt or not a torch file
        raise ConversionError(f"{p}: cannot be read as a PyTorch checkpoint ({e})") from e
    if isinstance(ck, Mapping) and "state_dict" in ck:
        sd = ck["state_dict"]
    elif isinstance(ck, Mapping) and all(isinstance(v, torch.Tensor) for v in ck.values()):
        sd = ck
    else:
        raise ConversionError(f"{p}: expected a dict with a 'state_dict' entry")
    if not isinstance(sd, Mapping):
        raise ConversionError(f"{p}: 'state_dict' is not a mapping")
    keys = list(sd.keys())
    # A DataParallel-saved checkpoint has every key under "module."; that wrapper carries no weights.
    if keys and all(k.startswith("module.") for k in keys):
        sd = {k[len("module.") :]: v for k, v in sd.items()}
    return dict(sd)


def detect_variant(sd: Mapping[str, torch.Tensor]) -> str:
    if any(k.startswith("featnethr.") for k in sd) or "refinenet.classif1.weight" in sd:
        return "binary"
    if any(k.startswith("refinenet3d.") for k in sd):
        return "continuous3d"
    if any(k.startswith("refinenet.residual_astrous_blocks.") for k in sd):
        return "continuous2d"
    raise ConversionError("cannot tell the checkpoint variant: no featnethr./refinenet.classif1 (binary) "
                          "and no refinenet.residual_astrous_blocks. (continuous) keys")


def load_strict(model: torch.nn.Module, sd: Mapping[str, torch.Tensor], source: str) -> None:
    expected = model.state_dict()
    for key, value in sd.items():
        if key not in expected:
            raise ConversionError(f"{source}: key {key!r} does not exist in the {type(model).__name__} architecture")
        if not isinstance(value, torch.Tensor):
            raise ConversionError(f"{source}: key {key!r} is not a tensor")
        if tuple(value.shape) != tuple(expected[key].shape):
            raise ConversionError(
                f"{source}: key {key!r} has shape {tuple(value.shape)}, the architecture needs {tuple(expected[key].shape)}"
            )
    for key in expected:
        if key not in sd:
            raise ConversionError(f"{source}: key {key!r} is missing from the checkpoint")
    model.load_state_dict({k: v.float() for k, v in sd.items()}, strict=True)


def convert(
    binary: str | os.PathLike | None,
    continuous: str | os.PathLike | None,
    out_dir: str | os.PathLike,
    cfg: ModelConfig = PAPER,
    name: str | None = None,
) -> dict[str, Any]:
    if binary is None and continuous is None:
        raise ConversionError("give a binary checkpoint, a continuous checkpoint, or both")
    sources = []
    bmodel = cmodel = None
    if binary is not None:
        sd = load_state_dict(binary)
        v = detect_variant(sd)
        if v != "binary":
            raise ConversionError(f"{binary}: --binary expects a binary checkpoint, this one is {v}")
        bmodel = Bi3DBinary(cfg)
        load_strict(bmodel, sd, str(binary))
        sources.append(f"{Path(binary).name} (sha256 {_sha256(Path(binary))[:16]})")
    if continuous is not None:
        sd = load_state_dict(continuous)
        v = detect_variant(sd)
        if v == "binary":
            raise ConversionError(f"{continuous}: --continuous expects a continuous checkpoint, this one is binary")
        cmodel = Bi3DContinuous(cfg, "3d" if v == "continuous3d" else "2d")
        load_strict(cmodel, sd, str(continuous))
        sources.append(f"{Path(continuous).name} (sha256 {_sha256(Path(continuous))[:16]})")
    spec = BundleSpec(
        cfg=cfg,
        binary=bmodel,
        continuous=cmodel,
        name=name or Path(out_dir).name,
        weights="NVlabs/Bi3D checkpoints: " + ", ".join(sources),
        licence=NVLABS_LICENCE,
        description="Public Bi3D weights converted by bi3d_model.convert",
    )
    return export_bundle(spec, out_dir)
