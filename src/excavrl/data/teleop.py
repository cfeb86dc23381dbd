"""`excavrl teleop`: a person drives the bucket from the MuJoCo viewer; each episode is saved.

Keyboard (GLFW key codes, given to the viewer's key callback). Every press moves the
setpoint of one axis by one notch; the opposite key brings it back through zero:

    Up / Down          v_z  +/- 5 mm/s   (up to 30 mm/s, Table 1)
    Right / Left       v_x  +/- 20 mm/s  (up to 100 mm/s)
    Page Up / Down     w    +/- 0.1 rad/s (up to 0.5 rad/s)
    Home               all setpoints to zero
    Enter              end the episode now (it is saved as truncated)

A gamepad is read from the Linux joystick device (`/dev/input/js0`) when one is
present: left stick x -> v_x, left stick y -> v_z (up = up), right stick x -> w, each
proportional with a dead zone; it overrides the keyboard while a stick is deflected.
The viewer shows the contact force; the terminal prints depth and force every step.
The recorded motion is turned into primitive parameters exactly as for the simulated
operator (`excavrl.data.extraction`), and the episode is committed to staging.
"""

from __future__ import annotations

import os
import struct
import time
from dataclasses import dataclass, field

import numpy as np

from ..primitives import VELOCITY_LIMITS as LIMIT
from ..runtime.seeds import HUMAN_TELEOP_SEED_BASE

KEY_UP, KEY_DOWN, KEY_RIGHT, KEY_LEFT = 265, 264, 262, 263
KEY_PAGE_UP, KEY_PAGE_DOWN, KEY_HOME, KEY_ENTER = 266, 267, 268, 257
# axis index in (v_x, v_z, w), notch direction
KEY_BINDINGS = {KEY_RIGHT: (0, 1), KEY_LEFT: (0, -1), KEY_UP: (1, 1), KEY_DOWN: (1, -1),
                KEY_PAGE_UP: (2, 1), KEY_PAGE_DOWN: (2, -1)}
NOTCH = np.array([0.02, 0.005, 0.1])  # m/s, m/s, rad/s per key press


@dataclass
class KeyboardMapping:
    """Velocity setpoint driven by key presses (see the module docstring)."""

    setpoint: np.ndarray = field(default_factory=lambda: np.zeros(3))
    end_requested: bool = False

    def handle_key(self, keycode: int) -> None:
        if keycode in KEY_BINDINGS:
            axis, sign = KEY_BINDINGS[keycode]
            value = self.setpoint[axis] + sign * NOTCH[axis]
            self.setpoint[axis] = float(np.clip(np.round(value / NOTCH[axis]) * NOTCH[axis],
                                                -LIMIT[axis], LIMIT[axis]))
        elif keycode == KEY_HOME:
            self.setpoint[:] = 0.0
        elif keycode == KEY_ENTER:
            self.end_requested = True

    def reset(self) -> None:
        self.setpoint[:] = 0.0
        self.end_requested = False


JS_EVENT = struct.Struct("IhBB")  # time (ms), value, type, number: linux/joystick.h
JS_EVENT_AXIS = 0x02
JS_AXIS_MAX = 32767.0
STICK_AXES = {0: (0, 1.0), 1: (1, -1.0), 3: (2, 1.0)}  # js axis -> (our axis, sign); stick y is down-positive


class Gamepad:
    """Non-blocking reader of a Linux joystick device (no extra dependency)."""

    def __init__(self, device: str = "/dev/input/js0", dead_zone: float = 0.15):
        self.dead_zone = dead_zone
        self.axes = np.zeros(3)
        self.fd = os.open(device, os.O_RDONLY | os.O_NONBLOCK)

    @classmethod
    def open_if_present(cls, device: str = "/dev/input/js0") -> Gamepad | None:
        try:
            return cls(device)
        except OSError:
            return None

    def feed(self, raw: bytes) -> None:
        """Apply joystick events (whole 8-byte records) to the stick state."""
        for off in range(0, len(raw) - JS_EVENT.size + 1, JS_EVENT.size):
            _, value, kind, number = JS_EVENT.unpack_from(raw, off)
            if kind & JS_EVENT_AXIS and number in STICK_AXES:
                axis, sign = STICK_AXES[number]
                self.axes[axis] = sign * value / JS_AXIS_MAX

    def poll(self) -> None:
        try:
            while True:
                raw = os.read(self.fd, JS_EVENT.size * 64)
                if not raw:
                    break
                self.feed(raw)
        except BlockingIOError:
            pass

    def velocity(self) -> np.ndarray | None:
        """The stick velocity, or None while every stick rests in its dead zone."""
        a = np.where(np.abs(self.axes) > self.dead_zone, self.axes, 0.0)
        return None if not a.any() else a * LIMIT

    def close(self) -> None:
        os.close(self.fd)


class HumanTeleop:
    """A raw-velocity 'policy' whose actions come from a person at the viewer, paced to real time."""

    name = "teleop_human"
    raw_velocity = True

    def __init__(self, env, keyboard: KeyboardMapping, viewer_factory, gamepad: Gamepad | None = None,
                 realtime: bool = True, printer=print):
        self.env, self.keyboard, self.viewer_factory = env, keyboard, viewer_factory
        self.gamepad, self.realtime, self.printer = gamepad, realtime, printer
        self.viewer = None

    def reset(self, rng) -> None:
        # The scene is rebuilt at every reset, so every episode opens its own viewer.
        self.close()
        self.keyboard.reset()
        sc = self.env.unwrapped.scene
        self.viewer = self.viewer_factory(sc.model, sc.data, self.keyboard.handle_key)
        self._t_next = time.perf_counter()

    def act(self, obs: np.ndarray) -> np.ndarray:
        if self.viewer is not None:
            self.viewer.sync()
            if not self.viewer.is_running():
                self.keyboard.end_requested = True
        force = float(np.hypot(obs[6], obs[7]))
        depth = float(self.env.unwrapped.surface_z - self.env.unwrapped._teeth_z())
        self.printer(f"depth {1e3 * depth:5.1f} mm  |F| {force:5.1f} N  "
                     f"setpoint v_x {self.keyboard.setpoint[0]:+.3f} v_z {self.keyboard.setpoint[1]:+.3f} "
                     f"w {self.keyboard.setpoint[2]:+.2f}")
        if self.realtime:
            self._t_next += 0.1
            time.sleep(max(0.0, self._t_next - time.perf_counter()))
        v = None
        if self.gamepad is not None:
            self.gamepad.poll()
            v = self.gamepad.velocity()
        return self.keyboard.setpoint.copy() if v is None else v

    def stop_requested(self) -> bool:
        return self.keyboard.end_requested

    def close(self) -> None:
        if self.viewer is not None:
            self.viewer.close()
            self.viewer = None


def passive_viewer(model, data, key_callback):
    """The MuJoCo passive viewer (needs a display)."""
    import mujoco.viewer

    try:
        return mujoco.viewer.launch_passive(model, data, key_callback=key_callback)
    except Exception as exc:  # no display, no GLFW
        raise RuntimeError(f"Could not open the MuJoCo viewer ({exc}). `excavrl teleop` needs a display "
                           "(set DISPLAY, or run it on a desktop); use `excavrl collect --source teleop` "
                           "for the simulated operator on a headless machine.") from exc


def run_teleop(terrain: str, episodes: int, data_dir=None, base_seed: int = 0, viewer_factory=passive_viewer,
               realtime: bool = True, keyboard: KeyboardMapping | None = None, printer=print) -> list:
    """Drive `episodes` episodes by hand; each finished one is committed. Returns their staged paths."""
    import gymnasium as gym

    import excavrl  # noqa: F401  (registers the env)

    from .recording import record_episode
    from .store import as_data_dir, check_writable, commit_episode, staged_episodes

    dd = as_data_dir(data_dir)
    check_writable(dd.root)
    env = gym.make("excavrl/Penetration-v0", terrain=terrain)
    keyboard = keyboard or KeyboardMapping()
    pilot = HumanTeleop(env, keyboard, viewer_factory, Gamepad.open_if_present(), realtime, printer)
    used = {ep.seed for ep in staged_episodes(dd, terrain, "teleop")}
    seed = HUMAN_TELEOP_SEED_BASE + base_seed
    paths = []
    try:
        for _ in range(episodes):
            while seed in used:
                seed += 1
            ep = record_episode(env, pilot, seed=seed, source="teleop", stop_requested=pilot.stop_requested,
                                extra_meta={"operator": "human"})
            used.add(seed)
            paths.append(commit_episode(ep, dd))
            printer(f"saved episode seed {seed}: {ep.length} steps, return {ep.episode_return:.1f}, "
                    f"success {ep.success}, jammed {ep.jammed}")
    finally:
        pilot.close()
        if pilot.gamepad is not None:
            pilot.gamepad.close()
        env.close()
    return paths
