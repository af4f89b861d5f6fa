"""The release `bi3d-server` on free loopback ports with the shipped bundle, for the Python suites
(tests/ui, tests/docs): started, waited on until `/readyz` answers 200, and stopped."""

from __future__ import annotations

import contextlib
import os
import re
import subprocess
import tempfile
import threading
import time
import urllib.request
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def ort_lib() -> str:
    lib = os.environ.get("ORT_DYLIB_PATH")
    if lib:
        return lib
    found = sorted((ROOT / ".cache" / "onnxruntime").glob("libonnxruntime.so.*"))
    assert found, "no ONNX Runtime library: run make ort (or set ORT_DYLIB_PATH)"
    return str(found[-1])


@contextlib.contextmanager
def running(args: list[str], what: str, ready_s: float = 240, log_filter: str = "warn"):
    """The server with `args` (besides its addresses and the bundle): yields (http, grpc) as
    host:port (grpc None when `--grpc-addr off` is among the args)."""
    binary = ROOT / "target" / "release" / "bi3d-server"
    assert binary.exists(), f"{binary} is missing: cargo build --release -p bi3d-server"
    log = tempfile.NamedTemporaryFile(prefix=f"bi3d-{what}-server-", suffix=".log", delete=False)
    grpc = [] if "--grpc-addr" in args else ["--grpc-addr", "127.0.0.1:0"]
    proc = subprocess.Popen(
        [str(binary), "--http-addr", "127.0.0.1:0", *grpc, "--execution-provider", "cpu",
         "--model", str(ROOT / "models" / "bi3d-small-synth"), *args],
        stdout=subprocess.PIPE, stderr=log, text=True,
        env={**os.environ, "ORT_DYLIB_PATH": ort_lib(), "BI3D_LOG": log_filter},
    )
    addrs = None
    for line in proc.stdout:
        m = re.match(r"bi3d-server listening .*http=(\S+)(?: grpc=(\S+))?", line)
        if m:
            addrs = (m.group(1), m.group(2))
            break
    # keep reading its stdout so the server never blocks on a full pipe
    threading.Thread(target=lambda: [None for _ in proc.stdout], daemon=True).start()
    try:
        assert addrs, f"the server did not start; see {log.name}"
        deadline = time.time() + ready_s
        while True:
            try:
                with urllib.request.urlopen(f"http://{addrs[0]}/readyz", timeout=5) as r:
                    if r.status == 200:
                        break
            except OSError:
                pass
            assert time.time() < deadline, f"the server was not ready in {ready_s:.0f} s; see {log.name}"
            time.sleep(0.3)
        yield addrs
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            proc.kill()
