"""Rendering matches mpe2's frames; episodes are written to GIF; the CLI works."""

from __future__ import annotations

import os

import numpy as np
import pytest
import torch
from PIL import Image

from mira_marl.cli import main
from mira_marl.envs import make_vec_env
from mira_marl.envs.render import rollout_frames, write_video

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")


@pytest.mark.parametrize(
    ("scenario", "module"),
    [("predator_prey", "simple_tag_v3"), ("cooperative_navigation", "simple_spread_v3")],
)
def test_frames_match_mpe2(scenario: str, module: str) -> None:
    import importlib

    mod = importlib.import_module(f"mpe2.{module}")
    ref = mod.parallel_env(render_mode="rgb_array", continuous_actions=True)
    agreement = []
    for seed in range(4):
        ref.reset(seed=seed)
        world = ref.unwrapped.world
        ours = make_vec_env(scenario, 1, dtype="float64", scripted={})
        ours.set_world(
            torch.tensor(np.array([[e.state.p_pos for e in world.entities]])),
            torch.tensor(np.array([[e.state.p_vel for e in world.entities]])),
        )
        rng = np.random.default_rng(seed)
        for _ in range(6):
            a = rng.random((len(ref.agents), 5), dtype=np.float32)
            ref.step({ag: a[i] for i, ag in enumerate(ref.agents)})
            ours.step(torch.from_numpy(a[None]))
        want, got = ref.render(), ours.render(0)
        assert got.shape == want.shape == (700, 700, 3) and got.dtype == np.uint8
        agreement.append((want == got).all(-1).mean())
    ref.close()
    # Circles are rasterised slightly differently at their rims; everything else matches.
    assert min(agreement) > 0.995


def test_rollout_gif(tmp_path) -> None:
    env = make_vec_env("predator_prey", 2, seed=0, max_cycles=6)
    frames = rollout_frames(env, seed=0)
    assert len(frames) == 7  # reset frame + one per step
    assert not np.array_equal(frames[0], frames[-1])
    path = write_video(frames, tmp_path / "ep.gif")
    with Image.open(path) as im:
        # Pillow merges consecutive identical frames (their durations add up).
        assert 1 < im.n_frames <= 7 and im.size == (700, 700)
    with pytest.raises(ValueError, match=r"unsupported video format '\.avi'"):
        write_video(frames, tmp_path / "ep.avi")


def test_cli_render_and_errors(tmp_path, capsys) -> None:
    out = tmp_path / "nav.gif"
    main(
        [
            "render",
            "--env",
            "cooperative_navigation",
            "--out",
            str(out),
            "--steps",
            "3",
            "--env_option",
            "num_agents=4",
        ]
    )
    assert out.exists() and "wrote 4 frames" in capsys.readouterr().out
    with pytest.raises(SystemExit) as exc:
        main(
            ["render", "--env", "predator_prey", "--out", str(out), "--env_option", "num_wolves=2"]
        )
    assert exc.value.code == 2
    assert "unknown option(s) ['num_wolves']" in capsys.readouterr().err
    # --option was env_option's name once; it is an unknown flag now.
    with pytest.raises(SystemExit) as exc:
        main(["render", "--env", "predator_prey", "--out", str(out), "--option", "num_agents=4"])
    assert exc.value.code == 2 and "--option" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["render", "--env", "nowhere", "--out", str(out)])
    assert "unknown scenario 'nowhere'" in capsys.readouterr().err


def test_rollout_mp4(tmp_path) -> None:
    iio = pytest.importorskip("imageio.v2")
    pytest.importorskip("imageio_ffmpeg")
    env = make_vec_env("cooperative_navigation", 1, seed=0, max_cycles=5)
    path = write_video(rollout_frames(env, seed=0), tmp_path / "ep.mp4")
    with iio.get_reader(path) as reader:
        assert reader.count_frames() == 6
