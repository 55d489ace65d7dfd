#!/usr/bin/env bash
# The main job on the embedded default: set up, build, run seeded episodes of the scripted
# grasp policy in the simulation core, write pictures to out/demo and print a summary.
# Extra arguments go to `hcg-server demo` (e.g. --episodes 20 --obstacles 3-7).
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"
bash scripts/setup.sh
[ -f "$HOME/.cargo/env" ] && source "$HOME/.cargo/env"
cargo build --release --quiet -p hcg-server
./target/release/hcg-server demo --out out/demo "$@"
./target/release/hcg-server snapshot --seed 0 --steps 8 --out out/snapshot
