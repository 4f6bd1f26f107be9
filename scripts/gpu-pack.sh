#!/usr/bin/env bash
# Packs what scripts/gpu-check.sh needs on a GPU machine that has no Rust toolchain and no
# network (this project's lent device machines: an x86-64 image with python3 and torch
# 2.11.0+cu130, nothing to fetch), into .gpu/ (ignored by git):
#   .gpu/covla.xz   the release binary, stripped and xz-compressed (it links the same
#                   torch 2.11.0+cu130 wheel as the machine's python3, found at run time);
#   .gpu/wheels/    LeRobot 0.6.1 and what its SmolVLA needs beyond that machine's packages
#                   (versions as lerobot[smolvla]==0.6.1 resolves them on this project's
#                   CPU machines, transformers included, so both sides run the same code).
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

# Wheels for Python 3.12 (the GPU machines' python3): pure-Python ones built or fetched by a
# 3.12 pip, pydantic-core's binary wheel fetched for that platform.
if [ -z "${PY312:-}" ]; then
    # A pyenv shim can exist and still fail to run, so each candidate is run, not looked up.
    for c in python3.12 ~/.pyenv/versions/3.12*/bin/python; do
        if "$c" -c 'import sys; assert sys.version_info[:2] == (3, 12)' 2>/dev/null; then
            PY312=$c
            break
        fi
    done
fi
[ -n "${PY312:-}" ] || { echo "gpu-pack: needs a Python 3.12 (PY312=...) to fetch LeRobot's wheels" >&2; exit 1; }
rm -rf .gpu/wheels.tmp
"$PY312" -m pip wheel -q --no-deps -w .gpu/wheels.tmp \
    lerobot==0.6.1 transformers==5.5.4 draccus==0.11.6 gymnasium==1.4.0 num2words==0.5.14 \
    pydantic==2.14.4 annotated-types==0.8.0 typing-inspection==0.4.5 termcolor==3.4.0 \
    toml==0.10.2 mergedeep==1.3.4 docopt==0.6.2 farama-notifications==0.0.6
"$PY312" -m pip download -q --no-deps --only-binary=:all: --python-version 3.12 \
    --implementation cp --platform manylinux_2_17_x86_64 --platform manylinux2014_x86_64 \
    -d .gpu/wheels.tmp pydantic-core==2.50.5
rm -rf .gpu/wheels
mv .gpu/wheels.tmp .gpu/wheels
du -sh .gpu/covla.xz .gpu/wheels
