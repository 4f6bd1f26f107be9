#!/usr/bin/env bash
# Packs what scripts/gpu-check.sh needs on a GPU machine that has no Rust toolchain and no
# network (this project's lent device machines: an x86-64 image with python3 and torch
# 2.11.0+cu130, nothing to fetch), into .gpu/ (ignored by git):
#   .gpu/covla.xz   the release binary, stripped and xz-compressed (it links the same
#                   torch 2.11.0+cu130 wheel as the machine's python3, found at run time).
# Build here (CPU machine), carry .gpu to the GPU machine, then run there:
#   COVLA_BIN_XZ=.gpu/covla.xz PYTHON=python3 scripts/gpu-check.sh OUT_DIR
# Usage: scripts/gpu-pack.sh   (a release build: about 20 minutes on 2 cores the first time)
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/setup.sh
cargo build --release --locked -p covla-cli
mkdir -p .gpu
tmp=$(mktemp .gpu/covla.XXXXXX)
strip -o "$tmp" target/release/covla
xz -T0 -6 -c "$tmp" > "$tmp.xz"
rm -f "$tmp"
mv "$tmp.xz" .gpu/covla.xz
ls -l .gpu/covla.xz
