"""Seeded kill points for the kill-and-resume tests: with ``HCG_KILL_AT=SITE:K`` a process
kills itself (SIGKILL, as a lost machine would end it) right after the K-th write of a
checkpoint or unit at ``SITE`` (1-based, counted in this process); with ``SITE:K:mid`` it
dies in the middle of that write instead, leaving a torn temporary file or line behind.

Sites: ``offline`` (a phase's checkpoint), ``dagger`` (a DAgger round's wave of episodes
stored: the policy's, the single-object policy's or BC's own), ``online`` (an online
checkpoint), ``eval`` (an episode line of ``episodes.jsonl``), ``chunk`` (a dataset chunk
written by ``collect`` or a DAgger round). Unset, every call is a no-op costing a dictionary
lookup."""

from __future__ import annotations

import os
import signal
from collections.abc import Callable

ENV = "HCG_KILL_AT"
SITES = ("offline", "dagger", "online", "eval", "chunk")
_counts: dict[str, int] = {}


def _target() -> tuple[str, int, bool] | None:
    spec = os.environ.get(ENV)
    if not spec:
        return None
    parts = spec.split(":")
    if len(parts) not in (2, 3) or parts[0] not in SITES or not parts[1].isdigit():
        raise ValueError(f"{ENV}={spec!r}: want SITE:K or SITE:K:mid with SITE one of {SITES}")
    if len(parts) == 3 and parts[2] != "mid":
        raise ValueError(f"{ENV}={spec!r}: the third part can only be 'mid'")
    return parts[0], int(parts[1]), len(parts) == 3


def die() -> None:
    os.kill(os.getpid(), signal.SIGKILL)


def write(site: str, data: bytes, put: Callable[[bytes], None]) -> None:
    """Writes ``data`` through ``put`` as the next write at ``site``: whole, or (the kill
    point ``SITE:K:mid`` of this write) its first half, then dies. Counts the write."""
    target = _target()
    count = _counts.get(site, 0) + 1
    _counts[site] = count
    if target is not None and target[:2] == (site, count) and target[2]:
        put(data[: len(data) // 2])
        die()
    put(data)


def written(site: str) -> None:
    """After the write ``write`` just counted at ``site`` is complete (renamed into place,
    fsynced): dies here at the kill point ``SITE:K`` of it."""
    target = _target()
    if target is not None and target == (site, _counts.get(site, 0), False):
        die()


def reached(site: str) -> None:
    """A unit boundary at ``site`` without a write of its own: counts it, then as ``written``."""
    _counts[site] = _counts.get(site, 0) + 1
    written(site)
