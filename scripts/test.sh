#!/usr/bin/env bash
# Runs every test: set up, then the Rust unit and integration tests (real MuJoCo physics and
# OSMesa rendering; no mocks), then the end-to-end tests in tests/ that start the real
# `hcg-server serve` and drive it from Python; and the toolchain's checks: rustfmt, clippy
# (warnings are errors), ruff (lint and format), buf lint and buf breaking against the last
# released proto (releases/proto/). Extra arguments go to cargo test.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"
bash scripts/setup.sh --test  # with the LeRobot test venv (scripts/setup-lerobot.sh)
[ -f "$HOME/.cargo/env" ] && source "$HOME/.cargo/env"
status=0
BUF="${HCG_BUF_DIR:-$ROOT/.deps/buf}/node_modules/.bin/buf"
# The quick checks first: a finding fails the run but does not stop the tests.
"$BUF" lint || status=1
"$BUF" breaking --against releases/proto/v0.5.0 || status=1
cargo fmt --all --check || status=1
cargo clippy --workspace --all-targets --locked --quiet -- -D warnings || status=1
.venv/bin/ruff check --quiet client-py tests benchmarks scripts experiments examples || status=1
.venv/bin/ruff format --check --quiet client-py tests benchmarks scripts experiments examples || status=1
# The docs site, strictly: a broken link, a missing anchor or a page outside the nav fails.
.venv/bin/mkdocs build --strict --quiet --site-dir "$ROOT/target/site" || status=1
cargo test --workspace --locked --no-fail-fast "$@" || status=1
cargo build --release -p hcg-server --locked
# pytest's exit code 5 means it collected no test: a broken suite, not a pass.
.venv/bin/python -m pytest tests -q -ra --durations=15 || { rc=$?; [ "$rc" -eq 5 ] && echo "[test] pytest collected no tests" >&2; status=1; }
exit "$status"
