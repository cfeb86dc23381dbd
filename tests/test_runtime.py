"""Runtime helpers: the CPU-share measurement every timing carries, atomic writes, short hashes."""

import hashlib
import os
import stat
from pathlib import Path

import numpy as np
import pytest

from excavrl.runtime import provenance
from excavrl.runtime.files import atomic_open, short_hash, write_atomic
from excavrl.runtime.provenance import CPUShare


def test_cpu_share_reads_steal_from_proc_stat(monkeypatch):
    # user nice system idle iowait irq softirq steal, before and after
    ticks = iter([[100, 0, 10, 500, 0, 0, 0, 40], [160, 0, 20, 580, 0, 0, 0, 80]])
    monkeypatch.setattr(provenance, "_cpu_ticks", lambda: next(ticks))
    share = CPUShare().result()
    assert share["steal_fraction"] == pytest.approx(40 / 190)  # 60 + 10 + 80 idle + 40 steal
    assert share["busy_fraction"] == pytest.approx(70 / 190)  # our work, steal excluded


def test_cpu_share_is_none_without_proc_stat(monkeypatch):
    monkeypatch.setattr(provenance, "_cpu_ticks", lambda: None)
    assert CPUShare().result() == {"steal_fraction": None, "busy_fraction": None}


def test_cpu_share_on_this_machine_is_a_fraction():
    share = CPUShare()
    sum(i * i for i in range(200_000))
    f = share.result()["steal_fraction"]
    assert f is None or 0.0 <= f <= 1.0


def test_write_atomic_leaves_no_partial_file_on_error(tmp_path):
    target = tmp_path / "a.json"
    write_atomic(target, "old")
    with pytest.raises(TypeError):
        write_atomic(target, 12345)  # neither str nor bytes: fails before the rename
    assert target.read_text() == "old" and [p.name for p in tmp_path.iterdir()] == ["a.json"]


def test_atomic_writes_get_normal_permissions(tmp_path):
    old_umask = os.umask(0o022)
    try:
        write_atomic(tmp_path / "a.txt", "x")
        with atomic_open(tmp_path / "b.npz") as f:
            np.savez(f, a=np.arange(3))
    finally:
        os.umask(old_umask)
    for name in ("a.txt", "b.npz"):
        assert stat.S_IMODE((tmp_path / name).stat().st_mode) == 0o644, name  # not mkstemp's 0600
    with np.load(tmp_path / "b.npz") as z:
        assert list(z["a"]) == [0, 1, 2]


def test_atomic_open_keeps_the_old_file_when_the_writer_fails(tmp_path):
    target = tmp_path / "b.bin"
    write_atomic(target, b"old")
    with pytest.raises(RuntimeError), atomic_open(target) as f:
        f.write(b"half")
        raise RuntimeError("killed")
    assert target.read_bytes() == b"old" and [p.name for p in tmp_path.iterdir()] == ["b.bin"]


def test_short_hash_is_the_sha256_prefix_of_the_parts_joined():
    assert short_hash("ab", b"c") == hashlib.sha256(b"abc").hexdigest()[:16]
    assert short_hash() == hashlib.sha256(b"").hexdigest()[:16]
    assert short_hash("a") != short_hash("b")


def test_tree_memory_counts_a_grandchild_that_getrusage_would_miss():
    import subprocess
    import sys

    from excavrl.runtime.provenance import TreeMemory, _tree_memory_bytes

    grandchild = "import time; b = b'x' * (150 * 2**20); time.sleep(1.5)"  # 150 MB written, so resident
    child = f"import subprocess, sys; subprocess.run([sys.executable, '-c', {grandchild!r}], check=True)"
    before = _tree_memory_bytes() / 2**20
    memory = TreeMemory(interval_s=0.1, max_overhead=1.0)  # every 0.1 s, however much a sample costs
    subprocess.run([sys.executable, "-c", child], check=True)
    peak = memory.stop()
    assert peak - before > 120, (before, peak)
    assert memory.stop() == peak  # stopping twice keeps the peak


def test_tree_memory_waits_long_enough_that_sampling_stays_under_its_share_of_a_core():
    from excavrl.runtime.provenance import sampling_wait

    assert sampling_wait(0.001, 0.5, 0.01) == 0.5  # a cheap sample: the floor
    assert sampling_wait(0.085, 0.5, 0.01) == pytest.approx(8.5)  # 85 ms of CPU at most 1% of a core
    assert sampling_wait(0.085, 0.5, 0.05) == pytest.approx(1.7)


def test_versions_name_the_package_version_written_once():
    import tomllib

    import excavrl

    pyproject = tomllib.loads((Path(__file__).parents[1] / "pyproject.toml").read_text())
    assert "version" in pyproject["project"]["dynamic"] and "version" not in pyproject["project"]
    assert provenance.versions()["excavrl"] == excavrl.__version__


def test_provenance_names_torch_and_the_cpus_vector_extensions():
    """Trained weights depend on the torch build and the CPU's vector extensions (float sums in
    another order), so a run's record names both."""
    import torch

    assert provenance.versions()["torch"] == torch.__version__
    hw = provenance.hardware()
    assert hw["usable_cores"] >= 1
    cpuinfo = Path("/proc/cpuinfo")
    if cpuinfo.exists():
        flags = {f for line in cpuinfo.read_text().splitlines() if line.startswith("flags")
                 for f in line.split(":", 1)[1].split()}
        assert set(hw["simd"]) <= flags and ("avx2" in hw["simd"]) == ("avx2" in flags)


def test_named_fields_reads_name_equals_json_and_names_what_is_wrong():
    from excavrl.runtime.arguments import named_fields

    got = named_fields('stall={"stall_window_steps": 10}', "--variant", "e.g.")
    assert got == ("stall", {"stall_window_steps": 10})
    for text, says in (("stall", "NAME=JSON"), ("today={}", "not 'today'"), ("x={oops", "not JSON"),
                       ("x=[1]", "an object"), ("={}", "NAME=JSON")):
        with pytest.raises(ValueError, match=f"--variant '.*'.*{says}"):
            named_fields(text, "--variant", "'no_stall={}'", reserved=("today",))
