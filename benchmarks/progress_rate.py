"""The steady training rate of a run from its ``--logging.progress lines`` output, and the
time a budget would take at it: for runs stopped at a time cap (``gpu_check.sh``).

    python benchmarks/progress_rate.py LOG EPISODES [--label "5 seeds"]

The rate is taken from the progress line a third of the way through to the last one, so
the warm-up (random actions, no updates) and start-up do not flatter it.
"""

from __future__ import annotations

import argparse
import re
import sys
from pathlib import Path

_LINE = re.compile(r"episodes (\d+)/\d+ .*?elapsed ((?:\d+:)?\d+:\d+)")


def progress_points(text: str) -> list[tuple[int, int]]:
    """(seconds elapsed, episodes done) of every progress line in ``text``."""
    points = []
    for m in _LINE.finditer(text):
        parts = [int(x) for x in m.group(2).split(":")]
        points.append((sum(v * 60**i for i, v in enumerate(reversed(parts))), int(m.group(1))))
    return points


def steady_rate(points: list[tuple[int, int]]) -> tuple[float, int, int, int]:
    """Episodes per second from the point a third of the way in to the last one, with the
    episodes and seconds it spans; ValueError where that cannot be measured."""
    if len(points) < 3:
        raise ValueError(f"too few progress lines to measure a rate ({len(points)}; need 3)")
    (t0, e0), (t1, e1) = points[len(points) // 3], points[-1]
    if t1 <= t0 or e1 <= e0:
        raise ValueError(f"no progress between the measured lines (episodes {e0} -> {e1})")
    return (e1 - e0) / (t1 - t0), e0, e1, t1 - t0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("log", type=Path, help="a run's output with progress lines")
    p.add_argument("episodes", type=int, help="the budget to extrapolate to")
    p.add_argument("--label", default="", help="what an episode counts, e.g. 'per seed'")
    args = p.parse_args(argv)
    try:
        per_s, e0, e1, span = steady_rate(progress_points(args.log.read_text()))
    except ValueError as e:
        print(f"{args.log}: {e}", file=sys.stderr)
        return 1
    label = f" {args.label}" if args.label else ""
    print(
        f"rate: {per_s:.2f} episodes/s{label} over episodes {e0}-{e1} ({span} s); "
        f"{args.episodes:,} episodes{label} would take {args.episodes / per_s / 60:.1f} min at it"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
