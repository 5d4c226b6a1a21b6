"""Statistics over seeds: bootstrap confidence intervals and the interquartile mean.

With few seeds (the paper used 5) a mean +- std hides how uncertain the mean is; the
report adds a percentile-bootstrap 95% confidence interval of the mean and the IQM
(Agarwal et al. 2021, "Deep RL at the edge of the statistical precipice"), the mean of
the middle 50% of the values, which is robust to one outlying seed.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

#: Numbers to summarise: a sequence or a 1-D array.
Floats = Sequence[float] | np.ndarray


def iqm(values: Floats) -> float:
    """Interquartile mean: the mean after cutting ``floor(n / 4)`` values at each end
    (``scipy.stats.trim_mean(values, 0.25)``)."""
    x = np.sort(np.asarray(values, dtype=np.float64))
    if x.size == 0:
        return math.nan
    cut = int(0.25 * x.size)
    return float(x[cut : x.size - cut].mean())


def bootstrap_ci(
    values: Floats,
    *,
    confidence: float = 0.95,
    resamples: int = 10_000,
    statistic: str = "mean",
    seed: int = 0,
) -> tuple[float, float]:
    """Percentile-bootstrap confidence interval of the mean (or IQM) of ``values``.

    Resamples the values with replacement ``resamples`` times; the interval is the
    ``(1 - confidence) / 2`` and ``(1 + confidence) / 2`` quantiles of the statistic.
    One value gives a zero-width interval at that value; none gives (nan, nan).
    """
    if not 0 < confidence < 1:
        raise ValueError(f"confidence must be in (0, 1), got {confidence}")
    if resamples < 1:
        raise ValueError(f"resamples must be >= 1, got {resamples}")
    if statistic not in ("mean", "iqm"):
        raise ValueError(f"statistic must be 'mean' or 'iqm', got {statistic!r}")
    x = np.asarray(values, dtype=np.float64)
    if x.size == 0:
        return math.nan, math.nan
    rng = np.random.default_rng(seed)
    samples = x[rng.integers(0, x.size, size=(resamples, x.size))]  # [R, n]
    if statistic == "mean":
        stats = samples.mean(1)
    else:
        samples.sort(axis=1)
        cut = int(0.25 * x.size)
        stats = samples[:, cut : x.size - cut].mean(1)
    lo, hi = np.quantile(stats, [(1 - confidence) / 2, (1 + confidence) / 2])
    return float(lo), float(hi)


def summarize(values: Floats, resamples: int = 10_000) -> dict[str, float]:
    """n, mean, std (population, as the learning checks report), 95% CI of the mean, IQM."""
    x = np.asarray(values, dtype=np.float64)
    lo, hi = bootstrap_ci(x, resamples=resamples)
    return {
        "n": int(x.size),
        "mean": float(x.mean()) if x.size else math.nan,
        "std": float(x.std()) if x.size else math.nan,
        "ci_low": lo,
        "ci_high": hi,
        "iqm": iqm(x),
    }


def indistinguishable(values: Floats, ref_mean: float, ref_se: float) -> str:
    """ "random" if the mean of ``values`` is within 1.96 standard errors of ``ref_mean``
    (the values' own standard error, 0 for a single value, combined with ``ref_se``),
    else "above" or "below"."""
    x = np.asarray(values, dtype=np.float64)
    se_x = float(x.std(ddof=1) / np.sqrt(x.size)) if x.size > 1 else 0.0
    se = float(np.hypot(se_x, ref_se))
    diff = float(x.mean()) - ref_mean
    if abs(diff) <= 1.96 * se:
        return "random"
    return "above" if diff > 0 else "below"


# ------------------------------------------------------------------ two arms compared
#
# Two variants' seeds (the CRs of arm A and arm B) compared three ways: the difference
# of the means with Welch's confidence interval (no equal-variance assumption), an exact
# permutation p (no normality assumption either: with 10 seeds per arm every one of the
# C(20, 10) = 184,756 splits is enumerated) and the TOST equivalence test at a margin.
# Student's t comes from the regularized incomplete beta function, so that no SciPy is
# needed (it is not a dependency).

#: Splits enumerated exactly up to this many; beyond it a seeded Monte-Carlo.
MAX_EXACT_SPLITS = 200_000
#: Random splits of the Monte-Carlo permutation test.
PERMUTATION_RESAMPLES = 100_000
#: Fewer seeds than this in an arm: the comparison carries ``SMALL_N_NOTE``.
SMALL_N = 5
SMALL_N_NOTE = (
    "n < 5 in an arm: bootstrap CIs at n = 3 are the sample range (a resampled mean "
    "cannot leave the seeds' own span), Welch's interval rests on a variance of a few "
    "values, and an exact permutation p cannot go below {min_p:.3g} here"
)


def _beta_continued_fraction(a: float, b: float, x: float) -> float:
    """The continued fraction of ``I_x(a, b)`` by the modified Lentz method (Numerical
    Recipes, 2nd ed., section 6.4); converges fast for ``x < (a + 1) / (a + b + 2)``."""
    tiny, eps = 1e-300, 1e-15

    def step(num: float, c: float, d: float) -> tuple[float, float, float]:
        """One Lentz step with coefficient ``num``: the new ``c``, ``d`` and their product."""
        d = 1.0 + num * d
        d = 1.0 / (d if abs(d) > tiny else tiny)
        c = 1.0 + num / c
        c = c if abs(c) > tiny else tiny
        return c, d, c * d

    c, d = 1.0, 1.0 - (a + b) * x / (a + 1.0)
    d = 1.0 / (d if abs(d) > tiny else tiny)
    h = d
    for m in range(1, 10_000):
        m2 = 2 * m
        c, d, delta = step(m * (b - m) * x / ((a - 1.0 + m2) * (a + m2)), c, d)  # even term
        h *= delta
        c, d, delta = step(-(a + m) * (a + b + m) * x / ((a + m2) * (a + 1.0 + m2)), c, d)
        h *= delta
        if abs(delta - 1.0) < eps:
            break
    return h


def regularized_beta(x: float, a: float, b: float) -> float:
    """``I_x(a, b)``, the regularized incomplete beta function, for ``0 <= x <= 1``."""
    if not 0.0 <= x <= 1.0:
        raise ValueError(f"x must be in [0, 1], got {x}")
    if x in (0.0, 1.0):
        return x
    log_front = (
        math.lgamma(a + b) - math.lgamma(a) - math.lgamma(b) + a * math.log(x) + b * math.log1p(-x)
    )
    # The fraction converges on one side of the mean; the symmetry I_x(a, b) = 1 -
    # I_{1-x}(b, a) covers the other.
    if x < (a + 1.0) / (a + b + 2.0):
        return math.exp(log_front) * _beta_continued_fraction(a, b, x) / a
    return 1.0 - math.exp(log_front) * _beta_continued_fraction(b, a, 1.0 - x) / b


def t_cdf(t: float, df: float) -> float:
    """Student's t distribution function ``P(T <= t)`` with ``df`` degrees of freedom."""
    if not df > 0:
        raise ValueError(f"df must be > 0, got {df}")
    if math.isnan(t):
        return math.nan
    if math.isinf(t):
        return 1.0 if t > 0 else 0.0
    tail = 0.5 * regularized_beta(df / (df + t * t), df / 2.0, 0.5)  # P(T > |t|)
    return 1.0 - tail if t > 0 else tail


def t_ppf(p: float, df: float) -> float:
    """Student's t quantile: the ``t`` with ``t_cdf(t, df) == p`` (bisection to 1e-12)."""
    if not 0.0 < p < 1.0:
        raise ValueError(f"p must be in (0, 1), got {p}")
    if p == 0.5:
        return 0.0
    if p < 0.5:
        return -t_ppf(1.0 - p, df)
    lo, hi = 0.0, 1.0
    while t_cdf(hi, df) < p:  # bracket the quantile
        lo, hi = hi, 2.0 * hi
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if t_cdf(mid, df) < p:
            lo = mid
        else:
            hi = mid
        if hi - lo <= 1e-12 * max(1.0, hi):
            break
    return 0.5 * (lo + hi)


def _arm(values: Floats, name: str) -> np.ndarray:
    x = np.asarray(values, dtype=np.float64).reshape(-1)
    if x.size == 0:
        raise ValueError(f"arm {name} has no values")
    if not np.isfinite(x).all():
        raise ValueError(f"arm {name} holds a non-finite value: {x.tolist()}")
    return x


def welch(a: Floats, b: Floats, confidence: float = 0.95) -> dict[str, float]:
    """Difference of the means ``mean(a) - mean(b)`` with Welch's ``confidence`` interval:
    the standard error ``sqrt(s_a^2 / n_a + s_b^2 / n_b)`` (sample variances), the
    Welch-Satterthwaite degrees of freedom, the t statistic and its two-sided p. Needs two
    values per arm; with no spread in either arm the interval is the difference itself."""
    if not 0 < confidence < 1:
        raise ValueError(f"confidence must be in (0, 1), got {confidence}")
    x, y = _arm(a, "a"), _arm(b, "b")
    if x.size < 2 or y.size < 2:
        raise ValueError(f"Welch's test needs 2 values per arm, got {x.size} and {y.size}")
    diff = float(x.mean() - y.mean())
    va, vb = float(x.var(ddof=1)) / x.size, float(y.var(ddof=1)) / y.size
    se = math.sqrt(va + vb)
    if se == 0.0:  # both arms constant: no spread to test against
        return {"diff": diff, "se": 0.0, "df": float(x.size + y.size - 2), "t": math.nan,
                "p": 1.0 if diff == 0 else 0.0, "ci_low": diff, "ci_high": diff}  # fmt: skip
    df = (va + vb) ** 2 / (va**2 / (x.size - 1) + vb**2 / (y.size - 1))
    t = diff / se
    half = t_ppf(0.5 + confidence / 2.0, df) * se
    p = 2.0 * t_cdf(-abs(t), df)
    return {"diff": diff, "se": se, "df": df, "t": t, "p": min(p, 1.0),
            "ci_low": diff - half, "ci_high": diff + half}  # fmt: skip


def permutation_p(
    a: Floats,
    b: Floats,
    *,
    max_exact: int = MAX_EXACT_SPLITS,
    resamples: int = PERMUTATION_RESAMPLES,
    seed: int = 0,
) -> dict[str, Any]:
    """Two-sided permutation p of the difference of the means: the share of the splits
    of the pooled values into arms of ``len(a)`` and ``len(b)`` whose ``|mean difference|``
    is at least the observed one. Every split is enumerated when there are at most
    ``max_exact`` (``exact``: True, ``count``: the splits); otherwise ``resamples`` random
    splits from ``seed`` give ``(1 + hits) / (1 + resamples)`` (Phipson and Smyth 2010:
    never 0), with ``exact`` False and ``count`` the resamples."""
    x, y = _arm(a, "a"), _arm(b, "b")
    pooled = np.concatenate([x, y])
    n, na, nb = pooled.size, x.size, y.size
    observed = abs(float(x.mean() - y.mean()))
    # Splits whose difference equals the observed one up to rounding count as reaching it.
    tol = 1e-9 * max(1.0, float(np.abs(pooled).max()))
    total = float(pooled.sum())
    splits = math.comb(n, na)
    if splits <= max_exact:
        index = np.fromiter(
            itertools.chain.from_iterable(itertools.combinations(range(n), na)),
            dtype=np.int64,
            count=splits * na,
        ).reshape(splits, na)
        sum_a = pooled[index].sum(axis=1)
        diffs = np.abs(sum_a / na - (total - sum_a) / nb)
        hits = int((diffs >= observed - tol).sum())
        return {"p": hits / splits, "exact": True, "count": splits}
    if resamples < 1:
        raise ValueError(f"resamples must be >= 1, got {resamples}")
    rng = np.random.default_rng(seed)
    hits, done = 0, 0
    while done < resamples:  # in chunks: memory stays at chunk x n
        k = min(10_000, resamples - done)
        perm = rng.permuted(np.broadcast_to(pooled, (k, n)).copy(), axis=1)
        sum_a = perm[:, :na].sum(axis=1)
        hits += int((np.abs(sum_a / na - (total - sum_a) / nb) >= observed - tol).sum())
        done += k
    return {"p": (1 + hits) / (1 + resamples), "exact": False, "count": resamples, "seed": seed}


def tost(a: Floats, b: Floats, margin: float, alpha: float = 0.05) -> dict[str, Any]:
    """Two one-sided Welch t-tests of equivalence within ``+-margin``: H0 ``mean(a) -
    mean(b) <= -margin`` and H0 ``>= +margin``. ``p`` is the larger one-sided p;
    ``equivalent`` when ``p < alpha``, which is the same as the ``1 - 2 alpha`` Welch
    interval (``ci_low``, ``ci_high``) lying inside ``(-margin, +margin)``."""
    if not margin > 0:
        raise ValueError(f"margin must be > 0, got {margin}")
    if not 0 < alpha < 0.5:
        raise ValueError(f"alpha must be in (0, 0.5), got {alpha}")
    w = welch(a, b, confidence=1.0 - 2.0 * alpha)
    diff, se, df = w["diff"], w["se"], w["df"]
    if se == 0.0:
        p_lower = p_upper = 0.0 if -margin < diff < margin else 1.0
    else:
        p_lower = 1.0 - t_cdf((diff + margin) / se, df)  # against diff <= -margin
        p_upper = t_cdf((diff - margin) / se, df)  # against diff >= +margin
    p = max(p_lower, p_upper)
    return {"margin": margin, "alpha": alpha, "p_lower": p_lower, "p_upper": p_upper, "p": p,
            "equivalent": bool(p < alpha), "ci_low": w["ci_low"], "ci_high": w["ci_high"]}  # fmt: skip


def compare_arms(
    a: Floats,
    b: Floats,
    *,
    margin: float = 15.0,
    confidence: float = 0.95,
    max_exact: int = MAX_EXACT_SPLITS,
    resamples: int = PERMUTATION_RESAMPLES,
    seed: int = 0,
) -> dict[str, Any]:
    """Arm A against arm B: the means, the Welch CI of the difference (``diff``,
    ``ci_low``, ``ci_high``, ``df``, ``welch_p``), the permutation p (``perm_p``,
    ``perm_exact``, ``perm_count``), the TOST verdict at ``margin`` (``tost_p``,
    ``equivalent``) and ``note``, set when an arm has fewer than ``SMALL_N`` values. With
    one value in an arm the Welch and TOST entries are NaN (None for ``equivalent``)."""
    x, y = _arm(a, "a"), _arm(b, "b")
    out: dict[str, Any] = {"n_a": int(x.size), "n_b": int(y.size), "mean_a": float(x.mean()),
                           "mean_b": float(y.mean()), "diff": float(x.mean() - y.mean())}  # fmt: skip
    if x.size >= 2 and y.size >= 2:
        w = welch(x, y, confidence)
        e = tost(x, y, margin)
        out |= {"ci_low": w["ci_low"], "ci_high": w["ci_high"], "df": w["df"], "welch_p": w["p"],
                "tost_p": e["p"], "equivalent": e["equivalent"]}  # fmt: skip
    else:
        nan = math.nan
        out |= {"ci_low": nan, "ci_high": nan, "df": nan, "welch_p": nan, "tost_p": nan,
                "equivalent": None}  # fmt: skip
    perm = permutation_p(x, y, max_exact=max_exact, resamples=resamples, seed=seed)
    out |= {"perm_p": perm["p"], "perm_exact": perm["exact"], "perm_count": perm["count"],
            "margin": margin, "confidence": confidence}  # fmt: skip
    out["note"] = ""
    if min(x.size, y.size) < SMALL_N:
        splits = math.comb(x.size + y.size, x.size)
        min_p = min(1.0, (2.0 if x.size == y.size else 1.0) / splits)
        out["note"] = SMALL_N_NOTE.format(min_p=min_p)
    return out


def compare_pairs(
    arms: Mapping[str, Floats], margin: float = 15.0, min_runs: int = 1, **keys: Any
) -> list[dict[str, Any]]:
    """``compare_arms`` of every two arms with at least ``min_runs`` values, in the arms'
    order (A before B), each row ``keys`` (what was compared), ``a``, ``b``, then the
    statistics."""
    labels = [k for k, v in arms.items() if len(v) >= min_runs]
    return [
        {**keys, "a": a, "b": b, **compare_arms(arms[a], arms[b], margin=margin)}
        for i, a in enumerate(labels)
        for b in labels[i + 1 :]
    ]


def decision(c: dict[str, Any], min_runs: int = 0, alpha: float = 0.05) -> str:
    """The words a pre-registered comparison's rule allows (results/mira-vs-masac/
    protocol.md), from a ``compare_arms`` result at 95% confidence, in this order:
    "better" (Welch CI above 0 and permutation p < ``alpha``), "worse" (below 0 and p <
    ``alpha``), "equivalent within +-M" (TOST rejects both one-sided hypotheses at
    ``alpha``: the 90% CI inside the margin), else "not distinguishable"; "not yet
    tested" while an arm has fewer than ``min_runs`` runs."""
    if min(c["n_a"], c["n_b"]) < max(min_runs, 2):
        return "not yet tested"
    significant = c["perm_p"] < alpha
    if significant and c["ci_low"] > 0:
        return "better"
    if significant and c["ci_high"] < 0:
        return "worse"
    if c["equivalent"]:
        return f"equivalent within +-{c['margin']:g}"
    return "not distinguishable"


def comparison_cells(c: dict[str, Any], digits: int = 1) -> list[str]:
    """A ``compare_arms`` result as table cells: n, difference [Welch CI], Welch p,
    permutation p (exact or Monte-Carlo, with its count), TOST verdict at the margin."""

    def num(v: float, d: int = digits) -> str:
        return "nan" if v != v else f"{v:.{d}f}"

    perm = f"{c['perm_p']:.3g} ({'exact, ' if c['perm_exact'] else 'Monte-Carlo, '}"
    perm += f"{c['perm_count']:,} {'splits' if c['perm_exact'] else 'random splits, seed 0'})"
    if c["equivalent"] is None:
        verdict = "- (needs 2 seeds per arm)"
    else:
        word = "equivalent" if c["equivalent"] else "not shown equivalent"
        verdict = f"{word} within +-{c['margin']:g} (p {c['tost_p']:.3g})"
    return [
        f"{c['n_a']} vs {c['n_b']}",
        f"{num(c['diff'])} [{num(c['ci_low'])}, {num(c['ci_high'])}]",
        "-" if c["welch_p"] != c["welch_p"] else f"{c['welch_p']:.3g}",
        perm,
        verdict,
    ]


#: The header of ``comparison_cells``'s table (after the two arms' columns).
COMPARISON_HEADER = (
    "n",
    "difference [Welch 95% CI]",
    "Welch p",
    "permutation p",
    "TOST",
)


def gap_closed(
    arm: Floats,
    base: Floats,
    oracle: Floats,
    *,
    resamples: int = 10_000,
    confidence: float = 0.95,
    seed: int = 0,
) -> dict[str, Any]:
    """The share of the oracle's gain over ``base`` that ``arm`` recovers:
    ``(mean(arm) - mean(base)) / (mean(oracle) - mean(base))``, with a percentile-bootstrap
    interval that resamples each arm's seeds on its own (the three arms are independent
    runs). ``oracle_clear``: the Welch ``confidence`` CI of ``oracle - base`` lies above
    0. Where it does not, the denominator can be 0 or negative and the ratio means
    nothing; the caller reports it as undefined (``ratio`` is still given)."""
    x, b, o = _arm(arm, "arm"), _arm(base, "base"), _arm(oracle, "oracle")
    gain = float(o.mean() - b.mean())
    ratio = float(x.mean() - b.mean()) / gain if gain != 0.0 else math.nan
    clear = b.size >= 2 and o.size >= 2 and welch(o, b, confidence)["ci_low"] > 0
    rng = np.random.default_rng(seed)

    def means(v: np.ndarray) -> np.ndarray:  # [resamples] bootstrap means of one arm
        return v[rng.integers(0, v.size, (resamples, v.size))].mean(axis=1)

    mx, mb, mo = means(x), means(b), means(o)
    denom = mo - mb
    with np.errstate(divide="ignore", invalid="ignore"):
        boot = np.where(denom != 0.0, (mx - mb) / denom, np.nan)
    boot = boot[np.isfinite(boot)]
    tail = (1.0 - confidence) / 2.0
    lo, hi = np.quantile(boot, [tail, 1.0 - tail]) if boot.size else (math.nan, math.nan)
    return {"ratio": ratio, "ci_low": float(lo), "ci_high": float(hi),
            "oracle_gain": gain, "oracle_clear": bool(clear)}  # fmt: skip
