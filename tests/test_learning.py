"""Learning, closed loop: a small but real imitation run (200 expert demonstrations, 1500 steps of
the joint policy phase) makes the plan-conditioned policy, handed the expert's plan, grasp more
often than the untrained networks on the same validation scenes, by a margin the paired episode
count resolves (exact McNemar test on the scenes only one row solved, p < 0.05). Takes a few
minutes on 2 CPU cores."""

from __future__ import annotations

import pytest

torch = pytest.importorskip("torch")

import hcg  # noqa: E402
from hcg import config as cfg  # noqa: E402
from hcg.agent.agent import Agent  # noqa: E402
from hcg.data.collect import collect  # noqa: E402
from hcg.eval.evaluate import evaluate  # noqa: E402
from hcg.eval.report import read_episodes  # noqa: E402
from hcg.eval.spread import latent_spread  # noqa: E402
from hcg.eval.stats import mcnemar_exact  # noqa: E402
from hcg.models.networks import load_networks  # noqa: E402
from hcg.runtime import torch_threads  # noqa: E402
from hcg.train.offline import train_offline  # noqa: E402

SCENES_PER_COUNT = 20  # x obstacle counts 3-7: 100 episodes per row


def test_imitation_beats_the_untrained_policy_closed_loop(server, tmp_path):
    config = cfg.load(
        "cpu-small",
        [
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
    rollout = {"perturb_probability": 0.2, "noise_seed": 0, "time_budget_s": 1.0}
    collect(
        server.address,
        run / "clutter",
        scenes=200,
        seed=0,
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
    won = {m: {s for s in seeds if done[(m, s)]["success"]} for m in ("expert_plan", "untrained")}
    only_trained = len(won["expert_plan"] - won["untrained"])
    only_untrained = len(won["untrained"] - won["expert_plan"])
    p = mcnemar_exact(only_trained, only_untrained)
    n = 5 * SCENES_PER_COUNT
    print(f"policy + expert plan {trained['count']} / {n}, untrained {untrained['count']}, p = {p}")
    assert only_trained > only_untrained and p < 0.05, (trained, untrained, p)

    # The jointly trained sampler decodes different latents into different plans: 8 latents
    # from its unit prior (not the narrower draws HCG acts with), rolled 12 steps through the
    # policy, end measurably apart.
    nets, _ = load_networks(config.model_config(), run / "models.pt", device)
    config.online.latent_scale = 1.0
    env = hcg.make_vec(server.address, 4, seed=0, **config.scene_options())
    try:
        obs, info = env.reset(seed=[700_000 + i for i in range(4)])
        agent = Agent(nets.eval(), "hcg", config, env.num_envs, device, seed=0)
        spread = latent_spread(agent, obs, info["world_from_ee"])
    finally:
        env.close()
    assert spread["scenes"] == 4 and spread["latents"] == config.online.num_latents
    assert spread["end_spread_m"] > 0.002, spread
