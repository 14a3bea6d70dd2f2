"""Pictures of a policy at work: one episode, without exploration noise, as an animated GIF.

The env is built with `render_mode="rgb_array"` (mpe2 draws off-screen that way, so it works
headless) and asked for a frame after the reset and after every step: a 25-step episode gives
26 frames. Each frame carries the step number in its top-left corner (which also keeps two
frames of a still scene apart: a GIF writer merges identical frames). Pillow writes the file.
"""

from __future__ import annotations

import dataclasses
import functools
from pathlib import Path
from typing import Any

import numpy as np
from PIL import Image, ImageDraw, ImageFont

from marl_zenoh.config import ConfigError, EnvConfig, RunConfig
from marl_zenoh.rollout import JointPolicy
from marl_zenoh.specs import EnvSpec, flatten_obs, make_env

DEFAULT_FPS = 10.0
"""Frames per second where the env does not say (mpe2's metadata says 10)."""


def check_gif_path(path: str | Path) -> Path:
    """`path` as a Path if a GIF can be written there: a ConfigError naming the problem if not
    (another suffix than .gif, a folder that does not exist, a folder in the way)."""
    path = Path(path)
    if path.suffix.lower() != ".gif":
        raise ConfigError(f"{path}: a rendering is written as a GIF, name the file *.gif")
    if path.is_dir():
        raise ConfigError(f"cannot write {path}: it is a folder")
    parent = path.parent
    if not parent.is_dir():
        raise ConfigError(f"cannot write {path}: folder {parent} does not exist")
    return path


def render_env(cfg: EnvConfig) -> Any:
    """The run's env built to draw rgb_array frames; a ConfigError if it cannot."""
    options = {**cfg.options, "render_mode": "rgb_array"}
    try:
        env = make_env(dataclasses.replace(cfg, options=options))
    except ConfigError as e:
        raise ConfigError(f"env {cfg.name!r} cannot render rgb_array frames ({e})") from None
    modes = getattr(env, "metadata", {}).get("render_modes", [])
    if "rgb_array" not in modes or getattr(env, "render_mode", None) != "rgb_array":
        env.close()
        raise ConfigError(
            f"env {cfg.name!r} cannot render rgb_array frames (its render modes: {list(modes)})"
        )
    return env


@functools.lru_cache(maxsize=4)
def _font(size: int) -> Any:
    return ImageFont.load_default(size=size)  # a bitmap font where Pillow lacks FreeType


def _frame(env: Any, name: str, step: int, steps: int) -> Image.Image:
    raw = env.render()
    if not (
        isinstance(raw, np.ndarray)
        and raw.ndim == 3
        and raw.shape[2] in (3, 4)
        and raw.dtype == np.uint8
    ):
        what = raw.shape if isinstance(raw, np.ndarray) else type(raw).__name__
        raise ConfigError(f"env {name!r}: render() gave {what}, not an RGB frame (H, W, 3) uint8")
    image = Image.fromarray(np.ascontiguousarray(raw[..., :3]), "RGB")
    font = _font(max(12, image.height // 40))
    ImageDraw.Draw(image).text((8, 6), f"step {step}/{steps}", fill=(60, 60, 60), font=font)
    return image


def render_episode(
    cfg: RunConfig,
    spec: EnvSpec,
    policy: JointPolicy,
    path: str | Path,
    seed: int | None = None,
    fps: float | None = None,
) -> int:
    """Play one episode of `cfg.env` with `policy` acting without exploration noise and write
    it to `path` as an animated GIF that loops; returns the number of frames written.

    `seed`: the episode's env seed (default `cfg.eval.seed`, so it is the first episode of an
    evaluation on the default seeds); `fps`: frames per second (default the env's
    `render_fps`, else 10). The frames are the env's own, at its size (mpe2: 700 x 700): the
    reset and one after each step, at most `spec.max_cycles` + 1. A path that cannot take a
    GIF, or an env that cannot render rgb_array frames, is a ConfigError, raised before the
    episode starts.
    """
    path = check_gif_path(path)
    env = render_env(cfg.env)
    seed = cfg.eval.seed if seed is None else seed
    steps = spec.max_cycles
    try:
        if fps is None:
            fps = float(getattr(env, "metadata", {}).get("render_fps") or DEFAULT_FPS)
        if fps <= 0:
            raise ConfigError(f"fps must be > 0, got {fps}")
        obs, _ = env.reset(seed=seed)
        frames = [_frame(env, spec.env, 0, steps)]
        for t in range(1, steps + 1):
            stacked = [flatten_obs(a, obs[a.name])[None].astype(np.float32) for a in spec.agents]
            actions = policy.act(stacked, explore=False)
            step = {a.name: a.to_env(actions[i][0]) for i, a in enumerate(spec.agents)}
            obs, _, term, trunc, _ = env.step(step)
            frames.append(_frame(env, spec.env, t, steps))
            names = [a.name for a in spec.agents]
            if all(term.get(n, True) for n in names) or all(trunc.get(n, True) for n in names):
                break
            missing = [n for n in names if n not in obs]
            if missing:
                raise ConfigError(
                    f"env {spec.env}: agents {missing} left mid-episode; only envs whose "
                    "agents all stay until the episode ends can be rendered"
                )
    finally:
        env.close()
    try:
        frames[0].save(
            path,
            format="GIF",
            save_all=True,
            append_images=frames[1:],
            duration=round(1000 / fps),
            loop=0,
        )
    except OSError as e:
        raise ConfigError(f"cannot write {path}: {e.strerror or e}") from None
    return len(frames)
