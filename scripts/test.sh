#!/usr/bin/env bash
# Runs every test: set up, then the Rust unit and integration tests (real MuJoCo physics and
# OSMesa rendering; no mocks).
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"
bash scripts/setup.sh
[ -f "$HOME/.cargo/env" ] && source "$HOME/.cargo/env"
cargo test --workspace --no-fail-fast "$@"
