#!/usr/bin/env bash
# The LeRobot test venv .venv-lerobot, in which tests/test_lerobot_export.py reads an export
# with lerobot's own LeRobotDataset (scripts/setup.sh --test runs this after making .venv).
# A venv of its own because lerobot's pins clash with the project's (torch<2.11 against
# 2.15.0): lerobot installed without its dependencies, beside exactly the packages its dataset
# reader imports, locked in tests/lerobot/requirements.txt (torch, the nvidia libraries and
# numpy at the project's versions, so uv's cache from .venv serves them; the rest about
# 0.1 GB to download). Redone when the lock or the pins change; a second run returns at once.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
# shellcheck source=../assets/pins.env
source "$ROOT/assets/pins.env"
LEROBOT="lerobot==0.4.4"
VENV="$ROOT/.venv-lerobot"
LOCK="$ROOT/tests/lerobot/requirements.txt"
UV="$ROOT/.venv/bin/uv"  # installed into .venv by scripts/setup.sh

log() { printf '[setup] %s\n' "$*" >&2; }

[ -x "$UV" ] || { log "$UV not found: run scripts/setup.sh first"; exit 1; }
STAMP="$VENV/.hcg-stamp"
want="$(sha256sum "$LOCK" | cut -d' ' -f1)-$LEROBOT-$UV_VERSION"
if [ "$(cat "$STAMP" 2>/dev/null)" != "$want" ]; then
  log "installing $LEROBOT's dataset reader into .venv-lerobot"
  [ -x "$VENV/bin/python" ] || python3 -m venv --without-pip "$VENV"
  # sync: exactly the lock, nothing resolved; --compile-bytecode: importing torch and
  # datasets uncompiled costs about 10 s where PYTHONDONTWRITEBYTECODE is set.
  VIRTUAL_ENV="$VENV" "$UV" pip sync --quiet --compile-bytecode "$LOCK"
  VIRTUAL_ENV="$VENV" "$UV" pip install --quiet --compile-bytecode --no-deps "$LEROBOT"
  echo "$want" > "$STAMP"
fi
