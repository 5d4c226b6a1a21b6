"""The ``mira`` command line."""

from __future__ import annotations

import ast
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Annotated, Any

import tyro


def parse_options(items: Sequence[str]) -> dict[str, Any]:
    """``["num_predators=4", "scripted={}"]`` -> ``{"num_predators": 4, "scripted": {}}``."""
    out: dict[str, Any] = {}
    for item in items:
        key, sep, raw = item.partition("=")
        if not sep or not key:
            raise ValueError(f"env option {item!r} must look like key=value")
        try:
            value = ast.literal_eval(raw)
        except (ValueError, SyntaxError):
            value = raw  # bare strings such as prey_policy=flee
        out[key.strip()] = value
    return out


def render(
    env: str = "predator_prey",
    out: Path = Path("episode.gif"),
    seed: int = 0,
    steps: int | None = None,
    discrete: bool = False,
    option: Annotated[list[str], tyro.conf.arg(help="scenario option key=value (repeatable)")] = [],  # noqa: B006
    fps: int = 10,
) -> None:
    """Write one episode of random actions as a GIF (or MP4 with the video extra).

    Args:
        env: scenario name (predator_prey, cooperative_navigation).
        out: output file, .gif or .mp4.
        seed: seeds the reset and the random actions.
        steps: steps to draw (default: the episode length).
        discrete: use Discrete(5) actions instead of continuous ones.
        option: scenario option as key=value, e.g. num_predators=4 (repeatable).
        fps: frames per second of the video.
    """
    from mira_marl.envs import make_vec_env
    from mira_marl.envs.render import rollout_frames, write_video

    if fps < 1:
        raise ValueError(f"fps must be >= 1, got {fps}")
    if out.suffix.lower() not in (".gif", ".mp4"):
        raise ValueError(f"out must end in .gif or .mp4, got {str(out)!r}")
    vec = make_vec_env(env, 1, seed=seed, continuous_actions=not discrete, **parse_options(option))
    frames = rollout_frames(vec, steps=steps, seed=seed)
    path = write_video(frames, out, fps=fps)
    print(f"wrote {len(frames)} frames to {path}")


def envs() -> None:
    """List the built-in scenarios with their options and defaults."""
    from mira_marl.envs import SCENARIOS, SCRIPTED_POLICIES, scenario_options

    for name in SCENARIOS:
        opts = ", ".join(f"{k}={v!r}" for k, v in scenario_options(name).items())
        print(f"{name}: {opts}")
    print(f"scripted policies: {', '.join(sorted(SCRIPTED_POLICIES))}")


COMMANDS = {"render": render, "envs": envs}


def main(argv: Sequence[str] | None = None) -> None:
    try:
        tyro.extras.subcommand_cli_from_dict(COMMANDS, args=argv, prog="mira")
    except (ValueError, TypeError, ImportError) as exc:
        print(f"mira: error: {exc}", file=sys.stderr)
        raise SystemExit(2) from None


if __name__ == "__main__":
    main()
