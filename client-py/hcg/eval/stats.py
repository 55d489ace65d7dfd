"""The statistics of the evaluation tables: Wilson score intervals of rates, the exact McNemar
test of two rows on the same scenes, means with standard errors. Plain Python and numpy; no
torch."""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

Z_95 = 1.959963984540054


def wilson_interval(successes: int, n: int, z: float = Z_95) -> tuple[float, float]:
    """The Wilson score interval of a binomial rate (z = 1.96: 95%). For n = 0 the whole
    range (0, 1): no episodes, no information."""
    if n < 0 or not 0 <= successes <= n:
        raise ValueError(f"need 0 <= successes <= n, got {successes} of {n}")
    if n == 0:
        return 0.0, 1.0
    p = successes / n
    z2 = z * z
    denom = 1.0 + z2 / n
    centre = (p + z2 / (2 * n)) / denom
    half = z / denom * math.sqrt(p * (1 - p) / n + z2 / (4 * n * n))
    lo = 0.0 if successes == 0 else max(0.0, centre - half)
    hi = 1.0 if successes == n else min(1.0, centre + half)
    return lo, hi


def mcnemar_exact(only_a: int, only_b: int) -> float:
    """Two-sided exact McNemar p-value: under 'no difference' each discordant scene (one of
    the two succeeded) is a fair coin."""
    n = only_a + only_b
    if n == 0:
        return 1.0
    k = min(only_a, only_b)
    tail = sum(math.comb(n, i) for i in range(k + 1)) / 2.0**n
    return min(1.0, 2.0 * tail)


def rate(episodes: Sequence[dict], key: str) -> dict:
    """``{"count", "n", "rate", "lo", "hi"}``: episodes with ``key`` set, and the 95% Wilson
    interval (rate, lo and hi None without episodes)."""
    n = len(episodes)
    count = int(sum(float(ep[key]) >= 0.5 for ep in episodes))
    if n == 0:
        return {"count": 0, "n": 0, "rate": None, "lo": None, "hi": None}
    lo, hi = wilson_interval(count, n)
    return {"count": count, "n": n, "rate": count / n, "lo": lo, "hi": hi}


def mean_se(values: Sequence[float]) -> dict:
    """Mean, sample std and standard error of the mean (None where undefined)."""
    v = np.asarray(values, float)
    if len(v) == 0:
        return {"mean": None, "std": None, "se": None, "n": 0}
    std = float(v.std(ddof=1)) if len(v) > 1 else None
    se = std / math.sqrt(len(v)) if std is not None else None
    return {"mean": float(v.mean()), "std": std, "se": se, "n": len(v)}


def paired_with(reference: Sequence[dict], other: Sequence[dict]) -> dict:
    """Success of two rows on the scenes (seeds) both ran: how many both / only the reference /
    only the other / neither solved, and the exact McNemar p-value."""
    ref = {ep["seed"]: float(ep["success"]) >= 0.5 for ep in reference}
    oth = {ep["seed"]: float(ep["success"]) >= 0.5 for ep in other}
    common = [s for s in ref if s in oth]
    both = sum(ref[s] and oth[s] for s in common)
    only_ref = sum(ref[s] and not oth[s] for s in common)
    only_other = sum(oth[s] and not ref[s] for s in common)
    return {
        "scenes": len(common),
        "both": both,
        "only_reference": only_ref,
        "only_this": only_other,
        "neither": len(common) - both - only_ref - only_other,
        "p_mcnemar": mcnemar_exact(only_ref, only_other),
    }
