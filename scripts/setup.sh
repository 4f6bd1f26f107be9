#!/usr/bin/env bash
# Installs what covla needs on a fresh machine. Idempotent: a second run changes nothing.
set -euo pipefail
cd "$(dirname "$0")/.."

command -v cargo >/dev/null || { echo "covla needs a Rust toolchain (cargo) on PATH" >&2; exit 1; }
