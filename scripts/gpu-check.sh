#!/usr/bin/env bash
# One short check for a machine with an NVIDIA GPU (never run by CI, which has none):
#   1. install and build (release);
#   2. SmolVLA parity on the GPU: the golden LeRobot batch through `covla policy forward
#      --device cuda`, every output against LeRobot's golden within the stated tolerance, and
#      against covla's own CPU result;
#   3. a training step timed on the GPU (`covla policy bench --device cuda`) for the mid and the
#      full-size smolvla_base (LIBERO-shaped) configs, interleaved with LeRobot's on the same GPU
#      when LEROBOT_PYTHON is set.
# Usage: scripts/gpu-check.sh [OUT_DIR]   (about 15 minutes, most of it the first build)
#
# On a machine without Rust or network (a lent device machine), use a binary packed here by
# scripts/gpu-pack.sh instead of building: COVLA_BIN_XZ=.gpu/covla.xz (or COVLA_BIN=path), and
# PYTHON=python3 for a Python with torch 2.11, whose libtorch the binary then loads.
# GPU_CHECK_DEVICE=cpu runs the same script without a GPU (a dry run of its own steps);
# GPU_CHECK_CONFIGS and GPU_CHECK_STEPS shorten the benchmark (default mid,base and 20).
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=${1:-$(mktemp -d -t covla-gpu-XXXXXX)}
mkdir -p "$OUT"
DEV=${GPU_CHECK_DEVICE:-cuda}
CONFIGS=${GPU_CHECK_CONFIGS:-mid,base}
STEPS=${GPU_CHECK_STEPS:-20}
PREBUILT=$([ -n "${COVLA_BIN_XZ:-}${COVLA_BIN:-}" ] && echo 1 || true)
if [ -n "${COVLA_BIN_XZ:-}" ]; then
    bindir=$(mktemp -d -t covla-bin-XXXXXX)
    trap 'rm -rf "$bindir" "${site:-}"' EXIT
    BIN="$bindir/covla"
    xz -d -c "$COVLA_BIN_XZ" > "$BIN" 2>/dev/null \
        || "${PYTHON:-python3}" -c 'import lzma, shutil, sys; shutil.copyfileobj(lzma.open(sys.argv[1]), open(sys.argv[2], "wb"))' "$COVLA_BIN_XZ" "$BIN"
    chmod +x "$BIN"
elif [ -n "${COVLA_BIN:-}" ]; then
    BIN=$COVLA_BIN
else
    scripts/setup.sh
    cargo build --release --locked -p covla-cli
    BIN=target/release/covla
fi
PY=${PYTHON:-.venv/bin/python}
if [ -n "$PREBUILT" ]; then
    # The packed binary's runpath names the build machine's .venv: load this Python's libtorch.
    torch_lib=$("$PY" -W ignore -c 'import os, torch; print(os.path.join(os.path.dirname(torch.__file__), "lib"))')
    export LD_LIBRARY_PATH="$torch_lib${LD_LIBRARY_PATH:+:$LD_LIBRARY_PATH}"
fi
command -v nvidia-smi >/dev/null && nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv | tee "$OUT/gpu.txt"
F=crates/covla-policies/tests/data/smolvla_tiny

for dev in "$DEV" cpu; do
    "$BIN" policy forward --policy "$F/policy" --vlm-config "$F/vlm_config.json" \
        --inputs "$F/inputs.safetensors" --out "$OUT/forward_$dev.safetensors" --device "$dev"
done

# f32 on the GPU: cuBLAS matmuls run in full f32 (libtorch leaves TF32 off for them), cuDNN's
# convolution (the patch embedding) may use TF32, so the tolerance is 1e-3 relative L2.
"$PY" - "$OUT" "$F/outputs.safetensors" "$DEV" <<'EOF'
import json, struct, sys
import torch

def load(path):
    with open(path, "rb") as f:
        n = struct.unpack("<Q", f.read(8))[0]
        header = json.loads(f.read(n))
        data = f.read()
    kinds = {"F32": torch.float32, "F64": torch.float64, "I64": torch.int64, "U8": torch.uint8,
             "BOOL": torch.bool, "BF16": torch.bfloat16}
    out = {}
    for k, v in header.items():
        if k == "__metadata__":
            continue
        a, b = v["data_offsets"]
        t = torch.frombuffer(bytearray(data[a:b]), dtype=kinds[v["dtype"]]) if b > a else torch.empty(0)
        out[k] = t.reshape(v["shape"])
    return out

out, golden, dev = sys.argv[1], load(sys.argv[2]), sys.argv[3]
gpu, cpu = load(f"{out}/forward_{dev}.safetensors"), load(f"{out}/forward_cpu.safetensors")
worst = 0.0
for k in ("loss", "loss_per_sample", "losses_elementwise", "v_t_train", "predict_action_chunk"):
    if k not in golden:
        continue
    g = golden[k].double()
    rel = ((gpu[k].double() - g).norm() / g.norm().clamp_min(1e-30)).item()
    rel_cpu = ((gpu[k].double() - cpu[k].double()).norm() / g.norm().clamp_min(1e-30)).item()
    worst = max(worst, rel)
    print(f"  {k:<22} {dev} vs LeRobot golden rel L2 {rel:.2e}   {dev} vs covla CPU {rel_cpu:.2e}")
print(f"worst relative L2 against the golden: {worst:.2e} (tolerance 1e-3)")
sys.exit(0 if worst <= 1e-3 else 1)
EOF

# Interleaved with LeRobot on the same GPU when LEROBOT_PYTHON names a Python with lerobot
# 0.6.1 (both sides f32: neither side's mixed precision is wired into the benchmark yet). With
# no LEROBOT_PYTHON and the wheels scripts/gpu-pack.sh packed, they are installed for $PY.
LR=()
WHEELS=${GPU_CHECK_WHEELS:-.gpu/wheels}
if [ -z "${LEROBOT_PYTHON:-}" ] && [ -n "$PREBUILT" ] && [ -d "$WHEELS" ]; then
    site=$(mktemp -d -t covla-site-XXXXXX)
    "$PY" -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --target "$site" "$WHEELS"/*.whl
    export PYTHONPATH="$site${PYTHONPATH:+:$PYTHONPATH}"
    LEROBOT_PYTHON=$(command -v "$PY")
    "$PY" -W ignore -c 'import lerobot, transformers; print("LeRobot", lerobot.__version__, "transformers", transformers.__version__)'
fi
if [ -n "${LEROBOT_PYTHON:-}" ]; then LR=(--lerobot-python "$LEROBOT_PYTHON"); fi
"$BIN" policy bench --config "$CONFIGS" --batch 8 --steps "$STEPS" --warmup 3 --device "$DEV" \
    "${LR[@]}" | tee "$OUT/bench_$DEV.txt"
echo "gpu-check: OK ($OUT)"
