"""Two arms compared: Student's t without SciPy, Welch's interval, the permutation p and
TOST, against known answers; and the report and compare_runs.py printing them."""

from __future__ import annotations

import itertools
import json
import math
from pathlib import Path

import numpy as np
import pytest

from mira_marl.analysis import stats
from mira_marl.analysis.stats import (
    bootstrap_ci,
    compare_arms,
    comparison_cells,
    gap_closed,
    iqm,
    permutation_p,
    regularized_beta,
    t_cdf,
    t_ppf,
    tost,
    welch,
)
from tests.script_loader import load_script
from tests.test_report_damage import fake_sweep, steady


# ------------------------------------------------------------------------- Student's t
@pytest.mark.parametrize(
    ("p", "df", "t"),
    [  # textbook table values (two-sided 95% and 99%, one-sided 95%)
        (0.975, 9, 2.262), (0.975, 1, 12.706), (0.975, 2, 4.303), (0.975, 30, 2.042),
        (0.995, 9, 3.250), (0.95, 9, 1.833), (0.975, 1e6, 1.960),
    ],
)  # fmt: skip
def test_t_quantiles_match_the_tables(p: float, df: float, t: float) -> None:
    assert t_ppf(p, df) == pytest.approx(t, abs=5e-4)
    assert t_ppf(1 - p, df) == pytest.approx(-t, abs=5e-4)
    assert t_cdf(t_ppf(p, df), df) == pytest.approx(p, abs=1e-12)


def test_t_cdf_has_its_closed_forms() -> None:
    for t in (-7.0, -1.0, -0.3, 0.0, 0.4, 2.0, 50.0):
        # df = 1 is the Cauchy distribution, df = 2 has a closed form too.
        assert t_cdf(t, 1) == pytest.approx(0.5 + math.atan(t) / math.pi, abs=1e-13)
        assert t_cdf(t, 2) == pytest.approx(0.5 + t / (2 * math.sqrt(2 + t * t)), abs=1e-13)
    assert t_cdf(0.0, 7.5) == 0.5 and t_cdf(math.inf, 3) == 1.0 and t_cdf(-math.inf, 3) == 0.0
    for x in (0.0, 0.1, 0.5, 0.93, 1.0):
        assert regularized_beta(x, 1, 1) == pytest.approx(x, abs=1e-14)
        assert regularized_beta(x, 3, 1) == pytest.approx(x**3, abs=1e-14)
        assert regularized_beta(x, 2, 3) + regularized_beta(1 - x, 3, 2) == pytest.approx(1.0)
    assert regularized_beta(0.5, 40, 40) == pytest.approx(0.5, abs=1e-13)
    with pytest.raises(ValueError, match="p must be in"):
        t_ppf(1.0, 3)


def test_t_agrees_with_scipy_where_it_is_installed() -> None:
    sst = pytest.importorskip("scipy.stats")
    for df in (1, 2.5, 4, 9, 29.3, 300):
        for t in (-12.0, -2.0, -0.1, 0.7, 3.3):
            assert t_cdf(t, df) == pytest.approx(sst.t.cdf(t, df), abs=1e-12)
        for p in (0.6, 0.9, 0.975, 0.999):
            assert t_ppf(p, df) == pytest.approx(sst.t.ppf(p, df), rel=1e-9)


def test_bootstrap_and_iqm_equal_scipys_where_it_is_installed() -> None:
    """Ours stays (docs/sweeps.md): scipy is no dependency, and its bootstrap refuses a
    single value; on the same generator its percentile interval is ours, draw for draw."""
    sst = pytest.importorskip("scipy.stats")
    x = np.array([3.1, 7.2, 5.5, 9.0, 1.2, 4.4, 6.6])
    for statistic, fn in (("mean", np.mean), ("iqm", lambda v, axis: sst.trim_mean(v, 0.25, axis))):
        ref = sst.bootstrap(
            (x,), fn, n_resamples=4000, method="percentile", rng=np.random.default_rng(7)
        ).confidence_interval
        ours = bootstrap_ci(x, resamples=4000, statistic=statistic, seed=7)
        assert ours == pytest.approx((ref.low, ref.high), rel=1e-12)
    for n in range(1, 12):
        v = np.random.default_rng(n).normal(size=n)
        assert iqm(v) == pytest.approx(sst.trim_mean(v, 0.25), rel=1e-12)


# ------------------------------------------------------------------------------- Welch
def test_welch_by_hand() -> None:
    a, b = [1.0, 2.0, 3.0, 4.0], [2.0, 4.0, 6.0, 8.0, 10.0]
    # s_a^2 = 5/3 over n 4 and s_b^2 = 10 over n 5: the standard error is sqrt(5/12 + 2);
    # Welch-Satterthwaite: (29/12)^2 / ((5/12)^2 / 3 + 2^2 / 4) = 2523/457.
    w = welch(a, b)
    assert w["diff"] == -3.5
    assert w["se"] == pytest.approx(math.sqrt(29 / 12))
    assert w["df"] == pytest.approx(2523 / 457)
    assert w["t"] == pytest.approx(-3.5 / math.sqrt(29 / 12))
    half = t_ppf(0.975, 2523 / 457) * math.sqrt(29 / 12)
    assert (w["ci_low"], w["ci_high"]) == pytest.approx((-3.5 - half, -3.5 + half))
    assert w["p"] == pytest.approx(2 * t_cdf(-abs(w["t"]), w["df"]))
    # Equal variances and sizes: df = 2 (n - 1), as Student's pooled test.
    assert welch([1, 2, 3], [4, 5, 6])["df"] == pytest.approx(4.0)
    with pytest.raises(ValueError, match="needs 2 values per arm"):
        welch([1.0], [2.0, 3.0])
    with pytest.raises(ValueError, match="non-finite"):
        welch([1.0, math.nan], [2.0, 3.0])


def test_welch_agrees_with_scipy_where_it_is_installed() -> None:
    sst = pytest.importorskip("scipy.stats")
    rng = np.random.default_rng(3)
    a, b = rng.normal(180, 2, 3), rng.normal(185, 14, 4)
    w, ref = welch(a, b), sst.ttest_ind(a, b, equal_var=False)
    assert w["t"] == pytest.approx(ref.statistic) and w["p"] == pytest.approx(ref.pvalue)
    ci = ref.confidence_interval(0.95)
    assert (w["ci_low"], w["ci_high"]) == pytest.approx((ci.low, ci.high), rel=1e-9)


# ------------------------------------------------------------------------- permutation
def test_an_exact_permutation_p_of_a_clear_separation() -> None:
    # 3 vs 3, every value of A above every value of B: of the C(6, 3) = 20 splits, the
    # observed one and its mirror are as extreme, so the two-sided p is 2/20.
    assert permutation_p([10, 11, 12], [1, 2, 3]) == {"p": 0.1, "exact": True, "count": 20}
    assert permutation_p([1, 2, 3, 4], [11, 12, 13, 14])["p"] == pytest.approx(2 / 70)
    assert permutation_p([5, 5, 5], [5, 5, 5])["p"] == 1.0  # every split reaches 0
    # 10 vs 10 (the protocol's seeds): all C(20, 10) = 184,756 splits, exactly.
    rng = np.random.default_rng(0)
    res = permutation_p(rng.normal(0, 1, 10), rng.normal(0, 1, 10))
    assert res["exact"] and res["count"] == 184_756


def test_the_exact_p_counts_every_split_as_defined() -> None:
    a, b = [3.1, 0.4, 2.2, 5.0], [1.0, -0.5, 0.3]
    pooled, observed = a + b, abs(np.mean(a) - np.mean(b))
    hits = sum(
        abs(np.mean([pooled[i] for i in idx]) - np.mean([pooled[i] for i in range(7) if i not in idx]))
        >= observed - 1e-12
        for idx in itertools.combinations(range(7), 4)
    )  # fmt: skip
    assert permutation_p(a, b)["p"] == pytest.approx(hits / 35)


def test_past_the_exact_limit_a_seeded_monte_carlo_states_its_count() -> None:
    a, b = [10.0, 11, 12, 13, 9], [1.0, 2, 3, 4, 8]
    exact = permutation_p(a, b)
    mc = permutation_p(a, b, max_exact=10, resamples=20_000, seed=4)
    assert mc["exact"] is False and mc["count"] == 20_000 and mc["seed"] == 4
    assert mc == permutation_p(a, b, max_exact=10, resamples=20_000, seed=4)  # seeded
    assert mc["p"] == pytest.approx(exact["p"], abs=4 * math.sqrt(exact["p"] / 20_000) + 1e-4)
    assert mc["p"] >= 1 / 20_001  # never 0


# --------------------------------------------------------------------------------- TOST
def test_tost_equivalence_at_a_margin() -> None:
    rng = np.random.default_rng(1)
    a, b = 180 + rng.normal(0, 2, 10), 181 + rng.normal(0, 2, 10)
    e = tost(a, b, margin=15)
    assert e["equivalent"] and e["p"] < 1e-6
    assert e["ci_low"] > -15 and e["ci_high"] < 15  # the 90% interval inside the margin
    far = tost(a, b + 30, margin=15)
    assert not far["equivalent"] and far["p"] > 0.5
    # The verdict is the 90% Welch interval inside the margin.
    w90 = welch(a, b + 10, confidence=0.90)
    near = tost(a, b + 10, margin=15)
    assert near["equivalent"] == (w90["ci_low"] > -15 and w90["ci_high"] < 15)
    assert (near["ci_low"], near["ci_high"]) == pytest.approx((w90["ci_low"], w90["ci_high"]))
    # Wide seeds at n = 3: nothing is shown equivalent within 15.
    assert not tost([180.2, 165.0, 195.0], [185.4, 170.0, 200.0], 15)["equivalent"]
    with pytest.raises(ValueError, match="margin must be > 0"):
        tost(a, b, margin=0)


def test_compare_arms_notes_small_samples() -> None:
    c = compare_arms([180.2, 178.0, 182.4], [185.4, 170.0, 199.0])
    assert c["n_a"] == c["n_b"] == 3 and c["perm_p"] == pytest.approx(0.7)
    assert c["note"].startswith("n < 5 in an arm: bootstrap CIs at n = 3 are the sample range")
    assert "cannot go below 0.1 here" in c["note"]
    # The note's claim: a percentile-bootstrap interval of 3 values stays in their range.
    lo, hi = bootstrap_ci([180.2, 178.0, 182.4], resamples=5000)
    assert 178.0 <= lo <= hi <= 182.4
    assert compare_arms(list(range(5)), list(range(5, 10)))["note"] == ""
    one = compare_arms([1.0], [2.0, 3.0])  # Welch needs 2 per arm; the permutation does not
    assert math.isnan(one["ci_low"]) and one["equivalent"] is None and one["perm_exact"]
    cells = comparison_cells(compare_arms([10, 11, 12], [1, 2, 3], margin=5))
    assert cells[0] == "3 vs 3" and cells[1] == "9.0 [6.7, 11.3]"  # t(0.975, 4) = 2.776
    assert cells[3] == "0.1 (exact, 20 splits)"
    assert cells[4].startswith("not shown equivalent within +-5 (p ")
    assert len(cells) == len(stats.COMPARISON_HEADER)


# ------------------------------------------------------------------ in the report/script
def test_mira_report_prints_the_pairwise_statistics(tmp_path) -> None:
    from mira_marl.cli import main
    from mira_marl.training.metrics import convergence_reward

    out = tmp_path / "sweep"
    fake_sweep(out, steady)
    main(["report", str(out), "--margin", "5", "--bootstrap", "200"])
    text = (out / "report" / "report.md").read_text()
    assert "### Pairwise comparisons of CR" in text and "TOST equivalence test at +-5 CR" in text
    crs = {lr: [convergence_reward(steady(lr, s)) for s in (0, 1, 2)] for lr in (0.001, 0.01)}
    want = compare_arms(crs[0.001], crs[0.01], margin=5)
    row = "| vdn vdn.lr=0.001 | vdn vdn.lr=0.01 | " + " | ".join(comparison_cells(want)) + " |"
    assert row in text
    assert "Note: n < 5 in an arm: bootstrap CIs at n = 3 are the sample range" in text
    (saved,) = _csv(out / "report" / "tables" / "comparisons.csv")
    assert float(saved["diff"]) == pytest.approx(want["diff"], rel=1e-5)
    assert float(saved["perm_p"]) == pytest.approx(0.1) and saved["perm_exact"] == "True"


def _csv(path):
    import csv

    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def _two_arms(tmp_path) -> list[str]:
    """Runs ``a0..a2`` (returns 100, 101, 102) and ``b0..b2`` (50, 51, 52), 200 episodes
    each, as ``LABEL=RUN_DIR`` arguments of compare_runs."""
    runs = []
    for label, base in (("a", 100.0), ("b", 50.0)):
        for s in range(3):
            run = tmp_path / f"{label}{s}"
            run.mkdir()
            rets = base + s + np.zeros(200)
            rows = "\n".join(f"{i + 1},{25 * (i + 1)},{r}" for i, r in enumerate(rets))
            (run / "episodes.csv").write_text("episode,env_steps,return\n" + rows + "\n")
            (run / "summary.json").write_text("{}")
            runs.append(f"{label}={run}")
    return runs


def test_compare_runs_prints_the_pairwise_statistics(tmp_path) -> None:
    runs = _two_arms(tmp_path)
    out = tmp_path / "cmp"
    args = ["--env", "predator_prey", "--out", str(out), "--margin", "20", *runs]
    load_script("compare_runs").main(args)
    text = (out / "compare.md").read_text()
    (c,) = json.loads((out / "comparisons.json").read_text())
    assert (c["a"], c["b"], c["diff"], c["perm_p"], c["perm_count"]) == ("a", "b", 50.0, 0.1, 20)
    assert c["equivalent"] is False and c["margin"] == 20
    assert "| a | b | 3 vs 3 | 50.0 [" in text and "0.1 (exact, 20 splits)" in text
    assert "not shown equivalent within +-20" in text
    with pytest.raises(SystemExit):
        load_script("compare_runs").main([*args[:4], "--margin", "-1", *runs])


def test_compare_runs_compares_the_curves_at_equal_episodes(tmp_path) -> None:
    runs = _two_arms(tmp_path)  # a: 100 + s, b: 50 + s over 200 episodes
    short = tmp_path / "b9"  # a third b run that stops at 120 episodes, at 80
    short.mkdir()
    rows = "\n".join(f"{i + 1},{25 * (i + 1)},80.0" for i in range(120))
    (short / "episodes.csv").write_text("episode,env_steps,return\n" + rows + "\n")
    out = tmp_path / "cmp"
    args = ["--env", "predator_prey", "--out", str(out), "--at", "100", "--at", "200"]
    load_script("compare_runs").main([*args, *runs, f"b={short}"])
    at100, at200 = json.loads((out / "comparisons_at.json").read_text())
    # At 100 the short run counts (b: 50, 51, 52, 80); at 200 it has not got there.
    assert (at100["episode"], at100["n_a"], at100["n_b"]) == (100, 3, 4)
    assert at100["diff"] == pytest.approx(101 - np.mean([50, 51, 52, 80]))
    assert (at200["n_b"], at200["diff"]) == (3, 50.0)
    assert "| 1-100 | a | b |" in (out / "compare.md").read_text()
    with pytest.raises(SystemExit):
        load_script("compare_runs").main([*args[:4], "--at", "99", *runs])


def test_compare_runs_measures_the_variants_against_a_reference_cr(tmp_path) -> None:
    runs = _two_arms(tmp_path)  # CR: a 101, b 51 (the last 100 episodes' means)
    out = tmp_path / "cmp"
    args = ["--env", "predator_prey", "--out", str(out)]
    load_script("compare_runs").main([*args, "--reference", "paper MASAC=202", *runs])
    text = (out / "compare.md").read_text()
    assert "| variant | runs | mean CR | of paper MASAC (202) |" in text
    assert "| a | 3 | 101.0 | 50% |" in text and "| b | 3 | 51.0 | 25% |" in text
    for bad in ("paper=abc", "=330", "paper=0", "paper=nan"):
        with pytest.raises(SystemExit):
            load_script("compare_runs").main([*args, "--reference", bad, *runs])


def test_decision_uses_the_pre_registered_words_in_order() -> None:
    """better / worse need the Welch CI off 0 and permutation p < 0.05 (3 vs 3 can never
    reach that: its smallest p is 0.1); equivalent needs TOST; otherwise not
    distinguishable; too few runs: not yet tested."""
    apart = [float(v) for v in range(10)]
    high = compare_arms([v + 100 for v in apart], apart)
    assert stats.decision(high) == "better"
    assert stats.decision(compare_arms(apart, [v + 100 for v in apart])) == "worse"
    assert stats.decision(high, min_runs=11) == "not yet tested"
    # Every value of one arm above the other's, yet 3 vs 3: not "better".
    assert stats.decision(compare_arms([110.0, 111, 112], [1.0, 2, 3])) == "not distinguishable"
    same = compare_arms([v + 0.5 for v in apart], apart, margin=15)
    assert stats.decision(same) == "equivalent within +-15"
    assert stats.decision(compare_arms([0.0, 40, 80], [10.0, 50, 90])) == "not distinguishable"


def test_compare_runs_decides_by_the_rule_when_asked(tmp_path) -> None:
    runs = _two_arms(tmp_path)
    out = tmp_path / "cmp"
    load_script("compare_runs").main(
        ["--env", "predator_prey", "--out", str(out), "--decide", "10", *runs]
    )
    text = (out / "compare.md").read_text()
    assert "| a | b | not yet tested |" in text
    (c,) = json.loads((out / "comparisons.json").read_text())
    assert c["verdict"] == "not yet tested"


def test_gap_closed_is_the_share_of_the_oracle_gain_and_refuses_a_gain_that_is_noise() -> None:
    base, oracle = [40.0, 44.0, 48.0], [100.0, 104.0, 108.0]
    assert gap_closed(base, base, oracle)["ratio"] == pytest.approx(0.0)
    assert gap_closed(oracle, base, oracle)["ratio"] == pytest.approx(1.0)
    g = gap_closed([61.0, 64.0, 77.0], base, oracle, resamples=2000)
    assert g["ratio"] == pytest.approx((np.mean([61, 64, 77]) - 44.0) / 60.0)
    assert g["ci_low"] < g["ratio"] < g["ci_high"] and g["oracle_clear"]
    # Beyond the oracle, or below the baseline, the share leaves [0, 1] as it should.
    assert gap_closed([130.0, 134.0, 138.0], base, oracle)["ratio"] == pytest.approx(1.5)
    assert gap_closed([10.0, 14.0, 18.0], base, oracle)["ratio"] == pytest.approx(-0.5)
    # An oracle no better than the baseline: the ratio is flagged, not trusted.
    noisy = gap_closed([70.0, 75.0, 80.0], base, [30.0, 50.0, 60.0])
    assert not noisy["oracle_clear"]
    with pytest.raises(ValueError, match="arm oracle holds a non-finite value"):
        gap_closed(base, base, [1.0, float("nan")])


def test_compare_runs_tests_the_secondary_endpoints(tmp_path) -> None:
    """``--secondary``: the mean return over all episodes, the episodes to a return (a run
    that never gets there counts as its length) and the final evaluation, each with the
    CR's tests; the episodes endpoint gets no TOST (its margin is in return units)."""
    runs = _two_arms(tmp_path)
    for i, item in enumerate(runs):
        run = Path(item.split("=", 1)[1])
        (run / "summary.json").write_text(json.dumps({"final_eval_return": 10.0 * i}))
    out = tmp_path / "cmp"
    base = ["--env", "predator_prey", "--out", str(out), "--margin", "20"]
    load_script("compare_runs").main([*base, "--reach", "75", "--secondary", *runs])
    got = {c["endpoint"]: c for c in json.loads((out / "secondary.json").read_text())}
    assert got["mean_return"]["diff"] == pytest.approx(50.0)
    # a (100-102) reaches 75 at once, b (50-52) never: 200 episodes each.
    assert got["reach_or_length"]["mean_b"] == 200.0 and got["reach_or_length"]["diff"] < -150
    assert got["final_eval"]["mean_a"] == pytest.approx(10.0)  # 0, 10, 20
    assert got["final_eval"]["diff"] == pytest.approx(-30.0)  # against 30, 40, 50
    text = (out / "compare.md").read_text()
    assert "- (not in return units)" in text and "final deterministic evaluation" in text
    with pytest.raises(SystemExit):
        load_script("compare_runs").main([*base, "--secondary", *runs])
