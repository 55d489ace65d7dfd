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
episode's first step, ``never``. A switched env (the option fired) replans no more."""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

LATENTS = ("critic", "expert", "sampled", "prior_mean", "oracle", "zero", "none")
REPLANS = ("every", "once", "never")
ACTORS = ("policy", "bc_policy", "single", "expert")
NETWORKS = ("trained", "untrained", "none")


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

    def __post_init__(self) -> None:
        for field, value, allowed in (
            ("latent", self.latent, LATENTS),
            ("replan", self.replan, REPLANS),
            ("actor", self.actor, ACTORS),
            ("networks", self.networks, NETWORKS),
        ):
            if value not in allowed:
                raise ValueError(f"mode {self.name!r}: {field} {value!r} not in {allowed}")

    def replans_at(self, t: int, replan_every: int) -> bool:
        """Whether an env that has acted ``t`` steps of its episode (and not switched) chooses
        its latent now."""
        if self.replan == "never":
            return False
        if self.replan == "once":
            return t == 0
        return t % replan_every == 0


HIERARCHY = ("sampler", "critic", "policy", "classifier", "single")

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
