"""The evaluation's statistics (hcg.eval.stats) against scipy's, over grids of counts: the
Wilson score interval against `binomtest(k, n).proportion_ci(method="wilson")`, the exact
McNemar test against the two-sided exact binomial test of the discordant pairs, the paired
comparison's counts against a direct tally, and the mean's standard error against
`scipy.stats.sem`. No server, no torch."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import stats as sp

from hcg.eval import stats

# Every count up to 60 (the small samples where the formulas' edge cases live), then the
# evaluation's set sizes (validation 120, test 300) and a large one.
SIZES = [*range(0, 61), 100, 120, 300, 1000]


def counts(n: int) -> range | list[int]:
    """Every k for small n, else a spread of k including both ends and their neighbours."""
    if n <= 60:
        return range(n + 1)
    return sorted({0, 1, 2, n // 10, n // 4, n // 3, n // 2, n - 2, n - 1, n} | {3 * n // 4})


def test_z_is_scipys_two_sided_95_percent_quantile():
    assert stats.Z_95 == pytest.approx(sp.norm.ppf(0.975), abs=1e-15)


@pytest.mark.parametrize("confidence", [0.95, 0.8, 0.99])
def test_wilson_interval_is_scipys_over_a_grid(confidence):
    z = sp.norm.ppf(0.5 + confidence / 2)
    compared = 0
    for n in SIZES:
        if n == 0:
            continue
        for k in counts(n):
            lo, hi = stats.wilson_interval(k, n, z=z)
            want = sp.binomtest(k, n).proportion_ci(confidence_level=confidence, method="wilson")
            assert lo == pytest.approx(want.low, abs=1e-12), (k, n)
            assert hi == pytest.approx(want.high, abs=1e-12), (k, n)
            assert 0.0 <= lo <= k / n <= hi <= 1.0, (k, n)
            compared += 1
    assert compared == sum(len(counts(n)) for n in SIZES if n > 0)


def test_wilson_interval_edges():
    assert stats.wilson_interval(0, 0) == (0.0, 1.0)
    for n in (1, 7, 300):
        assert stats.wilson_interval(0, n)[0] == 0.0
        assert stats.wilson_interval(n, n)[1] == 1.0
    for k, n in ((-1, 5), (6, 5), (0, -1)):
        with pytest.raises(ValueError):
            stats.wilson_interval(k, n)


def test_mcnemar_exact_is_the_binomial_test_of_the_discordant_pairs():
    """Under "no difference" each discordant scene is a fair coin: the exact McNemar p-value
    is scipy's two-sided exact binomial test of `only_a` successes in `only_a + only_b`."""
    compared = 0
    for n in SIZES:
        for only_a in counts(n):
            only_b = n - only_a
            p = stats.mcnemar_exact(only_a, only_b)
            want = 1.0 if n == 0 else sp.binomtest(only_a, n, 0.5).pvalue
            assert p == pytest.approx(want, rel=1e-9), (only_a, only_b)
            assert p == stats.mcnemar_exact(only_b, only_a), (only_a, only_b)  # symmetric
            assert 0.0 < p <= 1.0
            compared += 1
    assert compared == sum(len(counts(n)) for n in SIZES)


def test_mcnemar_exact_decides_as_scipy_at_5_percent():
    """The decision the evaluation reports (p < 0.05) over every split of up to 60
    discordant scenes, the region where it flips."""
    for n in range(1, 61):
        for only_a in range(n + 1):
            ours = stats.mcnemar_exact(only_a, n - only_a) < 0.05
            assert ours == (sp.binomtest(only_a, n, 0.5).pvalue < 0.05), (only_a, n)


def test_paired_with_tallies_the_common_scenes():
    rng = np.random.default_rng(0)
    for trial in range(50):
        seeds_a = rng.choice(200, size=rng.integers(0, 120), replace=False)
        seeds_b = rng.choice(200, size=rng.integers(0, 120), replace=False)
        a = [{"seed": int(s), "success": float(rng.random() < 0.6)} for s in seeds_a]
        b = [{"seed": int(s), "success": float(rng.random() < 0.4)} for s in seeds_b]
        got = stats.paired_with(a, b)
        sa = {e["seed"]: e["success"] >= 0.5 for e in a}
        sb = {e["seed"]: e["success"] >= 0.5 for e in b}
        common = set(sa) & set(sb)
        table = {
            "both": sum(sa[s] and sb[s] for s in common),
            "only_reference": sum(sa[s] and not sb[s] for s in common),
            "only_this": sum(sb[s] and not sa[s] for s in common),
            "neither": sum(not sa[s] and not sb[s] for s in common),
        }
        assert got["scenes"] == len(common), trial
        assert {k: got[k] for k in table} == table, trial
        discordant = table["only_reference"] + table["only_this"]
        want = 1.0 if discordant == 0 else sp.binomtest(table["only_reference"], discordant).pvalue
        assert got["p_mcnemar"] == pytest.approx(want, rel=1e-9), trial


def test_rate_counts_and_intervals():
    for n in (0, 1, 5, 120):
        for k in counts(n):
            episodes = [{"success": 1.0}] * k + [{"success": 0.0}] * (n - k)
            r = stats.rate(episodes, "success")
            if n == 0:
                assert r == {"count": 0, "n": 0, "rate": None, "lo": None, "hi": None}
                continue
            ci = sp.binomtest(k, n).proportion_ci(method="wilson")
            assert (r["count"], r["n"], r["rate"]) == (k, n, k / n)
            assert (r["lo"], r["hi"]) == pytest.approx((ci.low, ci.high), abs=1e-12)


@pytest.mark.parametrize("n", [0, 1, 2, 3, 10, 300])
def test_mean_se_is_scipys(n):
    values = np.random.default_rng(n).normal(2.0, 3.0, size=n)
    got = stats.mean_se(values.tolist())
    assert got["n"] == n
    if n == 0:
        assert got == {"mean": None, "std": None, "se": None, "n": 0}
        return
    assert got["mean"] == pytest.approx(float(np.mean(values)), rel=1e-12)
    if n == 1:
        assert got["std"] is None and got["se"] is None
        return
    assert got["std"] == pytest.approx(float(np.std(values, ddof=1)), rel=1e-12)
    assert got["se"] == pytest.approx(float(sp.sem(values)), rel=1e-12)
    assert math.isfinite(got["se"])
