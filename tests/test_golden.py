"""Golden files: every algorithm, with each of its training loops, replays this machine's
recorded run bit for bit (``tests/golden/<fingerprint>.json``, scripts/make_golden.py).

A difference is a change of behaviour. A refactor must leave every record as it is; a
deliberate change regenerates the file (``python scripts/make_golden.py``) in the commit
that makes it, saying why. On a CPU model without a file, generate one first from the last
commit before the change (``--commit REV``), then test the change against it.
"""

from __future__ import annotations

from typing import Any

import pytest

from mira_marl.training.config import ALGORITHMS
from tests.script_loader import load_script

golden = load_script("make_golden")
FINGERPRINT = golden.fingerprint()
GOLDEN = golden.load()
MISSING = (
    f"no golden file for this machine ({FINGERPRINT}): generate one from the last commit "
    "before your change with `python scripts/make_golden.py --commit REV`"
)


def _cases() -> list[Any]:
    if GOLDEN is None:
        return [pytest.param(None, None, marks=pytest.mark.skip(reason=MISSING), id="no-file")]
    # Both flags, --seed 0 and --seeds 0, for every algorithm: an ordinary run is the
    # seed-batched loop's one-seed case, so where only the seed-batched record is kept
    # the ordinary run must replay it too.
    return [
        pytest.param(algo, loop, id=f"{algo}-{loop}")
        for algo, entry in GOLDEN["algorithms"].items()
        for loop in (golden.LOOPS if "seed_batched" in entry["loops"] else entry["loops"])
    ]


@pytest.mark.parametrize("algo, loop", _cases())
def test_run_replays_its_golden_record(algo: str, loop: str, tmp_path) -> None:
    """The recorded arguments, trained now: the same returns episode by episode, the same
    losses, the same final weights (name, shape, dtype and bytes of every tensor)."""
    assert GOLDEN is not None
    entry = GOLDEN["algorithms"][algo]
    recorded = loop if loop in entry["loops"] else "seed_batched"
    want = entry["loops"][recorded]
    got = golden.train_once(entry["args"], loop, tmp_path)
    lines = golden.first_differences(algo, loop, want, got)
    made = GOLDEN["commit"] + (" with uncommitted changes" if GOLDEN["dirty"] else "")
    assert not lines, (
        f"{algo} ({loop} loop) no longer replays the {recorded} record of "
        f"{GOLDEN['fingerprint']}.json (made from "
        f"{made}):\n  " + "\n  ".join(lines)
    )


def test_golden_file_covers_every_algorithm_and_loop() -> None:
    """Every name ``--algo`` accepts has a record: the seed-batched loop's wherever its
    recorded config can now be seed-batched (which the ordinary run replays too), else
    the ordinary loop's."""
    if GOLDEN is None:
        pytest.skip(MISSING)
    assert GOLDEN["format"] == golden.FORMAT
    assert sorted(GOLDEN["algorithms"]) == sorted(ALGORITHMS), (
        "the golden file's algorithms are not --algo's names: regenerate it "
        "(python scripts/make_golden.py --commit REV) in the commit that adds or removes one"
    )
    for algo, entry in GOLDEN["algorithms"].items():
        batched = golden.batch_refusal(entry["args"]) is None
        assert list(entry["loops"]) == (["seed_batched"] if batched else ["ordinary"]), (
            f"{algo}: recorded loops {list(entry['loops'])}, but seed-batching is now "
            f"{'allowed' if batched else 'refused'}"
        )
