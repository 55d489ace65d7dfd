#!/usr/bin/env bash
# Runs every test: set up, then the Rust unit and integration tests (real MuJoCo physics and
# OSMesa rendering; no mocks), then the end-to-end tests in tests/ that start the real
# `hcg-server serve` and drive it from Python, and ruff on the Python code. Extra arguments go
# to cargo test.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"
bash scripts/setup.sh
[ -f "$HOME/.cargo/env" ] && source "$HOME/.cargo/env"
status=0
cargo test --workspace --no-fail-fast "$@" || status=1
cargo build --release -p hcg-server
.venv/bin/ruff check --quiet client-py tests benchmarks || status=1
# pytest's exit code 5 means it collected no test: a broken suite, not a pass.
.venv/bin/python -m pytest tests -q -ra || { rc=$?; [ "$rc" -eq 5 ] && echo "[test] pytest collected no tests" >&2; status=1; }
exit "$status"
