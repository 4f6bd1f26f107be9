#!/usr/bin/env bash
# Installs what covla needs on a fresh machine. Idempotent: a second run changes nothing.
#
# covla's policies run on libtorch through tch-rs (tch 0.24 tracks torch 2.11). libtorch comes
# from PyPI's torch wheel, installed into .venv; .cargo/config.toml points the build at it
# (LIBTORCH=.venv/libtorch), and the binaries carry an rpath to it, so nothing needs to be
# exported by hand.
set -euo pipefail
cd "$(dirname "$0")/.."

TORCH_VERSION=2.11.0
command -v cargo >/dev/null || { echo "covla needs a Rust toolchain (cargo) on PATH" >&2; exit 1; }
# nasm assembles the AV1 decoder's SIMD kernels (the `asm` feature the CLI enables by default).
if ! command -v nasm >/dev/null; then
    if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
        echo "installing nasm (AV1 decoder assembly)"
        DEBIAN_FRONTEND=noninteractive apt-get update -qq >/dev/null
        DEBIAN_FRONTEND=noninteractive apt-get install -y -qq nasm >/dev/null
    else
        echo "covla's default build needs nasm (e.g. 'sudo apt-get install nasm'), or build the" >&2
        echo "CLI with --no-default-features for the slower pure-Rust AV1 decoder" >&2
        exit 1
    fi
fi

PYTHON=${PYTHON:-python3}
command -v "$PYTHON" >/dev/null || { echo "covla needs python3 (with venv) to install torch" >&2; exit 1; }

if [ ! -x .venv/bin/python ]; then
    "$PYTHON" -m venv .venv
fi
have=$(.venv/bin/python -W ignore -c 'import torch; print(torch.__version__.split("+")[0])' 2>/dev/null || true)
if [ "$have" != "$TORCH_VERSION" ]; then
    echo "installing torch==$TORCH_VERSION into .venv (about 4.6 GB, once)"
    .venv/bin/pip install --quiet --disable-pip-version-check "torch==$TORCH_VERSION"
fi
torch_dir=$(.venv/bin/python -W ignore -c 'import pathlib, torch; print(pathlib.Path(torch.__file__).parent)')
ln -sfn "$torch_dir" .venv/libtorch
echo "libtorch: $(readlink .venv/libtorch)"
