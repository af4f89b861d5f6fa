"""Reading and writing a bundle's `manifest.json` (no torch needed: the reference pipeline uses this)."""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

FORMAT = "bi3d-bundle"
FORMAT_VERSION = 1


def write_manifest(bundle_dir: str | os.PathLike, manifest: dict[str, Any]) -> None:
    path = Path(bundle_dir) / "manifest.json"
    path.write_text(json.dumps(manifest, indent=2, sort_keys=False) + "\n")


def read_manifest(bundle_dir: str | os.PathLike) -> dict[str, Any]:
    m = json.loads((Path(bundle_dir) / "manifest.json").read_text())
    if m.get("format") != FORMAT:
        raise ValueError(f"{bundle_dir}: not a {FORMAT} (format={m.get('format')!r})")
    if m.get("format_version") != FORMAT_VERSION:
        raise ValueError(f"{bundle_dir}: format_version {m.get('format_version')} is not {FORMAT_VERSION}")
    return m
