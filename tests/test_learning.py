"""Learning checks at the documented budgets (slow: run with ``pytest -m slow``).

MASAC, 3 seeds, 5,000 episodes each. Random-policy references (measured with mpe2):
predator_prey predators' summed return about 14 +- 34; cooperative_navigation all-agent
sum about -79 +- 24.
"""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "scripts"))


@pytest.mark.slow
def test_masac_learns_both_scenarios(tmp_path) -> None:
    import learning_check

    table = learning_check.main(
        ["--algo", "masac", "--seeds", "0", "1", "2", "--jobs", "2", "--out", str(tmp_path)]
    )
    assert table["predator_prey"]["cr_mean"] >= 150
    assert table["cooperative_navigation"]["cr_mean"] >= -50


#: "Clearly above" the random references: about 8 standard errors of a 100-episode mean.
ABOVE_RANDOM = {"predator_prey": 40.0, "cooperative_navigation": -65.0}


@pytest.mark.slow
@pytest.mark.parametrize("algo", ["maddpg", "coma", "maac", "vdn"])
def test_baselines_learn_both_scenarios(tmp_path, algo) -> None:
    import learning_check

    table = learning_check.main(
        ["--algo", algo, "--seeds", "0", "1", "2", "--jobs", "2", "--out", str(tmp_path)]
    )
    for env, threshold in ABOVE_RANDOM.items():
        assert table[env]["cr_mean"] >= threshold, (env, table[env]["cr_mean"])


@pytest.mark.slow
def test_mira_learns_both_scenarios(tmp_path) -> None:
    """MIRA's default reading (z from the real past window, for the actors only, shaped by
    a decoder of the others' actions) on the MASAC check's budget and schedule. Measured
    over seeds 0-2 (results/mira/, docs/mira.md "Learning check"): CR 165.4 on
    predator_prey (157.8-178.5) and about -37 on navigation. The predator_prey bar sits
    above every earlier reading (z in the critic: 128 at best), so it catches a
    regression to one; it does not ask for MASAC's 184, which no reading reaches here."""
    import learning_check

    table = learning_check.main(
        ["--algo", "mira", "--seeds", "0", "1", "2", "--jobs", "2", "--out", str(tmp_path)]
    )
    assert table["predator_prey"]["cr_mean"] >= 140
    assert table["cooperative_navigation"]["cr_mean"] >= -45


@pytest.mark.slow
def test_mira_literal_learns_both_scenarios(tmp_path) -> None:
    """Algorithms 1-2 read literally, the earlier default: CR 98 +- 6 on predator_prey and
    about -37 on navigation (results/mira-literal/). The bar sits between that and the
    real-window variant's 61 +- 14 (results/mira-real-window/), so it also catches a
    regression to reading z from real future windows."""
    import learning_check

    table = learning_check.main(
        ["--algo", "mira-literal", "--seeds", "0", "1", "2", "--jobs", "2", "--out", str(tmp_path)]
    )
    assert table["predator_prey"]["cr_mean"] >= 75
    assert table["cooperative_navigation"]["cr_mean"] >= -45
