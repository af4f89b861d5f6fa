"""The GPU check's luggage (deploy/gpu-pieces.sh) split, carried one piece per run, and unpacked byte-exact,
with stand-in files for the binaries and the 284 MB CUDA provider (nothing is built or downloaded)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]


def test_the_gpu_check_pieces_travel_one_per_run_and_unpack_byte_exact(tmp_path):
    r = subprocess.run(["bash", str(REPO / "deploy" / "gpu-pieces.sh"), "selftest", "--work", str(tmp_path)],
                       env={**os.environ, "PYTHON": sys.executable}, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    assert "a damaged one refused, reassembled, unpacked and byte-exact" in r.stdout
    manifest = json.loads((tmp_path / "pieces" / "gpu-check.tar.xz.json").read_text())
    assert len(manifest["pieces"]) >= 3 and all(p["size"] <= 1 << 20 for p in manifest["pieces"])
    unpacked = tmp_path / "store" / "unpacked"
    # every file the archive holds was checked against the sha256 written before packing
    listed = {line.split(maxsplit=1)[1].strip() for line in (unpacked / "CONTENTS.sha256").read_text().splitlines()}
    assert "./ort/libonnxruntime_providers_cuda.so" in listed and "./bin/bi3d-server" in listed
    assert "./model/manifest.json" in listed
