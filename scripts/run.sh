#!/usr/bin/env bash
# The main job on the embedded default: set up, build, run seeded episodes of the scripted
# grasp policy in the simulation core, write pictures to out/demo and print a summary; a scene
# with the expert's plan drawn in (out/plan) and the expert's table on a few scenes; then the
# whole HCG story against a server started here: collect expert data, train the cpu-small
# hierarchy offline with DAgger rounds on the server's expert, then online, and evaluate it on
# the validation and test sets beside its baselines, all into out/hcg (resumable: a rerun
# continues where it stopped). Extra arguments go to `hcg-server demo`
# (e.g. --episodes 20 --obstacles 3-7); HCG_STORY_ARGS to `python -m hcg story`
# (e.g. "--config paper" on a GPU machine, or "--set eval.runs=1").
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

# The HCG story against a server on a free port for as long as it runs (hcg.launcher: a bounded
# wait for the server's address, its log in out/hcg-server.log, SIGTERM after the story and a
# failure if the server then exits non-zero). A server that dies is started again on the same
# port (up to 3 times); the story waits for it and re-runs the stage from its last checkpoint.
# shellcheck disable=SC2086
.venv/bin/python -m hcg.launcher --binary target/release/hcg-server --log out/hcg-server.log \
  --restarts 3 -- \
  .venv/bin/python -m hcg story "{address}" --out out/hcg --config cpu-small ${HCG_STORY_ARGS:-}
