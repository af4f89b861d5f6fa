"""Docs that cannot rot: every fenced shell example in the README, docs/ and the model cards that talks
to the service (it names localhost:8000 or :8001) runs here against the real release binary on
loopback, in a scratch folder where `tests/` and `models/` are the repository's. Each curl call must
answer 2xx with the content type its `format=` (or route) promises, unless the line says what error it
shows (a comment `# -> 4xx` or `# -> 400`); each grpcurl call must exit 0. A new example is tested the
day it is written; an example that stops working fails `make test`."""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "tests"))
import release_server  # noqa: E402

DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md")), *sorted((ROOT / "models").glob("*/README.md")),
        ROOT / "deploy" / "README.md"]
FENCE = re.compile(r"^```(sh|bash|shell)\n(.*?)^```", re.S | re.M)
# what each format's answer is (the server's one table of encodings, api/src/request.rs)
CONTENT = {"png": "image/png", "confidence": "image/png", "color": "image/png", "labels": "image/png",
           "depth16": "image/png", "uncertainty16": "image/png", "npy": "application/x-npy",
           "depth": "application/x-npy", "uncertainty": "application/x-npy", "uncertainty_m": "application/x-npy",
           "json": "application/json", "pfm": "image/x-portable-floatmap", "ply": "application/x-ply"}
ROUTES = {"/v1/model": "application/json", "/v1/model/card": "text/markdown", "/metrics": "text/plain", "/readyz": "", "/healthz": "",
          "/openapi.json": "application/json", "/": "text/html"}


def examples() -> list[tuple[str, int, str]]:
    """(file, line, block) of every shell example that talks to the service."""
    out = []
    for doc in DOCS:
        if not doc.exists():
            continue
        text = doc.read_text()
        for m in FENCE.finditer(text):
            block = m.group(2)
            if re.search(r"localhost:800[01]", block):
                out.append((str(doc.relative_to(ROOT)), text[: m.start()].count("\n") + 1, block))
    return out


@pytest.fixture(scope="session")
def server():
    """The release binary on free loopback ports with the shipped model: (http, grpc) addresses."""
    with release_server.running(["--warmup", "288x384"], "docs") as addrs:
        yield addrs


# each call's URL, status and content type, written by the wrappers below
WRAPPERS = r'''
__n=0
curl() {
  __n=$((__n + 1))
  local url="" dump="" args=()
  while [ $# -gt 0 ]; do
    case "$1" in
      -D|--dump-header) dump=$2; shift 2; continue;;
      *localhost:8000*|*127.0.0.1:*) url="$1";;
    esac
    args+=("$1"); shift
  done
  local rc=0
  command curl -D "$CALLS/$__n.headers" "${args[@]}" || rc=$?
  printf '%s\n' "$url" > "$CALLS/$__n.url"
  # the example's own -D: its headers where it asked for them
  if [ "$dump" = - ]; then cat "$CALLS/$__n.headers"; elif [ -n "$dump" ]; then cp "$CALLS/$__n.headers" "$dump"; fi
  return $rc
}
# `cargo run --release -p PKG --bin NAME -- ARGS` runs the binary the test run built
cargo() {
  if [ "$1" = run ]; then
    local bin="" ; shift
    while [ $# -gt 0 ] && [ "$1" != -- ]; do [ "$1" = --bin ] && bin=$2; shift; done
    [ $# -gt 0 ] && shift
    "$BI3D_TARGET/release/$bin" "$@"
  else
    command cargo "$@"
  fi
}
grpcurl() {
  __n=$((__n + 1))
  command grpcurl "$@" > "$CALLS/$__n.grpc" || { echo "grpcurl $* failed" >&2; return 1; }
  cat "$CALLS/$__n.grpc"
}
'''


def expected_type(url: str) -> str | None:
    m = re.search(r"[?&]format=([a-z_0-9]+)", url)
    if "/depth" in url:
        return CONTENT[m.group(1)] if m else "image/png"
    path = re.sub(r"^https?://[^/]+", "", url).split("?")[0]
    return ROUTES.get(path)


@pytest.mark.parametrize("doc,line,block", examples(), ids=lambda v: str(v) if isinstance(v, int) else None)
def test_the_example_runs(server, tmp_path, doc, line, block):
    http, grpc = server
    work = tmp_path / "work"
    work.mkdir()
    for name in ("tests", "models"):
        (work / name).symlink_to(ROOT / name)
    calls = tmp_path / "calls"
    calls.mkdir()
    script = block.replace("localhost:8000", http).replace("localhost:8001", grpc)
    env = {**os.environ, "CALLS": str(calls), "BI3D_TARGET": str(ROOT / "target")}
    grpcurl_dir = os.environ.get("BI3D_GRPCURL_DIR")
    if grpcurl_dir:
        env["PATH"] = f"{grpcurl_dir}:{env['PATH']}"
    r = subprocess.run(["bash", "-c", "set -euo pipefail\n" + WRAPPERS + script], cwd=work, env=env,
                       capture_output=True, text=True, timeout=600)
    where = f"{doc}:{line}"
    assert r.returncode == 0, f"{where}: the example failed ({r.returncode}):\n{block}\nstderr: {r.stderr[-2000:]}"
    # an example line may say which error it shows: '# -> 400 ...'
    expected_errors = [int(x) for x in re.findall(r"#\s*->\s*(\d{3})", block)]
    ran = sorted(calls.glob("*.headers"), key=lambda p: int(p.stem))
    assert ran or list(calls.glob("*.grpc")), f"{where}: the example called nothing"
    for h in ran:
        head = h.read_text(errors="replace")
        statuses = re.findall(r"^HTTP/\S+ (\d{3})", head, re.M)
        assert statuses, f"{where}: no response to {h.with_suffix('.url').read_text().strip()}"
        status = int(statuses[-1])
        url = h.with_suffix(".url").read_text().strip()
        if status >= 400:
            assert status in expected_errors, f"{where}: {url} answered {status} (the example does not say it shows an error)"
            ctype = re.search(r"^content-type:\s*(\S+)", head, re.M | re.I)
            assert ctype and ctype.group(1).startswith("application/json"), f"{where}: {url}: an error without a JSON body"
            continue
        want = expected_type(url)
        if want:
            got = re.search(r"^content-type:\s*([^;\s]+)", head, re.M | re.I)
            assert got and got.group(1) == want, f"{where}: {url} answered {got and got.group(1)}, the docs promise {want}"


def test_the_docs_have_examples_and_every_format_is_known():
    found = examples()
    calls = sum(len(re.findall(r"^\s*(?:\S+\s*\|\s*)?(?:curl|grpcurl)\b|\|\s*grpcurl\b", b, re.M)) for _, _, b in found)
    assert len(found) >= 7 and calls >= 20, f"only {len(found)} examples ({calls} calls) talk to the service"
    # the formats the docs' examples ask for are the server's
    for doc, line, block in found:
        for f in re.findall(r"format=([a-z_0-9]+)", block):
            assert f in CONTENT, f"{doc}:{line}: format={f} is not one the server answers"
    assert json.dumps(CONTENT)
    assert shutil.which("bash")


def test_every_server_flag_is_in_the_configuration_reference():
    sys.path.insert(0, str(Path(__file__).parent))
    import config_doc

    text = config_doc.server_help()
    head, documented = config_doc.documented(config_doc.DOC.read_text())
    assert documented == config_doc.block(text), (
        "docs/configuration.md's --help block is not the binary's: run make docs-config")
    table = head.split("## Every flag")[0]
    missing = [f for f in config_doc.flags(text) if f"`{f}`" not in table]
    assert not missing, f"flags missing from docs/configuration.md's table: {missing}"
    assert len(config_doc.flags(text)) >= 40
