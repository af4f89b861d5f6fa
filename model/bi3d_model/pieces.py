"""Files cut into pieces that fit a transfer limit, and put back together byte for byte.

A GPU machine is reached through transfers with limits on each file (16 MiB back from it) and on what
travels with one run (64 MiB with the repository). The GPU burst's training state and the GPU check's
libraries are larger, so both go as pieces with a manifest (JSON) that records every piece's size and
sha256 and the whole file's, so that a missing, truncated or stale piece is named rather than
unpacked. Standard library only: the GPU machine's own python3 runs this with nothing installed.

    python -m bi3d_model.pieces split FILE --out DIR --max-mib 30          # DIR/NAME.000 ... + DIR/NAME.json
    python -m bi3d_model.pieces receive DIR/NAME.json --from DIR --store /tmp/STORE   # keep what arrived
    python -m bi3d_model.pieces join /tmp/STORE/NAME.json --out FILE       # verify and reassemble
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import shutil
import sys
from pathlib import Path
from typing import Any, BinaryIO, Iterable

MIB = 1 << 20
MANIFEST_FORMAT = "bi3d-pieces"
_CHUNK = 4 * MIB


class PiecesError(RuntimeError):
    """A piece or the reassembled file does not match its manifest (the message says which and how)."""


def sha256_file(path: str | os.PathLike) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(_CHUNK), b""):
            h.update(block)
    return h.hexdigest()


def piece_name(name: str, index: int) -> str:
    return f"{name}.{index:03d}"


def manifest_path(folder: str | os.PathLike, name: str) -> Path:
    return Path(folder) / f"{name}.json"


def _write_atomic(path: Path, data: bytes) -> None:
    """Written beside its final name and renamed, so an interrupted write never leaves a half file there."""
    tmp = path.with_name(f".{path.name}.partial")
    tmp.write_bytes(data)
    os.replace(tmp, path)


def split_stream(src: BinaryIO, out_dir: str | os.PathLike, name: str, max_bytes: int,
                 extra: dict[str, Any] | None = None) -> dict[str, Any]:
    """Cut `src` into `name.000`, `name.001`, ... of at most `max_bytes` each in `out_dir`, then write the
    manifest `name.json` last (a reader that finds the manifest finds every piece it names)."""
    if max_bytes < 1:
        raise ValueError(f"pieces must hold at least one byte, got max_bytes={max_bytes}")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    whole = hashlib.sha256()
    pieces: list[dict[str, Any]] = []
    size = 0
    while True:
        h = hashlib.sha256()
        n = 0
        path = out / piece_name(name, len(pieces))
        with open(path, "wb") as f:
            while n < max_bytes:
                block = src.read(min(_CHUNK, max_bytes - n))
                if not block:
                    break
                f.write(block)
                h.update(block)
                whole.update(block)
                n += len(block)
        if n == 0 and pieces:
            path.unlink()
            break
        pieces.append({"name": path.name, "size": n, "sha256": h.hexdigest()})
        size += n
        if n < max_bytes:
            break
    manifest = {"format": MANIFEST_FORMAT, "name": name, "size": size, "sha256": whole.hexdigest(),
                "max_piece_bytes": max_bytes, "pieces": pieces, **(extra or {})}
    _write_atomic(manifest_path(out, name), (json.dumps(manifest, indent=1) + "\n").encode())
    return manifest


def split_file(path: str | os.PathLike, out_dir: str | os.PathLike, max_bytes: int, name: str | None = None,
               extra: dict[str, Any] | None = None) -> dict[str, Any]:
    with open(path, "rb") as f:
        return split_stream(f, out_dir, name or Path(path).name, max_bytes, extra)


def split_bytes(data: bytes, out_dir: str | os.PathLike, name: str, max_bytes: int,
                extra: dict[str, Any] | None = None) -> dict[str, Any]:
    import io

    return split_stream(io.BytesIO(data), out_dir, name, max_bytes, extra)


def read_manifest(path: str | os.PathLike) -> dict[str, Any]:
    try:
        m = json.loads(Path(path).read_text())
    except (OSError, ValueError) as e:
        raise PiecesError(f"{path}: no readable pieces manifest ({e})") from None
    if m.get("format") != MANIFEST_FORMAT or not isinstance(m.get("pieces"), list):
        raise PiecesError(f"{path}: not a {MANIFEST_FORMAT} manifest")
    return m


def piece_problem(path: Path, entry: dict[str, Any]) -> str | None:
    """Why the file at `path` is not the piece `entry` describes (None: it is)."""
    if not path.is_file():
        return f"{entry['name']}: missing"
    size = path.stat().st_size
    if size != entry["size"]:
        return f"{entry['name']}: {size} bytes, the manifest says {entry['size']}"
    if sha256_file(path) != entry["sha256"]:
        return f"{entry['name']}: sha256 differs from the manifest's"
    return None


def missing_pieces(manifest: dict[str, Any], folder: str | os.PathLike) -> list[str]:
    """The problems of the pieces in `folder` against the manifest, one line each (empty: all there)."""
    return [p for e in manifest["pieces"] if (p := piece_problem(Path(folder) / e["name"], e)) is not None]


def join(manifest: dict[str, Any], folder: str | os.PathLike, out: str | os.PathLike) -> Path:
    """Reassemble the pieces in `folder` into `out`, verifying every piece and the whole; `out` appears
    only once the whole file's sha256 matched (an earlier file of that name is left as it was)."""
    problems = missing_pieces(manifest, folder)
    if problems:
        raise PiecesError("cannot reassemble " + manifest["name"] + ": " + "; ".join(problems))
    dest = Path(out)
    dest.parent.mkdir(parents=True, exist_ok=True)
    tmp = dest.with_name(f".{dest.name}.partial")
    h = hashlib.sha256()
    with open(tmp, "wb") as f:
        for e in manifest["pieces"]:
            with open(Path(folder) / e["name"], "rb") as src:
                for block in iter(lambda: src.read(_CHUNK), b""):
                    h.update(block)
                    f.write(block)
    if h.hexdigest() != manifest["sha256"] or tmp.stat().st_size != manifest["size"]:
        tmp.unlink()
        raise PiecesError(f"{manifest['name']}: the reassembled file's sha256 differs from the manifest's")
    os.replace(tmp, dest)
    return dest


def receive(manifest_file: str | os.PathLike, arrived: str | os.PathLike, store: str | os.PathLike) -> list[str]:
    """Keep in `store` every piece of the manifest that arrived in `arrived` intact (one run carries some,
    the next run others), with the manifest beside them; -> the pieces still missing from the store.
    A piece that arrived damaged is not kept and stays missing."""
    m = read_manifest(manifest_file)
    st = Path(store)
    st.mkdir(parents=True, exist_ok=True)
    kept = manifest_path(st, m["name"])
    if kept.exists() and read_manifest(kept)["sha256"] != m["sha256"]:
        # pieces of another version of the file: start over rather than mix them
        for e in read_manifest(kept)["pieces"]:
            (st / e["name"]).unlink(missing_ok=True)
    shutil.copyfile(manifest_file, kept)
    left = []
    for e in m["pieces"]:
        src, dst = Path(arrived) / e["name"], st / e["name"]
        if piece_problem(dst, e) is None:
            continue
        problem = piece_problem(src, e)
        if problem is None:
            tmp = dst.with_name(f".{dst.name}.partial")
            shutil.copyfile(src, tmp)
            os.replace(tmp, dst)
        elif src.exists():
            left.append(f"{problem} (arrived damaged: not kept)")
        else:
            left.append(f"{e['name']}: not yet carried")
    return left


def _cmd_split(a: argparse.Namespace) -> int:
    m = split_file(a.file, a.out, int(a.max_mib * MIB), a.name)
    print(json.dumps({"name": m["name"], "size": m["size"], "pieces": len(m["pieces"]),
                      "manifest": str(manifest_path(a.out, m["name"]))}))
    return 0


def _cmd_receive(a: argparse.Namespace) -> int:
    left = receive(a.manifest, a.arrived, a.store)
    m = read_manifest(a.manifest)
    have = len(m["pieces"]) - len(left)
    print(f"{m['name']}: {have} of {len(m['pieces'])} pieces stored in {a.store}")
    for line in left:
        print(f"  still missing: {line}")
    return 0 if not left else 10


def _cmd_join(a: argparse.Namespace) -> int:
    m = read_manifest(a.manifest)
    try:
        out = join(m, Path(a.manifest).parent, a.out)
    except PiecesError as e:
        print(f"pieces: {e}", file=sys.stderr)
        return 1
    print(f"{out}: {m['size']} bytes, sha256 {m['sha256']} (verified)")
    return 0


def main(argv: Iterable[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m bi3d_model.pieces", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="command", required=True)
    s = sub.add_parser("split", help="cut a file into pieces + a manifest")
    s.add_argument("file")
    s.add_argument("--out", required=True)
    s.add_argument("--max-mib", type=float, required=True, help="largest piece, MiB")
    s.add_argument("--name", help="the pieces' base name (default: the file's name)")
    s.set_defaults(func=_cmd_split)
    s = sub.add_parser("receive", help="store the pieces that arrived; exit 10 while some are missing")
    s.add_argument("manifest")
    s.add_argument("--from", dest="arrived", required=True, help="where this run's pieces arrived")
    s.add_argument("--store", required=True, help="where the pieces are kept between runs")
    s.set_defaults(func=_cmd_receive)
    s = sub.add_parser("join", help="verify the pieces beside a manifest and reassemble the file")
    s.add_argument("manifest")
    s.add_argument("--out", required=True)
    s.set_defaults(func=_cmd_join)
    a = p.parse_args(None if argv is None else list(argv))
    return int(a.func(a))


if __name__ == "__main__":
    sys.exit(main())
