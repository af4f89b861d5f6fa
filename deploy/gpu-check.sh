#!/usr/bin/env bash
# The GPU check: what to run the first time a machine with an NVIDIA GPU is at hand.
#
#   deploy/gpu-check.sh --ort-lib /path/to/onnxruntime_gpu/capi/libonnxruntime.so.1.31.1 [--out DIR]
#   deploy/gpu-check.sh --dry-run          # every step on the CPU provider (CI runs this)
#   deploy/gpu-check.sh --ort-lib LIB --bin-dir DIR [--model BUNDLE]   # prebuilt binaries, no cargo
#                                          # (a machine without Rust: deploy/gpu-pieces.sh brings them)
#
# Steps: (1) the machine: GPU, driver, compute capability, the CUDA/cuDNN/TensorRT libraries on
# the loader path and the TensorRT packages apt offers; (2) the release binaries; (3) parity of
# every mode on the dev pairs against ONNX Runtime's CPU provider in f32, for the CUDA provider and,
# when TensorRT 10 is loadable, the TensorRT provider in fp16 (the fp16 accuracy guard: >= 99.5 %
# of binary decisions, >= 99 % of quantized levels, <= 0.1 px mean disparity difference, like the
# bf16 guard of the CPU path); (4) the latency table of bi3d-bench (per stage, fixed + per plane)
# at 576x960 (the FlyingThings3D pair, 960x540 padded), for comparison with the paper's 5.3 ms binary
# and 2.19 ms per plane (V100 + TensorRT); (5) batched vs unbatched throughput at 1, 4, 16 clients,
# and batched with every stage output copied back to the host (--stage-io host: what the
# device-resident hand-off saves).
# Everything it prints also lands in --out (default runs/gpu-check/).
#
# What the machine needs:
#   - an NVIDIA GPU of compute capability 7.5, 8.x, 9.0 or 12.0 (T4, A100, A10, L4, L40S, H100,
#     H200, RTX PRO 6000 Blackwell; not V100 or B200: the wheel has no kernels for them) and a
#     driver for CUDA 13 (data-center GPUs: R535+ via minor-version compatibility; others 595.58+);
#   - ONNX Runtime GPU: the onnxruntime-gpu==1.31.1 wheel's onnxruntime/capi/ directory
#     (libonnxruntime.so.1.31.1 and its providers), e.g.
#       python3 -m venv /tmp/ortgpu && /tmp/ortgpu/bin/pip install onnxruntime-gpu==1.31.1
#       --ort-lib /tmp/ortgpu/lib/python3*/site-packages/onnxruntime/capi/libonnxruntime.so.1.31.1
#   - CUDA 13 runtime libraries on LD_LIBRARY_PATH: cudart 13, cuBLAS 13, cuRAND 10, cuFFT 12 and
#     cuDNN 9 — the nvidia-* wheels PyTorch's CUDA 13 build also uses, e.g.
#       /tmp/ortgpu/bin/pip install nvidia-cuda-runtime nvidia-cublas nvidia-curand nvidia-cufft nvidia-cudnn-cu13
#       export LD_LIBRARY_PATH=$(echo /tmp/ortgpu/lib/python3*/site-packages/nvidia/*/lib | tr ' ' :)
#     (or the nvidia/cuda:13.2.1-cudnn-runtime image); for TensorRT also libnvinfer.so.10,
#     libnvinfer_plugin.so.10 and libnvonnxparser.so.10 (apt libnvinfer10 etc., or the tensorrt-cu13
#     wheels);
#   - Rust (cargo) to build the release binaries, or --bin-dir with bi3d-server, bi3d-bench and
#     bi3d-load built elsewhere; Python 3 with numpy for the parity (the model package's model/.venv
#     has it); curl, or python3 in its place.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."

DRY=0
ORT_GPU=""
OUT=runs/gpu-check
BIN_DIR=""
CPU_LIB="${CPU_ORT_LIB:-$PWD/.cache/onnxruntime/libonnxruntime.so.1.31.1}"
PY="${PYTHON:-}"
while [[ $# -gt 0 ]]; do
    case "$1" in
        --dry-run) DRY=1 ;;
        --ort-lib) ORT_GPU="$2"; shift ;;
        --out) OUT="$2"; shift ;;
        --bin-dir) BIN_DIR="$2"; shift ;;
        --model) export BI3D_MODEL="$2"; shift ;;
        -h | --help) sed -n '2,38p' "$0"; exit 0 ;;
        *) echo "gpu-check: unknown argument $1 (see --help)" >&2; exit 2 ;;
    esac
    shift
done
if [[ -z "$PY" ]]; then
    if [[ -x model/.venv/bin/python ]]; then PY=model/.venv/bin/python; else PY=python3; fi
fi
mkdir -p "$OUT"
LOG="$OUT/gpu-check.log"
: >"$LOG"
say() { echo "$@" | tee -a "$LOG"; }
PIDS=()
cleanup() { for p in "${PIDS[@]}"; do kill "$p" 2>/dev/null || true; done; wait 2>/dev/null || true; }
trap cleanup EXIT

# ---------------------------------------------------------------------------------------------
say "== 1. the machine"
PROVIDERS=()
if [[ $DRY -eq 1 ]]; then
    say "dry run: every step on ONNX Runtime's CPU provider in place of the GPU providers"
    ORT_GPU="$CPU_LIB"
    PROVIDERS=(cpu)
else
    [[ -n "$ORT_GPU" && -f "$ORT_GPU" ]] || { say "gpu-check: --ort-lib must name libonnxruntime.so.1.31.1 of onnxruntime-gpu (see --help)"; exit 2; }
    command -v nvidia-smi >/dev/null || { say "gpu-check: nvidia-smi not found: no NVIDIA driver on this machine"; exit 2; }
    nvidia-smi --query-gpu=name,driver_version,compute_cap,memory.total --format=csv | tee -a "$LOG"
    # have_lib NAME: on the loader's cache or in a directory of LD_LIBRARY_PATH
    have_lib() {
        ldconfig -p 2>/dev/null | grep -q "$1" && return 0
        local dirs d
        IFS=: read -r -a dirs <<<"${LD_LIBRARY_PATH:-}"
        for d in "${dirs[@]}"; do
            compgen -G "$d/$1*" >/dev/null && return 0
        done
        return 1
    }
    missing=()
    for lib in libcudart.so.13 libcublas.so.13 libcublasLt.so.13 libcurand.so.10 libcufft.so.12 libcudnn.so.9; do
        have_lib "$lib" && say "found $lib" || missing+=("$lib")
    done
    if [[ ${#missing[@]} -gt 0 ]]; then say "gpu-check: not on the loader path: ${missing[*]} (see --help)"; exit 2; fi
    PROVIDERS=(cuda)
    if have_lib libnvinfer.so.10 && have_lib libnvonnxparser.so.10; then
        PROVIDERS+=(tensorrt)
    else
        say "TensorRT 10 not on the loader path: the TensorRT provider is skipped"
    fi
    if command -v apt-cache >/dev/null; then
        say "TensorRT packages apt offers (the Dockerfile pins TENSORRT_VERSION from these):"
        apt-cache madison libnvinfer10 2>/dev/null | head -5 | tee -a "$LOG" || true
    fi
fi
[[ -f "$CPU_LIB" ]] || { say "gpu-check: the CPU reference needs $CPU_LIB (make ort)"; exit 2; }

# ---------------------------------------------------------------------------------------------
say "== 2. the release binaries"
if [[ -n "$BIN_DIR" ]]; then
    BIN=$BIN_DIR
    for b in bi3d-server bi3d-bench bi3d-load; do
        [[ -x "$BIN/$b" ]] || { say "gpu-check: --bin-dir $BIN has no executable $b"; exit 2; }
    done
    say "prebuilt binaries from $BIN (not built here)"
else
    cargo build --release -p bi3d-server --bins 2>&1 | tail -1 | tee -a "$LOG"
    BIN=target/release
fi
if [[ -n "${BI3D_MODEL:-}" ]]; then say "model bundle: $BI3D_MODEL"; fi
# http_ok URL: whether a GET answers 2xx (curl, or python3 where the machine has no curl)
if command -v curl >/dev/null; then
    http_ok() { curl -sf "$1" >/dev/null; }
else
    http_ok() { "$PY" -c 'import sys, urllib.request; urllib.request.urlopen(sys.argv[1], timeout=5)' "http://$1" 2>/dev/null; }
fi

PAIRS=(tests/data/middlebury2001_tsukuba tests/data/middlebury2001_venus tests/data/flyingthings3d_TRAIN_A_0000_0006)
BENCH_PAIR=tests/data/flyingthings3d_TRAIN_A_0000_0006
WARMUP=288x384,384x480,576x960
CLIENTS=(1 4 16)
LOAD_SECS=20
BENCH_ARGS=(--repeat 5)
if [[ $DRY -eq 1 ]]; then
    # the same steps, small enough for CI on two cores
    PAIRS=(tests/data/middlebury2001_tsukuba)
    BENCH_PAIR=tests/data/middlebury2001_tsukuba
    WARMUP=288x384
    CLIENTS=(1 4)
    LOAD_SECS=3
    BENCH_ARGS=(--repeat 1 --full false)
fi

# start_server PORT LIB PROVIDER [FLAGS...]: starts bi3d-server, waits for /readyz, records its pid
start_server() {
    local port=$1 lib=$2 ep=$3
    shift 3
    ORT_DYLIB_PATH="$lib" "$BIN/bi3d-server" --http-addr "127.0.0.1:$port" --grpc-addr off \
        --execution-provider "$ep" --warmup "$WARMUP" --log warn "$@" >>"$OUT/server-$ep-$port.log" 2>&1 &
    PIDS+=($!)
    local pid=$! t=0
    until http_ok "127.0.0.1:$port/readyz"; do
        kill -0 "$pid" 2>/dev/null || { say "gpu-check: the $ep server exited; see $OUT/server-$ep-$port.log"; tail -5 "$OUT/server-$ep-$port.log" | tee -a "$LOG"; exit 1; }
        t=$((t + 1)); [[ $t -lt 3600 ]] || { say "gpu-check: the $ep server was not ready in 30 minutes"; exit 1; }
        sleep 0.5
    done
}
stop_server() { kill "$1" 2>/dev/null || true; wait "$1" 2>/dev/null || true; }

# ---------------------------------------------------------------------------------------------
say "== 3. parity against the CPU provider in f32"
start_server 18180 "$CPU_LIB" cpu
REF_PID=${PIDS[-1]}
rc=0
for ep in "${PROVIDERS[@]}"; do
    # device-resident stage hand-off, said explicitly: the dry run checks that path on the CPU
    flags=(--stage-io device)
    [[ $ep == tensorrt ]] && flags+=(--trt-fp16 true --trt-cache-dir "$OUT/tensorrt-cache")
    start_server 18181 "$ORT_GPU" "$ep" "${flags[@]}"
    label=$ep; [[ $ep == tensorrt ]] && label="tensorrt fp16"
    "$PY" deploy/gpu_parity.py --reference http://127.0.0.1:18180 --candidate http://127.0.0.1:18181 \
        --label "$label" --pairs "${PAIRS[@]}" --json "$OUT/parity-$ep.json" | tee -a "$LOG" || rc=1
    stop_server "${PIDS[-1]}"
done
stop_server "$REF_PID"
[[ $rc -eq 0 ]] || { say "gpu-check: parity FAILED (see the rows above)"; exit 1; }
if [[ $DRY -eq 0 ]]; then
    # informational: whether these graphs start with no node on the CPU (ONNX Runtime's CUDA
    # provider may keep shape computations there; the refusal names them)
    for ep in "${PROVIDERS[@]}"; do
        if ORT_DYLIB_PATH="$ORT_GPU" timeout 1800 "$BIN/bi3d-server" --execution-provider "$ep" \
            --disallow-cpu-fallback --warmup 288x384 --exit-after-warmup --http-addr 127.0.0.1:18183 \
            --grpc-addr off --trt-cache-dir "$OUT/tensorrt-cache" >"$OUT/no-cpu-fallback-$ep.log" 2>&1; then
            say "--disallow-cpu-fallback on $ep: starts (every node on the GPU provider)"
        else
            say "--disallow-cpu-fallback on $ep: refused; ONNX Runtime said:"
            grep -m3 -i -E "fallback|assigned|error" "$OUT/no-cpu-fallback-$ep.log" | cut -c1-400 | tee -a "$LOG" || true
        fi
    done
fi

# ---------------------------------------------------------------------------------------------
say "== 4. latency per stage and per plane (bi3d-bench, $BENCH_PAIR)"
for ep in "${PROVIDERS[@]}"; do
    "$BIN/bi3d-bench" --pair "$BENCH_PAIR" --ort-lib "$ORT_GPU" --execution-provider "$ep" "${BENCH_ARGS[@]}" 2>&1 | tee -a "$LOG"
done
say "(paper, V100 + TensorRT at 576x960: binary 5.3 ms, 2.19 ms per plane)"

# ---------------------------------------------------------------------------------------------
say "== 5. batched vs unbatched, ${CLIENTS[*]} clients (bi3d-load, binary + quantized4)"
ep=${PROVIDERS[0]}
# the third row: batching on with every stage output copied back to the host (what the device-
# resident hand-off saves)
for cfg in "batching on|--stage-io device" "batching off|--featnet-max-batch 1 --segnet-max-batch 1 --regnet-max-batch 1 --max-batch-wait-us 0" "stage-io host|--stage-io host"; do
    label=${cfg%%|*}
    read -r -a flags <<<"${cfg#*|}"
    start_server 18182 "$ORT_GPU" "$ep" "${flags[@]}"
    for c in "${CLIENTS[@]}"; do
        "$BIN/bi3d-load" --url http://127.0.0.1:18182 --clients "$c" --duration "$LOAD_SECS" --label "$ep $label" 2>&1 | tee -a "$LOG"
    done
    stop_server "${PIDS[-1]}"
done
say "gpu-check: passed ($([[ $DRY -eq 1 ]] && echo 'dry run on the CPU provider' || echo "${PROVIDERS[*]}")); everything above is in $LOG"
