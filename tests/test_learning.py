"""Learning, closed loop: a small but real imitation run (200 expert demonstrations, the preset's
3000 steps of the joint policy phase) makes the plan-conditioned policy, handed the expert's
plan, grasp more often than the untrained networks on the same 100 validation scenes, by a
margin the paired episode count resolves (exact McNemar test on the scenes only one row
solved, p < 0.05). Every plan, the demonstrations' and the evaluation's, is the server's
default, iteration-bounded planner's, so the data do not depend on the machine's load.
`HCG_LEARNING_SEED` (default 0) moves the training seed, the demonstrations' scenes and noise,
and the validation scenes together.
About 25 minutes on 2 shared cores, or on one core beside a busy loop (tests/README.md)."""

from __future__ import annotations

import os

import pytest
import torch

from hcg import config as cfg  # noqa: E402
from hcg.data.collect import collect  # noqa: E402
from hcg.eval.evaluate import evaluate  # noqa: E402
from hcg.eval.report import read_episodes  # noqa: E402
from hcg.eval.stats import mcnemar_exact  # noqa: E402
from hcg.runtime import torch_threads  # noqa: E402
from hcg.train.offline import train_offline  # noqa: E402

SCENES_PER_COUNT = 20  # x obstacle counts 3-7: 100 episodes per row
SEED = int(os.environ.get("HCG_LEARNING_SEED", "0"))


# The one test past pytest.ini's bound: 200 demonstrations, 3000 training steps and 200
# evaluation episodes took 25 minutes on 2 cores shared with other work.
@pytest.mark.timeout(2400)
def test_imitation_beats_the_untrained_policy_closed_loop(server, tmp_path):
    config = cfg.load(
        "cpu-small",
        [
            f"seed={SEED}",
            f"eval.seed={500_000 + 1000 * SEED}",
            "collect.obstacles=[3,5]",
            # cpu-small's own rates, loss and policy steps (3000). With 1500 steps and 50
            # scenes the test sat on its edge: it passed on one machine and gave 5 of 50 against
            # the untrained 0 (p = 0.06) on another (a different CPU, whose float kernels
            # differ). More steps and twice the scenes give its claim the power it needs.
            "offline.log_every=250",
            "offline.checkpoint_every=1500",
            f"eval.validation_scenes_per_count={SCENES_PER_COUNT}",
            "eval.validation_runs=1",
            'eval.validation_rows=["expert_plan","untrained"]',
        ],
    )
    run = tmp_path / "run"
    run.mkdir()
    config.save(run / "config.json")
    rollout = {"perturb_probability": 0.2, "noise_seed": SEED}
    collect(
        server.address,
        run / "clutter",
        scenes=200,
        seed=1000 * SEED,
        options=config.scene_options(),
        rollout=rollout,
        envs=2,
        progress=False,
    )
    device = torch.device("cpu")
    with torch_threads(2):
        train_offline(run, config, run / "clutter", None, device, False, phases=("policy",))
    results = evaluate(
        server.address,
        run,
        config,
        device,
        out_dir=run / "eval",
        progress=False,
        sets=["validation"],
    )
    rows = {r["key"]: r for r in results["sets"]["validation"]["rows"]}
    trained, untrained = rows["expert_plan"]["success"], rows["untrained"]["success"]
    assert rows["expert_plan"]["episodes"] == rows["untrained"]["episodes"] == 5 * SCENES_PER_COUNT
    done = read_episodes(run / "eval" / "validation" / "episodes.jsonl")
    seeds = {seed for _, seed in done}
    assert len(seeds) == 5 * SCENES_PER_COUNT
    won = {m: {s for s in seeds if done[(m, s)]["success"]} for m in ("expert_plan", "untrained")}
    only_trained = len(won["expert_plan"] - won["untrained"])
    only_untrained = len(won["untrained"] - won["expert_plan"])
    p = mcnemar_exact(only_trained, only_untrained)
    n = 5 * SCENES_PER_COUNT
    print(
        f"seed {SEED}: policy + expert plan {trained['count']} / {n}, "
        f"untrained {untrained['count']}, p = {p}"
    )
    assert only_trained > only_untrained and p < 0.05, (trained, untrained, p)
    # (The sampler's latent spread is not asserted here: in a run this small it is not a
    # property of the code but of the run, see tests/README.md.)
