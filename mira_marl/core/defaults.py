"""What a setting may be and what an unset one stands for, below every module that reads
settings (the config checks these bounds as it validates, the runner and the report read
the same numbers).

A setting typed with a few zeros too many should fail in one line that names it, before
anything is allocated; ``limits`` checks the sizes that only a built run knows.
"""

from __future__ import annotations

from typing import Any

from mira_marl.core.errors import UserError

#: ``schedule.episodes`` at most: 10^9 episodes are 2.5 x 10^10 env steps at the default
#: episode length, weeks even on a GPU at 10^4 steps/s; the paper trains 5 x 10^4.
MAX_EPISODES = 10**9
#: ``mira report --bootstrap`` at most: each interval draws resamples x seeds indices,
#: and past 10^6 resamples the percentiles no longer move.
MAX_BOOTSTRAP = 10**6
#: ``mira render --steps`` at most: every frame (700 x 700 RGB, 1.5 MB) is held until
#: the video is written, so 1,000 steps are 1.5 GB (40 episodes of predator-prey).
MAX_RENDER_STEPS = 1000


def check_int_range(name: str, value: Any, low: int, high: int) -> int:
    """``value`` if it is an integer in ``[low, high]``; else ``ValueError`` naming the
    field, the value and the allowed range, in one line."""
    if isinstance(value, bool) or not isinstance(value, int) or not low <= value <= high:
        raise UserError(f"{name} must be an integer in [{low}, {high}], got {value!r}")
    return value


def paper_sigma(env: str) -> float:
    """The smoothing the paper's figures use: sigma 35 on predator-prey, 15 otherwise
    (what ``logging.smoothing_sigma = 0`` stands for)."""
    return 35.0 if env in ("predator_prey", "simple_tag") else 15.0
