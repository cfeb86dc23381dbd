import os
import tempfile

import pytest

# Beds are cached per test session (a fresh folder unless the caller provides one), so
# tests never read a user's cache and each particle terrain settles at most once.
os.environ.setdefault("EXCAVRL_CACHE_DIR", tempfile.mkdtemp(prefix="excavrl-test-beds-"))
os.environ.setdefault("MUJOCO_GL", "egl")


@pytest.fixture
def tmp_cache(tmp_path, monkeypatch):
    monkeypatch.setenv("EXCAVRL_CACHE_DIR", str(tmp_path / "beds"))
    return tmp_path / "beds"
