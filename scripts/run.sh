#!/usr/bin/env bash
# The main job on the embedded default: set up, build, run seeded episodes of the scripted
# grasp policy in the simulation core, write pictures to out/demo and print a summary; then a
# scene with the expert's plan drawn in (out/plan) and the expert's table on a few scenes.
# Extra arguments go to `hcg-server demo` (e.g. --episodes 20 --obstacles 3-7).
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"
bash scripts/setup.sh
[ -f "$HOME/.cargo/env" ] && source "$HOME/.cargo/env"
cargo build --release --quiet -p hcg-server
./target/release/hcg-server demo --out out/demo "$@"
./target/release/hcg-server snapshot --seed 0 --steps 8 --out out/snapshot
# The expert planner's plan for a cluttered scene, drawn into the wrist and overview pictures.
./target/release/hcg-server --obstacles 5 snapshot --seed 3 --plan --out out/plan
# The expert on 10 seeded scenes per obstacle count.
./target/release/hcg-server expert --scenes 10 --counts 0,3,5,7
