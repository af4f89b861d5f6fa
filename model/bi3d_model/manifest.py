"""Reading and writing a bundle's `manifest.json` (no torch needed: the reference pipeline uses this)."""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

FORMAT = "bi3d-bundle"
# 2: a trunk may name a `pair_graph` run after FeatNet once per pair (the matching cost) and the
# `pair_inputs` of it SegNet takes; the continuous head may name a `paper_graph` (cdf="paper").
# A reader of 2 reads 1 too.
FORMAT_VERSION = 2
READABLE_VERSIONS = (1, 2)


def write_manifest(bundle_dir: str | os.PathLike, manifest: dict[str, Any]) -> None:
    path = Path(bundle_dir) / "manifest.json"
    path.write_text(json.dumps(manifest, indent=2, sort_keys=False) + "\n")


def read_manifest(bundle_dir: str | os.PathLike) -> dict[str, Any]:
    m = json.loads((Path(bundle_dir) / "manifest.json").read_text())
    if m.get("format") != FORMAT:
        raise ValueError(f"{bundle_dir}: not a {FORMAT} (format={m.get('format')!r})")
    if m.get("format_version") not in READABLE_VERSIONS:
        raise ValueError(f"{bundle_dir}: format_version {m.get('format_version')} is not one of {READABLE_VERSIONS}")
    return m
