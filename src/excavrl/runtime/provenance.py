"""Versions, hardware and resource use recorded beside every result."""

from __future__ import annotations

import functools
import os
import platform
import subprocess
import threading
import time
from importlib import metadata
from pathlib import Path

# Re-exported for the modules that still import them from here (checks/check_sim.py, bench_*.py).
from .files import short_hash, write_atomic, write_json_atomic  # noqa: F401


def versions() -> dict:
    """The package versions a result was computed with (torch's too: on another build the float
    sums of a training come in another order), and the git commit."""
    from .. import __version__

    out = {"python": platform.python_version(), "platform": platform.platform(),
           "excavrl": __version__}  # the code that ran (an installed copy's metadata may be another)
    for pkg in ("mujoco", "gymnasium", "numpy", "torch", "safetensors"):
        try:
            out[pkg] = metadata.version(pkg)
        except metadata.PackageNotFoundError:
            out[pkg] = None
    try:
        out["git_commit"] = subprocess.run(
            ["git", "rev-parse", "HEAD"], capture_output=True, text=True, timeout=5,
            cwd=Path(__file__).resolve().parent).stdout.strip() or None
    except (OSError, subprocess.SubprocessError):
        out["git_commit"] = None
    return out


@functools.cache
def code_version() -> dict:
    """The code this process runs: `source_hash` of every .py file of the package (what decides
    whether a result is still this code's, with or without git), and, from git when the package
    lies in a work tree, the `commit` and whether the tree differs from it (`dirty`)."""
    root = Path(__file__).resolve().parent.parent  # the excavrl package
    files = sorted(root.rglob("*.py"))
    source = short_hash(*(part for f in files for part in (str(f.relative_to(root)), f.read_bytes())))
    out: dict = {"source_hash": source, "commit": None, "dirty": None}
    try:
        run = functools.partial(subprocess.run, capture_output=True, text=True, timeout=5, cwd=root)
        commit = run(["git", "rev-parse", "HEAD"]).stdout.strip()
        if commit:
            out["commit"] = commit
            out["dirty"] = bool(run(["git", "status", "--porcelain", "--", str(root)]).stdout.strip())
    except (OSError, subprocess.SubprocessError):
        pass
    return out


# The x86 vector extensions torch's CPU kernels choose their code paths by: two CPUs that
# differ in them may sum a training's floats in another order (docs/executors.md).
SIMD_FLAGS = ("avx", "avx2", "fma", "avx512f", "avx512_bf16", "amx_tile")


def hardware() -> dict:
    """The machine a timing or a result was taken on: CPU model, which of `SIMD_FLAGS` it has,
    cores this process may use, memory."""
    model, simd = None, None
    try:
        first_cpu = Path("/proc/cpuinfo").read_text().split("\n\n")[0]
        pairs = (line.split(":", 1) for line in first_cpu.splitlines() if ":" in line)
        fields = {k.strip(): v.strip() for k, v in pairs}
        model = fields.get("model name")
        if "flags" in fields:
            flags = set(fields["flags"].split())
            simd = [f for f in SIMD_FLAGS if f in flags]
    except OSError:
        pass
    model = model or platform.processor() or None
    try:
        cores = len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        cores = os.cpu_count()
    try:
        mem_gb = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 1e9
    except (ValueError, OSError, AttributeError):
        mem_gb = None
    return {"cpu_model": model, "simd": simd, "usable_cores": cores, "machine": platform.machine(),
            "memory_GB": None if mem_gb is None else round(mem_gb, 1)}


class CPUShare:
    """How much of the machine a timed section really had: CPU time stolen by the hypervisor.

    On a shared virtual machine the same code runs at very different speeds (measured
    here: matmul 43-148 GFLOP/s in consecutive runs, with up to ~40% of CPU time stolen).
    Every timing this package writes carries the steal fraction of its interval, so a
    slow number can be told apart from a slow host. Linux `/proc/stat`; None elsewhere.
    """

    def __init__(self):
        self.start = _cpu_ticks()

    def result(self) -> dict:
        end = _cpu_ticks()
        if self.start is None or end is None:
            return {"steal_fraction": None, "busy_fraction": None}
        d = [b - a for a, b in zip(self.start, end, strict=True)]
        total = sum(d[:8]) or 1  # user nice system idle iowait irq softirq steal
        return {"steal_fraction": d[7] / total, "busy_fraction": (total - d[3] - d[4] - d[7]) / total}


def _cpu_ticks() -> list[int] | None:
    try:
        with open("/proc/stat") as f:
            fields = f.readline().split()
    except OSError:
        return None
    if not fields or fields[0] != "cpu" or len(fields) < 9:
        return None
    return [int(x) for x in fields[1:9]]


class TreeMemory:
    """Peak memory of this process and all its descendants together (MB).

    The pipeline's workers are grandchildren (forkserver), which `getrusage` does not see,
    and several run at once. Each process counts its proportional set size (PSS: a page
    shared by n processes counts 1/n, so forked workers' shared pages are not counted
    twice; RSS where the kernel gives no PSS). A daemon thread samples `/proc`. The kernel
    walks a process's page tables for its PSS, so a sample's cost grows with the memory
    it counts: 85 ms of CPU for the paper preset's 2.1 GB tree (2 cores of an AMD EPYC),
    which at a fixed 0.5 s would take 17% of a core from the run it measures. So the thread
    waits `sampling_wait` between samples: at least `interval_s` (0.5 s), and long enough
    that sampling takes at most `max_overhead` of a core (a job holds its memory for
    seconds to minutes). `stop()` returns the peak, or None where `/proc` is not available.
    """

    def __init__(self, interval_s: float = 0.5, max_overhead: float = 0.01):
        self.peak_bytes = _tree_memory_bytes()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._sample, args=(interval_s, max_overhead), daemon=True)
        self._thread.start()

    def _sample(self, interval_s: float, max_overhead: float) -> None:
        wait = interval_s
        while not self._stop.wait(wait):
            t0 = time.thread_time()
            now = _tree_memory_bytes()
            wait = sampling_wait(time.thread_time() - t0, interval_s, max_overhead)
            if now is not None:
                self.peak_bytes = max(self.peak_bytes or 0, now)

    def stop(self) -> float | None:
        self._stop.set()
        self._thread.join()
        now = _tree_memory_bytes()
        if now is not None:
            self.peak_bytes = max(self.peak_bytes or 0, now)
        return None if self.peak_bytes is None else self.peak_bytes / 2**20


def sampling_wait(sample_cpu_s: float, interval_s: float, max_overhead: float) -> float:
    """Seconds to wait after a sample that cost `sample_cpu_s` of CPU, so that sampling takes
    at most `max_overhead` of a core, and never less than `interval_s`."""
    return max(interval_s, sample_cpu_s / max_overhead)


def _tree_memory_bytes(root: int | None = None) -> int | None:
    """Summed memory (PSS, else RSS) of `root` (default: this process) and its descendants, from /proc."""
    root = os.getpid() if root is None else root
    parents = {}
    try:
        pids = [int(d) for d in os.listdir("/proc") if d.isdigit()]
    except OSError:
        return None
    for pid in pids:
        try:
            with open(f"/proc/{pid}/stat") as f:
                stat = f.read()
        except OSError:
            continue  # it ended meanwhile
        parents[pid] = int(stat[stat.rindex(")") + 2:].split()[1])  # the name may hold spaces and ')'
    if root not in parents:
        return None
    tree, frontier = {root}, {root}
    while frontier:
        frontier = {pid for pid, ppid in parents.items() if ppid in frontier} - tree
        tree |= frontier
    return sum(_pss_bytes(pid) or _rss_bytes(pid) for pid in tree)


def _rss_bytes(pid: int) -> int:
    try:
        with open(f"/proc/{pid}/statm") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")
    except (OSError, ValueError, IndexError):
        return 0  # it ended meanwhile


def _pss_bytes(pid: int) -> int | None:
    try:
        with open(f"/proc/{pid}/smaps_rollup") as f:
            for line in f:
                if line.startswith("Pss:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        return None
    return None


def write_report_json(path: str | Path, report: dict) -> Path:
    """Write a command's JSON report with the versions that produced it."""
    return write_json_atomic(path, {**report, "versions": versions()})
