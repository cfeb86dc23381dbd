"""`excavrl render`: a picture or video of one penetration (needs an OpenGL backend)."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def filmstrip(frames: list[np.ndarray], n: int = 6) -> np.ndarray:
    """n evenly spaced frames side by side in one image."""
    idx = np.linspace(0, len(frames) - 1, min(n, len(frames))).round().astype(int)
    return np.concatenate([frames[i] for i in idx], axis=1)


def render_episode(terrain: str, policy, out: str, seed: int = 0,
                   size: tuple[int, int] = (360, 480), max_steps: int | None = None,
                   n_strip: int = 6) -> dict:
    """Roll out a policy (a name or a policy object) with rendering; write .png (filmstrip), .mp4 or PNGs."""
    import gymnasium as gym
    import imageio.v3 as iio

    import excavrl  # noqa: F401

    from .baselines import make_policy
    from .rollout import run_episode

    out_path = Path(out)
    suffix = out_path.suffix.lower()
    if suffix not in (".png", ".mp4", ""):
        raise ValueError(f"--out {out!r}: use a .png file (filmstrip), an .mp4 file, or a folder.")
    if suffix == ".mp4":
        try:
            import imageio_ffmpeg  # noqa: F401
        except ImportError:
            raise RuntimeError(
                "Writing MP4 needs imageio-ffmpeg: pip install 'excavrl[video]', "
                "or give --out a .png file or a folder for PNG frames.") from None
    env = gym.make("excavrl/Penetration-v0", terrain=terrain, render_mode="rgb_array",
                   render_size=size)
    frames: list[np.ndarray] = []
    policy = make_policy(policy) if isinstance(policy, str) else policy
    result = run_episode(env, policy, seed, frames=frames, max_steps=max_steps)
    env.close()
    out_path.parent.mkdir(parents=True, exist_ok=True)
    if suffix == ".png":
        from ..runtime.files import write_atomic

        write_atomic(out_path, iio.imwrite("<bytes>", filmstrip(frames, n_strip), extension=".png"))
    elif suffix == ".mp4":
        iio.imwrite(out_path, np.stack(frames), fps=10)
    else:
        out_path.mkdir(parents=True, exist_ok=True)
        for i, f in enumerate(frames):
            iio.imwrite(out_path / f"frame_{i:04d}.png", f)
    return {"frames": len(frames), "out": str(out_path), **result.to_dict()}
