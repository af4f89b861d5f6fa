#!/usr/bin/env bash
# The GPU check's luggage, for a GPU machine that cannot download anything and takes at most 64 MiB
# (this working tree included) along with each run: the release binaries, ONNX Runtime GPU 1.31.1's
# libraries (the CUDA provider alone is 284 MB) and a model bundle, compressed and cut into pieces that
# fit beside the tree, carried one per run, kept on the machine between back-to-back runs, then
# verified, unpacked and checked against the CUDA 13 libraries PyTorch already has there.
#
#   deploy/gpu-pieces.sh prepare [--out runs/gpu-pieces] [--piece-mib N] [--model DIR]   # here
#       builds the release binaries (cargo) and strips copies, fetches the onnxruntime-gpu==1.31.1 wheel
#       (pip, once, into .cache/onnxruntime-gpu/) and takes its onnxruntime/capi/libonnxruntime*.so*
#       (not the Python binding), copies the bundle (default models/bi3d-small-synth), writes every
#       file's sha256, packs it all (tar + xz) and cuts it into pieces of --piece-mib (default: what
#       fits beside the tree that travels: 64 MiB - its size - 3 MiB) with their sha256 in
#       gpu-check.tar.xz.json; prints one run per piece.
#   deploy/gpu-pieces.sh on-gpu [--from runs/gpu-pieces] [--store /tmp/bi3d-gpu-pieces] [--out DIR] [--no-check]
#       on the GPU machine, every run: keeps in --store (outside the repository's tree; it lasts while
#       the machine is held) each piece this run carried that matches its checksum, says which are
#       still missing; once all are there, reassembles and verifies the archive, unpacks it, checks
#       every file's sha256, puts PyTorch's nvidia-* libraries (site-packages/nvidia/*/lib) on the
#       loader path, prints which CUDA libraries the loader resolved and where, and runs
#       deploy/gpu-check.sh on the unpacked binaries, library and bundle. --out (default $OUT/gpu-check
#       where $OUT is set) gets its log, parity tables and the server logs: at most 4 files.
#   deploy/gpu-pieces.sh selftest [--work DIR]        # here, in CI: the same path with stand-in files
#
# Needs python3 (standard library), tar, xz (here), sha256sum; here also git, cargo, pip and strip.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
ROOT=$PWD
PY="${PYTHON:-python3}"
NAME=gpu-check.tar.xz
ORT_VERSION=1.31.1
ORT_CACHE=.cache/onnxruntime-gpu
ORT_FILES=("libonnxruntime.so.$ORT_VERSION" libonnxruntime_providers_shared.so libonnxruntime_providers_cuda.so
    libonnxruntime_providers_tensorrt.so)
BINS=(bi3d-server bi3d-bench bi3d-load)
TRAVEL_MIB=64
CUDA_LIBS=(libcuda.so.1 libcudart.so.13 libcublas.so.13 libcublasLt.so.13 libcurand.so.10 libcufft.so.12 libcudnn.so.9)

die() { echo "gpu-pieces: $*" >&2; exit 2; }
pieces() { PYTHONPATH="$ROOT/model${PYTHONPATH:+:$PYTHONPATH}" "$PY" -m bi3d_model.pieces "$@"; }
manifest_field() { "$PY" -c 'import json, sys; print(json.load(open(sys.argv[1]))[sys.argv[2]])' "$1" "$2"; }
piece_count() { "$PY" -c 'import json, sys; print(len(json.load(open(sys.argv[1]))["pieces"]))' "$1"; }

# the bytes that travel with every run: tracked files and untracked files git does not ignore
tree_bytes() {
    git ls-files -z --cached --others --exclude-standard | xargs -0 stat -c %s 2>/dev/null | awk '{s += $1} END {print s + 0}'
}

# ort_libraries DEST: onnxruntime-gpu's libraries from its wheel (downloaded once into ORT_CACHE)
ort_libraries() {
    local dest=$1 f missing=0
    for f in "${ORT_FILES[@]}"; do [[ -f "$ORT_CACHE/$f" ]] || missing=1; done
    if [[ $missing -eq 1 ]]; then
        mkdir -p "$ORT_CACHE/wheel"
        "$PY" -m pip download --quiet --no-deps --only-binary=:all: --dest "$ORT_CACHE/wheel" "onnxruntime-gpu==$ORT_VERSION"
        "$PY" - "$ORT_CACHE" "${ORT_FILES[@]}" <<'EOF'
import glob, shutil, sys, zipfile
cache, names = sys.argv[1], sys.argv[2:]
wheel = zipfile.ZipFile(sorted(glob.glob(f"{cache}/wheel/onnxruntime_gpu-*.whl"))[0])
for name in names:
    with wheel.open(f"onnxruntime/capi/{name}") as src, open(f"{cache}/{name}.partial", "wb") as dst:
        shutil.copyfileobj(src, dst)
    shutil.move(f"{cache}/{name}.partial", f"{cache}/{name}")
EOF
        rm -rf "$ORT_CACHE/wheel"
    fi
    for f in "${ORT_FILES[@]}"; do cp "$ORT_CACHE/$f" "$dest/"; done
}

cmd_prepare() {
    local out=runs/gpu-pieces piece_mib="" model=models/bi3d-small-synth stand_ins=""
    while [[ $# -gt 0 ]]; do
        case "$1" in
            --out) out=$2; shift ;;
            --piece-mib) piece_mib=$2; shift ;;
            --model) model=$2; shift ;;
            --stand-ins) stand_ins=$2; shift ;;  # selftest: DIR/bin and DIR/ort in place of the real files
            *) die "prepare: unknown argument $1" ;;
        esac
        shift
    done
    [[ -f "$model/manifest.json" ]] || die "$model is not a model bundle (no manifest.json)"
    if [[ -z "$piece_mib" ]]; then
        piece_mib=$(( TRAVEL_MIB - ( $(tree_bytes) + 1048575 ) / 1048576 - 3 ))
        echo "the working tree that travels with every run: $(( $(tree_bytes) / 1048576 )) MiB of $TRAVEL_MIB: pieces of $piece_mib MiB"
    fi
    [[ $piece_mib -ge 1 ]] || die "no room for pieces beside the working tree (pass --piece-mib)"
    local stage=$out/stage
    rm -rf "$stage"
    mkdir -p "$stage/bin" "$stage/ort" "$stage/model"
    if [[ -n "$stand_ins" ]]; then
        cp "$stand_ins"/bin/* "$stage/bin/"
        cp "$stand_ins"/ort/* "$stage/ort/"
    else
        cargo build --release -p bi3d-server --bins 2>&1 | tail -1
        local b
        for b in "${BINS[@]}"; do
            strip -o "$stage/bin/$b" "target/release/$b" 2>/dev/null || cp "target/release/$b" "$stage/bin/$b"
        done
        ort_libraries "$stage/ort"
    fi
    cp "$model"/* "$stage/model/"
    (cd "$stage" && find . -type f -print0 | sort -z | xargs -0 sha256sum) >"$out/CONTENTS.sha256"
    mv "$out/CONTENTS.sha256" "$stage/"
    echo "packing $(du -sh "$stage" | cut -f1) (xz; a few minutes for the CUDA provider on two cores)"
    rm -f "$out/$NAME" "$out/$NAME".[0-9][0-9][0-9] "$out/$NAME.json"
    tar -C "$stage" -cf - . | xz -T0 -6 >"$out/$NAME"
    pieces split "$out/$NAME" --out "$out" --max-mib "$piece_mib" >/dev/null
    rm -rf "$stage" "${out:?}/$NAME"
    local n
    n=$(piece_count "$out/$NAME.json")
    echo "$out/$NAME: $(manifest_field "$out/$NAME.json" size) bytes compressed, $n pieces of at most $piece_mib MiB (sha256 in $NAME.json)"
    echo "on the GPU machine, $n back-to-back runs (each within the 30 s a warm machine waits), each with the command"
    echo "  deploy/gpu-pieces.sh on-gpu            (timeout_s 600: the last run goes on into the GPU check)"
    local i
    for ((i = 0; i < n; i++)); do
        printf '  run %d: carry ["%s/%s.json", "%s/%s.%03d"]\n' $((i + 1)) "$out" "$NAME" "$out" "$NAME" "$i"
    done
}

# loader_report LIB...: which file the dynamic loader resolves each library to (or why not)
loader_report() {
    "$PY" - "$@" <<'EOF'
import ctypes, sys
for name in sys.argv[1:]:
    try:
        ctypes.CDLL(name)
    except OSError as e:
        print(f"  {name}: NOT FOUND ({e})")
        continue
    maps = {line.split()[-1] for line in open("/proc/self/maps") if "/" in line}
    print(f"  {name} -> {next((p for p in sorted(maps) if p.rsplit('/', 1)[-1].startswith(name)), '(loaded)')}")
EOF
}

cmd_on_gpu() {
    local from=runs/gpu-pieces store=/tmp/bi3d-gpu-pieces out="" check=1
    [[ -n "${OUT:-}" ]] && out=$OUT/gpu-check
    while [[ $# -gt 0 ]]; do
        case "$1" in
            --from) from=$2; shift ;;
            --store) store=$2; shift ;;
            --out) out=$2; shift ;;
            --no-check) check=0 ;;
            *) die "on-gpu: unknown argument $1" ;;
        esac
        shift
    done
    local manifest=$from/$NAME.json rc=0
    [[ -f "$manifest" ]] || die "no $manifest: carry it with every run (deploy/gpu-pieces.sh prepare prints the runs)"
    pieces receive "$manifest" --from "$from" --store "$store" || rc=$?
    if [[ $rc -eq 10 ]]; then
        echo "gpu-pieces: waiting for the pieces above; carry the next one in the next run"
        return 0
    fi
    [[ $rc -eq 0 ]] || exit "$rc"
    local u=$store/unpacked sha
    sha=$(manifest_field "$manifest" sha256)
    if [[ "$(cat "$u/.verified" 2>/dev/null || true)" != "$sha" ]]; then
        pieces join "$store/$NAME.json" --out "$store/$NAME"
        rm -rf "$u" "$u.partial"
        mkdir -p "$u.partial"
        "$PY" - "$store/$NAME" "$u.partial" <<'EOF'
import sys, tarfile
with tarfile.open(sys.argv[1], "r:xz") as t:
    try:
        t.extractall(sys.argv[2], filter="data")
    except TypeError:  # a Python without extraction filters
        t.extractall(sys.argv[2])
EOF
        (cd "$u.partial" && sha256sum --quiet -c CONTENTS.sha256) || die "unpacked files differ from their sha256 (CONTENTS.sha256)"
        echo "$sha" >"$u.partial/.verified"
        mv "$u.partial" "$u"
        rm -f "$store/$NAME"
        echo "gpu-pieces: unpacked and verified $(wc -l <"$u/CONTENTS.sha256") files in $u"
    fi
    [[ $check -eq 1 ]] || return 0

    local libdirs
    libdirs=$("$PY" - <<'EOF'
import glob, os
try:
    import nvidia
except ImportError:
    raise SystemExit(0)
print(":".join(sorted({d for p in nvidia.__path__ for d in glob.glob(os.path.join(p, "*", "lib"))})))
EOF
)
    [[ -n "$libdirs" ]] || echo "gpu-pieces: $PY has no nvidia-* packages (site-packages/nvidia); relying on the loader's own path"
    export LD_LIBRARY_PATH="$u/ort${libdirs:+:$libdirs}${LD_LIBRARY_PATH:+:$LD_LIBRARY_PATH}"
    echo "LD_LIBRARY_PATH=$LD_LIBRARY_PATH"
    echo "what the loader resolves:"
    loader_report "${CUDA_LIBS[@]}" libonnxruntime_providers_cuda.so
    echo "the CUDA provider's own needs (ldd):"
    ldd "$u/ort/libonnxruntime_providers_cuda.so" | grep -E "not found|cuda|cublas|cudnn|cufft|curand|nvrtc" || true
    local lib=$u/ort/libonnxruntime.so.$ORT_VERSION res=$store/gpu-check rc=0
    CPU_ORT_LIB=$lib PYTHON=$PY deploy/gpu-check.sh --ort-lib "$lib" --bin-dir "$u/bin" --model "$u/model" --out "$res" || rc=$?
    if [[ -n "$out" ]]; then
        mkdir -p "$out"
        cp "$res/gpu-check.log" "$out/" 2>/dev/null || true
        cp "$res"/parity-*.json "$out/" 2>/dev/null || true
        tar -C "$res" -czf "$out/server-logs.tar.gz" --exclude gpu-check.log --exclude 'parity-*.json' --exclude tensorrt-cache .
        echo "gpu-pieces: $(find "$out" -type f | wc -l) files in $out"
    fi
    return "$rc"
}

cmd_selftest() {
    local work=""
    while [[ $# -gt 0 ]]; do
        case "$1" in
            --work) work=$2; shift ;;
            *) die "selftest: unknown argument $1" ;;
        esac
        shift
    done
    [[ -n "$work" ]] || work=$(mktemp -d)
    rm -rf "$work/stand" "$work/pieces" "$work/store"
    mkdir -p "$work/stand/bin" "$work/stand/ort"
    # stand-ins: a 3 MiB random "CUDA provider" (incompressible, like the real one mostly is), small
    # libraries and executables; the real bundle
    head -c 3145728 /dev/urandom >"$work/stand/ort/libonnxruntime_providers_cuda.so"
    local f b
    for f in "${ORT_FILES[@]}"; do [[ -f "$work/stand/ort/$f" ]] || head -c 20000 /dev/urandom >"$work/stand/ort/$f"; done
    for b in "${BINS[@]}"; do printf '#!/bin/sh\necho stand-in %s\n' "$b" >"$work/stand/bin/$b"; chmod +x "$work/stand/bin/$b"; done
    cmd_prepare --out "$work/pieces" --piece-mib 1 --stand-ins "$work/stand" >/dev/null
    local n i arrive
    n=$(piece_count "$work/pieces/$NAME.json")
    [[ $n -ge 3 ]] || die "selftest: expected several pieces, got $n"
    for ((i = 0; i < n; i++)); do
        arrive=$work/run$i
        rm -rf "$arrive"
        mkdir -p "$arrive"
        cp "$work/pieces/$NAME.json" "$arrive/"
        if [[ $i -eq $((n - 1)) ]]; then
            # a damaged copy of the last piece first: it must not be kept
            cp "$work/pieces/$(printf '%s.%03d' "$NAME" "$i")" "$arrive/"
            printf 'X' | dd of="$arrive/$(printf '%s.%03d' "$NAME" "$i")" bs=1 seek=100 conv=notrunc status=none
            cmd_on_gpu --from "$arrive" --store "$work/store" --no-check >"$work/damaged.log"
            grep -q "still missing: $(printf '%s.%03d' "$NAME" "$i"): sha256 differs from the manifest's (arrived damaged" "$work/damaged.log" ||
                die "selftest: a damaged piece was not refused"
        fi
        cp "$work/pieces/$(printf '%s.%03d' "$NAME" "$i")" "$arrive/"
        cmd_on_gpu --from "$arrive" --store "$work/store" --no-check >"$work/run$i.log"
        if [[ $i -lt $((n - 1)) ]]; then
            grep -q "waiting for the pieces" "$work/run$i.log" || die "selftest: run $i did not wait for more pieces"
        fi
    done
    local u=$work/store/unpacked
    for f in "${ORT_FILES[@]}"; do cmp "$work/stand/ort/$f" "$u/ort/$f"; done
    for b in "${BINS[@]}"; do cmp "$work/stand/bin/$b" "$u/bin/$b"; [[ -x "$u/bin/$b" ]] || die "selftest: $b lost its exec bit"; done
    for f in models/bi3d-small-synth/*; do cmp "$f" "$u/model/$(basename "$f")"; done
    echo "selftest: $n pieces carried one per run, a damaged one refused, reassembled, unpacked and byte-exact ($work)"
}

cmd=${1:-}
[[ $# -gt 0 ]] && shift
case "$cmd" in
    prepare) cmd_prepare "$@" ;;
    on-gpu) cmd_on_gpu "$@" ;;
    selftest) cmd_selftest "$@" ;;
    -h | --help | "") sed -n '2,27p' "$0" ;;
    *) die "unknown command $cmd (prepare, on-gpu, selftest)" ;;
esac
