#!/usr/bin/env python3
"""Copy ONNX Runtime's shared libraries out of an onnxruntime(-gpu) wheel.

Used by the `onnxruntime` stage of deploy/docker/Dockerfile.{cpu,cuda}:

    extract_ort_libs.py WHEEL DEST_DIR --require libonnxruntime.so.1.31.1 [--require ...]

Every `onnxruntime/capi/libonnxruntime*.so*` member is written to DEST_DIR (mode 0755): the core
library plus, in the GPU wheel, libonnxruntime_providers_{shared,cuda,tensorrt}.so. The core
library has RUNPATH $ORIGIN and dlopens the provider libraries from its own directory, so they
must stay side by side. The Python bindings (onnxruntime_pybind11_state*.so) are skipped.
Fails if a --require'd file is not in the wheel, so a renamed library breaks the image build
instead of the server's start-up.
"""

from __future__ import annotations

import argparse
import fnmatch
import os
import shutil
import sys
import zipfile

PATTERN = "onnxruntime/capi/libonnxruntime*.so*"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("wheel")
    ap.add_argument("dest")
    ap.add_argument("--require", action="append", default=[], help="file name that must be extracted")
    args = ap.parse_args()

    os.makedirs(args.dest, exist_ok=True)
    written = []
    with zipfile.ZipFile(args.wheel) as whl:
        for info in whl.infolist():
            if info.is_dir() or not fnmatch.fnmatch(info.filename, PATTERN):
                continue
            name = os.path.basename(info.filename)
            target = os.path.join(args.dest, name)
            with whl.open(info) as src, open(target + ".tmp", "wb") as dst:
                shutil.copyfileobj(src, dst, 1 << 20)
            os.chmod(target + ".tmp", 0o755)
            os.replace(target + ".tmp", target)
            written.append((name, info.file_size))

    for name, size in sorted(written):
        print(f"{os.path.join(args.dest, name)}  {size / 2**20:.1f} MiB")
    missing = sorted(set(args.require) - {name for name, _ in written})
    if missing:
        print(f"error: {args.wheel} has no {', '.join(missing)} in onnxruntime/capi/", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
