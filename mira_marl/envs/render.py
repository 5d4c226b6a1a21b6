"""Headless RGB frames drawn as mpe2 draws them, and episode videos (GIF, MP4).

The layout follows ``mpe2._mpe_utils.simple_env.SimpleEnv.draw``: a 700x700 white
canvas, the camera range is the largest absolute coordinate, y points up, radii are
``size * 350`` rescaled by the zoom since reset, fill colour ``color * 200`` with a
1-pixel black border, entities drawn in order (agents, then landmarks). Drawing is
plain NumPy, so no display or SDL is needed.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
import torch

WIDTH = HEIGHT = 700


def render_world(
    pos: np.ndarray,
    *,
    sizes: Sequence[float],
    colors: Sequence[Sequence[float]],
    original_cam_range: float,
    width: int = WIDTH,
    height: int = HEIGHT,
    dynamic_rescaling: bool = True,
) -> np.ndarray:
    """One frame ``[height, width, 3]`` uint8 of entities at ``pos [K, 2]``."""
    frame = np.full((height, width, 3), 255, dtype=np.uint8)
    cam_range = float(np.max(np.abs(pos)))
    if cam_range == 0.0:
        cam_range = 1.0
    scaling = 0.9 * original_cam_range / cam_range
    ys, xs = np.mgrid[0:height, 0:width]
    for (px, py), size, color in zip(pos, sizes, colors, strict=True):
        x = (px / cam_range) * width // 2 * 0.9 + width // 2
        y = (-py / cam_range) * height // 2 * 0.9 + height // 2
        radius = size * 350 * (scaling if dynamic_rescaling else 1.0)
        # Work on the bounding box only.
        x0, x1 = max(int(x - radius) - 1, 0), min(int(x + radius) + 2, width)
        y0, y1 = max(int(y - radius) - 1, 0), min(int(y + radius) + 2, height)
        if x0 >= x1 or y0 >= y1:
            continue
        # pygame truncates centre and radius to whole pixels.
        cx, cy, rr = int(x), int(y), int(radius)
        d2 = (xs[y0:y1, x0:x1] - cx) ** 2 + (ys[y0:y1, x0:x1] - cy) ** 2
        inside = d2 <= rr * rr
        border = inside & (d2 > (rr - 1) ** 2)
        box = frame[y0:y1, x0:x1]
        box[inside] = np.asarray(color, dtype=np.float64) * 200
        box[border] = 0
    return frame


def rollout_frames(
    env,
    policy: Callable[[torch.Tensor, torch.Tensor], torch.Tensor] | None = None,
    *,
    steps: int | None = None,
    index: int = 0,
    seed: int | None = None,
) -> list[np.ndarray]:
    """Frames of one episode of env ``index``: the reset frame, then one per step.

    ``policy(obs [E, N, D], state [E, S]) -> actions``; ``None`` acts uniformly at random.
    """
    obs, state = env.reset(seed=seed)
    steps = getattr(env, "max_cycles", 25) if steps is None else steps
    gen = torch.Generator(device=env.device)
    gen.manual_seed(0 if seed is None else seed)
    frames = [env.render(index)]
    shape: tuple[int, ...]
    for _ in range(steps):
        if policy is not None:
            actions = policy(obs, state)
        elif env.continuous_actions:
            shape = (env.num_envs, env.num_agents, env.action_dim)
            actions = torch.rand(shape, generator=gen, device=env.device, dtype=env.dtype)
        else:
            shape = (env.num_envs, env.num_agents)
            actions = torch.randint(0, env.action_dim, shape, generator=gen, device=env.device)
        out = env.step(actions)
        # Draw the state the step reached, even where the env has already auto-reset.
        frames.append(env.render(index, final=True))
        if bool(out.done[index]):
            break
        obs, state = out.obs, out.state
    return frames


def write_video(frames: Sequence[np.ndarray], path: str | Path, fps: int = 10) -> Path:
    """Write frames to ``path``: ``.gif`` with Pillow, ``.mp4`` with the ``video`` extra."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    suffix = path.suffix.lower()
    if suffix == ".gif":
        from PIL import Image

        images = [Image.fromarray(f) for f in frames]
        tmp = path.with_name(path.name + ".tmp")
        images[0].save(
            tmp,
            format="GIF",
            save_all=True,
            append_images=images[1:],
            duration=int(1000 / fps),
            loop=0,
        )
        tmp.replace(path)
        return path
    if suffix == ".mp4":
        try:
            import imageio.v2 as imageio
            import imageio_ffmpeg  # noqa: F401
        except ImportError as exc:
            raise ImportError(
                "writing MP4 needs the video extra: pip install 'mira-marl[video]'"
            ) from exc
        with imageio.get_writer(path, fps=fps, codec="libx264", macro_block_size=1) as writer:
            for f in frames:
                writer.append_data(f)
        return path
    raise ValueError(f"unsupported video format {suffix!r}; use .gif or .mp4")
