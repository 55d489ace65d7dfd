"""The agent's modes as one table: per mode where its latent plan comes from, when it replans,
whether the option may switch to the single-object policy, which network acts and which
networks it needs. ``hcg.agent.agent.Agent`` reads the table; no other code switches on a mode's
name. ``eval.rows`` and ``--rows`` are checked against it (``check_rows``).

Latent sources (``AgentMode.latent``):

- ``critic``: ``online.num_latents`` draws of the plan sampler (at ``online.latent_scale``
  when acting greedily, the prior's whole spread while exploring); the critic's highest
  min(Q1, Q2) is kept (with ``random_latent_prob`` a random one while exploring).
- ``expert``: the server's expert plans from the true state; the plan encoder embeds it.
- ``sampled``: one draw of the sampler at ``online.latent_scale``; no critic.
- ``prior_mean``: the sampler's decoder at its prior's mean, m(s) (c = 0 under N(0, I)).
- ``oracle``: the expert's embedding as for ``expert``, then of ``online.num_latents`` draws
  of the sampler at the prior's own spread the one nearest that embedding: a perfect pick
  among the sampler's own proposals (a diagnostic; it reads the expert's plan).
- ``zero``: z = 0. ``none``: the acting network takes no latent.

Replanning (``AgentMode.replan``): ``every`` ``online.replan_every`` steps, ``once`` on an
episode's first step, ``never``; with ``replan_above_remaining`` only while the env has more
steps left than that (``obs["remaining"]``). A switched env (the option fired) replans no more.

The option (``AgentMode.option``): by default it may fire only in the last
``online.option_window`` steps of the plan (the policy's predicted steps to go) when G(s) >
``online.option_threshold``. A mode with ``switch_remaining`` asks instead the env's steps
left: G(s) > the threshold and fewer than ``switch_remaining`` left, or (forced, whatever G
says) fewer than ``force_switch_remaining`` left. ``hcg_paper_rule`` is the original's test
rule this way (docs/evaluation.md#the-papers-test-rule): a new latent every 12 steps while
more than 28 of its 70 are left (its step < 42), the switch at G > 0.7 with under 15 left or
forced with under 5."""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

LATENTS = ("critic", "expert", "sampled", "prior_mean", "oracle", "zero", "none")
REPLANS = ("every", "once", "never")
ACTORS = ("policy", "bc_policy", "single", "expert")
NETWORKS = ("trained", "untrained", "none")
RULE_FIELDS = ("replan_above_remaining", "switch_remaining", "force_switch_remaining")


@dataclass(frozen=True)
class AgentMode:
    """One way to act; see the module doc for the values of each field."""

    name: str
    label: str  # the row's name in the evaluation's tables
    latent: str  # where the plan-conditioned policy's latent comes from (LATENTS)
    replan: str  # when the latent is chosen again (REPLANS)
    option: bool  # G(s) may hand the episode to the single-object policy
    actor: str  # which network acts (ACTORS; ``expert``: the expert's plan tracked, no network)
    networks: str = "trained"  # the run's networks, freshly initialised ones, or none
    needs: tuple[str, ...] = ()  # the networks it runs (``hcg.models.networks.NAMES``)
    plans: bool = False  # asks the server's expert for plans while acting
    # The rule fields, 0 (off) in every mode but the paper's test rule (the protocol's
    # definition lists them only where a mode sets them):
    replan_above_remaining: int = 0  # a new latent only while more steps than this are left
    switch_remaining: int = 0  # the option fires on G with fewer steps left (0: the window)
    force_switch_remaining: int = 0  # the switch is forced with fewer steps left (0: never)

    def __post_init__(self) -> None:
        for field, value, allowed in (
            ("latent", self.latent, LATENTS),
            ("replan", self.replan, REPLANS),
            ("actor", self.actor, ACTORS),
            ("networks", self.networks, NETWORKS),
        ):
            if value not in allowed:
                raise ValueError(f"mode {self.name!r}: {field} {value!r} not in {allowed}")
        for field in RULE_FIELDS:
            if getattr(self, field) < 0:
                raise ValueError(f"mode {self.name!r}: {field} must be >= 0")
        if (self.switch_remaining or self.force_switch_remaining) and not self.option:
            raise ValueError(f"mode {self.name!r}: a switch rule needs option=True")

    def replans_at(self, t: int, replan_every: int, remaining: int | None = None) -> bool:
        """Whether an env that has acted ``t`` steps of its episode (and not switched), with
        ``remaining`` steps left in it (the env's ``obs["remaining"]``), chooses its latent
        now."""
        if self.replan == "never":
            return False
        if self.replan_above_remaining:
            if remaining is None:
                raise ValueError(f"mode {self.name!r} replans by the env's remaining steps")
            if remaining <= self.replan_above_remaining:
                return False
        if self.replan == "once":
            return t == 0
        return t % replan_every == 0


HIERARCHY = ("sampler", "critic", "policy", "classifier", "single")
# The original's test rule (docs/evaluation.md#the-papers-test-rule): 70-step episodes, a new
# latent every replan_every (12) steps while step < 42, the switch on G with under 15 steps left,
# forced with under 5. The 42 is held as steps left, 70 - 42 = 28, as the rule's other two
# thresholds are, so the rule reads the env's remaining steps alone; on its 70-step episodes
# (the test_paper_rule set) that is step < 42 exactly.
PAPER_HORIZON = 70
PAPER_REPLAN_UNTIL_STEP = 42
PAPER_SWITCH_REMAINING = 15
PAPER_FORCED_SWITCH_REMAINING = 5

MODES: dict[str, AgentMode] = {
    m.name: m
    for m in (
        AgentMode("hcg", "HCG (full)", "critic", "every", True, "policy", needs=HIERARCHY),
        AgentMode(
            "expert_plan",
            "policy + expert plan",
            "expert",
            "every",
            False,
            "policy",
            needs=("plan_encoder", "policy"),
            plans=True,
        ),
        AgentMode(
            "bc", "BC (no latent)", "none", "never", False, "bc_policy", needs=("bc_policy",)
        ),
        AgentMode(
            "zero_latent",
            "policy + zero latent",
            "zero",
            "never",
            False,
            "policy",
            needs=("policy",),
        ),
        AgentMode(
            "no_replan", "HCG, no replanning", "critic", "once", True, "policy", needs=HIERARCHY
        ),
        AgentMode(
            "no_option",
            "HCG, no option switch",
            "critic",
            "every",
            False,
            "policy",
            needs=("sampler", "critic", "policy"),
        ),
        AgentMode(
            "open_loop_expert",
            "expert, planned once from the true state",
            "none",
            "once",
            False,
            "expert",
            networks="none",
            plans=True,
        ),
        AgentMode(
            "untrained",
            "untrained HCG",
            "critic",
            "every",
            True,
            "policy",
            networks="untrained",
            needs=HIERARCHY,
        ),
        AgentMode(
            "single",
            "single-object policy alone",
            "none",
            "never",
            False,
            "single",
            needs=("single",),
        ),
        AgentMode(
            "sampled",
            "policy + sampled latent",
            "sampled",
            "every",
            False,
            "policy",
            needs=("sampler", "policy"),
        ),
        AgentMode(
            "prior_mean",
            "policy + the prior's mean",
            "prior_mean",
            "every",
            False,
            "policy",
            needs=("sampler", "policy"),
        ),
        AgentMode(
            "oracle_best_of_n",
            "policy + the prior draw nearest the expert's plan",
            "oracle",
            "every",
            False,
            "policy",
            needs=("plan_encoder", "sampler", "policy"),
            plans=True,
        ),
        AgentMode(
            "hcg_paper_rule",
            "HCG, the paper's test rule",
            "critic",
            "every",
            True,
            "policy",
            needs=HIERARCHY,
            replan_above_remaining=PAPER_HORIZON - PAPER_REPLAN_UNTIL_STEP,
            switch_remaining=PAPER_SWITCH_REMAINING,
            force_switch_remaining=PAPER_FORCED_SWITCH_REMAINING,
        ),
    )
}
MODE_NAMES = {name: m.label for name, m in MODES.items()}


def mode(name: str) -> AgentMode:
    """The mode called ``name``; a ValueError naming the known modes otherwise."""
    try:
        return MODES[name]
    except KeyError:
        raise ValueError(f"unknown mode {name!r}; known modes: {list(MODES)}") from None


def check_rows(rows: Iterable[str], what: str = "eval rows") -> tuple[str, ...]:
    """``rows`` as a tuple once every one is a known mode; a ValueError naming the unknown ones
    and the known modes otherwise."""
    rows = tuple(rows)
    unknown = [r for r in rows if r not in MODES]
    if unknown:
        raise ValueError(f"unknown {what} {unknown}; known modes: {list(MODES)}")
    return rows


def row_name(name: str) -> str:
    """A row's name in the tables (its mode's label; the key itself for unknown keys)."""
    return MODE_NAMES.get(name, name)
