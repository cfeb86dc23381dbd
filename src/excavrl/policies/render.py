"""`excavrl render`: a picture or video of one penetration (needs an OpenGL backend)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

STRIP_FRAMES = 6  # frames a filmstrip shows: the first, the last and four evenly between


def filmstrip(frames: list[np.ndarray], n: int = STRIP_FRAMES) -> np.ndarray:
    """n evenly spaced frames side by side in one image."""
    return np.concatenate([frames[i] for i in strip_indices(len(frames), n)], axis=1)


def strip_indices(n_frames: int, n: int = STRIP_FRAMES) -> np.ndarray:
    """The frames a filmstrip of `n` shows out of `n_frames`: evenly spaced, first and last included."""
    return np.linspace(0, n_frames - 1, min(n, n_frames)).round().astype(int)


def filmstrip_from_states(env, states: list[np.ndarray], n: int = STRIP_FRAMES) -> np.ndarray:
    """The filmstrip of an episode from its recorded simulation states (`StateRecorder`):
    only the frames it shows are rendered (rendering, not simulating, is most of a
    filmstrip's cost on a software OpenGL). Each frame shows its state's own kinematics;
    a frame rendered live after a step shows the kinematics mj_step computed before it
    integrated, one 2 ms physics step earlier."""
    import mujoco

    scene = env.unwrapped.scene
    frames = []
    for i in strip_indices(len(states), n):
        mujoco.mj_setState(scene.model, scene.data, states[i], mujoco.mjtState.mjSTATE_FULLPHYSICS)
        mujoco.mj_kinematics(scene.model, scene.data)
        mujoco.mj_comPos(scene.model, scene.data)
        mujoco.mj_camlight(scene.model, scene.data)
        frames.append(env.unwrapped.render())
    return np.concatenate(frames, axis=1)


class StateRecorder:
    """Stands in for an env's render() during a rollout: records the simulation state instead of pixels."""

    def __init__(self, env):
        self.env = env

    def __getattr__(self, name):
        return getattr(self.env, name)

    def render(self) -> np.ndarray:
        import mujoco

        scene = self.env.unwrapped.scene
        spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
        state = np.empty(mujoco.mj_stateSize(scene.model, spec))
        mujoco.mj_getState(scene.model, scene.data, state, spec)
        return state


def render_states(terrain: str, states: np.ndarray, out: str, seed: int, size: tuple[int, int] = (360, 480),
                  bed_split: str = "training") -> Path:
    """Write the filmstrip of recorded states (`StateRecorder`; one frame each) of the episode
    `env.reset(seed=seed)` starts on `bed_split`: the reset builds that episode's model."""
    import gymnasium as gym
    import imageio.v3 as iio
    import mujoco

    import excavrl  # noqa: F401

    from ..runtime.files import write_atomic

    env = gym.make("excavrl/Penetration-v0", terrain=terrain, render_mode="rgb_array", render_size=size,
                   bed_split=bed_split)
    try:
        env.reset(seed=seed)
        scene = env.unwrapped.scene
        expected = mujoco.mj_stateSize(scene.model, mujoco.mjtState.mjSTATE_FULLPHYSICS)
        if states.ndim != 2 or states.shape[1] != expected:
            raise ValueError(f"render_states: states of shape {states.shape} do not fit this episode's model "
                             f"({expected} values per state): recorded with another terrain, seed or physics.")
        image = filmstrip_from_states(env, list(states), len(states))
    finally:
        env.close()
    return write_atomic(out, iio.imwrite("<bytes>", image, extension=".png"))


def render_episode(terrain: str, policy, out: str, seed: int = 0,
                   size: tuple[int, int] = (360, 480), max_steps: int | None = None,
                   n_strip: int = STRIP_FRAMES, bed_split: str = "training") -> dict:
    """Roll out a policy (a name or a policy object) with rendering on the beds of
    `bed_split`; write .png (filmstrip), .mp4 or PNGs."""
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
                   render_size=size, bed_split=bed_split)
    frames: list[np.ndarray] = []
    policy = make_policy(policy) if isinstance(policy, str) else policy
    strip = suffix == ".png"
    result = run_episode(StateRecorder(env) if strip else env, policy, seed, frames=frames, max_steps=max_steps)
    if strip:
        image = filmstrip_from_states(env, frames, n_strip)
    env.close()
    out_path.parent.mkdir(parents=True, exist_ok=True)
    if strip:
        from ..runtime.files import write_atomic

        write_atomic(out_path, iio.imwrite("<bytes>", image, extension=".png"))
    elif suffix == ".mp4":
        iio.imwrite(out_path, np.stack(frames), fps=10)
    else:
        out_path.mkdir(parents=True, exist_ok=True)
        for i, f in enumerate(frames):
            iio.imwrite(out_path / f"frame_{i:04d}.png", f)
    return {"frames": len(frames), "out": str(out_path), **result.to_dict()}
