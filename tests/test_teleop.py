"""Teleoperation input mapping and recording path, without a display (injected key events)."""

import struct

import numpy as np

from excavrl.data import store
from excavrl.data.teleop import (
    KEY_DOWN,
    KEY_ENTER,
    KEY_HOME,
    KEY_PAGE_UP,
    KEY_RIGHT,
    KEY_UP,
    Gamepad,
    KeyboardMapping,
    run_teleop,
)


def test_keys_move_setpoints_by_notches_and_saturate_at_table1():
    k = KeyboardMapping()
    k.handle_key(KEY_DOWN)
    k.handle_key(KEY_DOWN)
    k.handle_key(KEY_RIGHT)
    k.handle_key(KEY_PAGE_UP)
    np.testing.assert_allclose(k.setpoint, [0.02, -0.01, 0.1])
    k.handle_key(KEY_UP)
    np.testing.assert_allclose(k.setpoint[1], -0.005)
    for _ in range(20):
        k.handle_key(KEY_DOWN)
    assert k.setpoint[1] == -0.03
    k.handle_key(KEY_HOME)
    assert not k.setpoint.any()
    k.handle_key(KEY_ENTER)
    assert k.end_requested


def test_gamepad_events_map_sticks_with_dead_zone():
    pad = Gamepad.__new__(Gamepad)
    pad.dead_zone, pad.axes = 0.15, np.zeros(3)
    assert pad.velocity() is None
    ev = struct.Struct("IhBB")
    pad.feed(ev.pack(0, 32767, 2, 1) + ev.pack(0, 1000, 2, 0))  # stick pulled down fully; x in dead zone
    v = pad.velocity()
    np.testing.assert_allclose(v, [0.0, -0.03, 0.0])


class FakeViewer:
    """Stands in for mujoco.viewer: replays key presses, one per sync."""

    def __init__(self, keys, callback):
        self.keys, self.callback, self.syncs = list(keys), callback, 0

    def sync(self):
        self.syncs += 1
        if self.keys:
            self.callback(self.keys.pop(0))

    def is_running(self):
        return True

    def close(self):
        pass


def test_a_driven_episode_is_saved_with_extracted_actions(tmp_path):
    keys = [KEY_DOWN, KEY_DOWN, KEY_DOWN, KEY_RIGHT, 0, 0, 0, 0, 0, 0, 0, 0, KEY_ENTER]
    viewers = []

    def factory(model, data, callback):
        viewers.append(FakeViewer(keys, callback))
        return viewers[-1]

    paths = run_teleop("sand", 1, tmp_path, viewer_factory=factory, realtime=False, printer=lambda *_: None)
    assert len(paths) == 1 and paths[0].exists()
    (ep,) = store.staged_episodes(tmp_path, "sand", "teleop")
    assert ep.meta["operator"] == "human" and ep.truncations[-1]
    assert ep.length == len(keys)
    assert ep.actions[5, 6] < 0 and ep.actions[5, 0] > 0  # descending, sweeping forward
    assert ep.observations[-1, 1] < -0.005  # the bucket went down by what the keys asked
