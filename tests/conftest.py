import atexit
import os
import shutil
import tempfile

import pytest

# Beds are cached per test session (a fresh folder, removed at exit, unless the caller
# provides one), so tests never read a user's cache and each particle terrain settles at
# most once.
if "EXCAVRL_CACHE_DIR" not in os.environ:
    _session_beds = tempfile.mkdtemp(prefix="excavrl-test-beds-")
    atexit.register(shutil.rmtree, _session_beds, ignore_errors=True)
    os.environ["EXCAVRL_CACHE_DIR"] = _session_beds
os.environ.setdefault("MUJOCO_GL", "egl")
# The tests' Ray clusters are of this machine alone: Ray's switch for a single-node cluster
# makes them listen on loopback (read when ray is first imported, so set here).
os.environ.setdefault("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "0")
# Under pytest-xdist one test process runs per core: each keeps torch to one thread so
# the processes do not oversubscribe the cores.
if "PYTEST_XDIST_WORKER" in os.environ:
    os.environ.setdefault("EXCAVRL_TORCH_THREADS", "1")
    import torch

    torch.set_num_threads(1)


@pytest.fixture
def tmp_cache(tmp_path, monkeypatch):
    monkeypatch.setenv("EXCAVRL_CACHE_DIR", str(tmp_path / "beds"))
    return tmp_path / "beds"
