"""Learning checks on the issue's budget (slow: run with ``pytest -m slow``).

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
