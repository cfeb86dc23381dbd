"""The local executor: results in order, a killed worker named within seconds, resumes, usable CPUs, choices."""

import json
import os
import signal
import subprocess
import sys
import textwrap
import threading
import time

import pytest

from excavrl.runtime import executor as ex
from excavrl.runtime.episode_log import read_log, run_resumable
from excavrl.runtime.executor import (
    ExecutorError,
    LocalExecutor,
    WorkerDied,
    make_executor,
    record_tasks,
    usable_cpus,
    use_executor,
)
from excavrl.runtime.parallel import run_tasks


def _square(x):
    time.sleep(0.02 * (x % 3))  # finishing out of order
    return x * x


def _fails_on_two(x):
    if x == 2:
        raise ValueError(f"task {x} is bad")
    return x


def test_results_come_back_in_task_order_or_as_they_finish_with_each_tasks_timing():
    seen = []
    with use_executor(LocalExecutor()), record_tasks() as maps:
        assert run_tasks(_square, range(9), 2, "squares", on_result=seen.append) == [x * x for x in range(9)]
        unordered = run_tasks(_square, range(9), 2, "squares", unordered=True)
    assert seen == [x * x for x in range(9)]  # handed over in task order
    assert sorted(unordered) == [x * x for x in range(9)]
    first = maps[0].to_dict()
    assert first["description"] == "squares" and first["executor"] == "local" and first["workers"] == 2
    assert len(first["task_wall_s"]) == 9 and all(w >= 0.02 * (i % 3) * 0.9 for i, w in
                                                   enumerate(first["task_wall_s"]))
    assert all(c is not None and c >= 0 for c in first["task_cpu_s"]) and first["wall_s"] > 0


def test_no_tasks_start_no_executor(monkeypatch):
    monkeypatch.setattr("excavrl.runtime.parallel.current_executor", lambda: pytest.fail("an executor started"))
    with record_tasks() as maps:
        assert run_tasks(_square, [], 2, "nothing") == []
    assert maps == []


def test_a_failing_task_raises_its_own_exception_naming_the_task():
    with use_executor(LocalExecutor()), pytest.raises(ValueError, match="task 2 is bad") as info:
        run_tasks(_fails_on_two, range(6), 2, "fails")
    assert any("task 3 of 6" in note for note in info.value.__notes__)


def _sleeps_on_three(task):
    x, pid_file = task
    if x == 3:
        with open(pid_file, "w") as f:
            f.write(str(os.getpid()))
        time.sleep(120)  # until the test kills this worker
    time.sleep(0.05)
    return {"task_key": str(x), "x": x}


def test_a_worker_killed_mid_task_stops_the_run_within_seconds_naming_the_task_and_the_signal(tmp_path):
    pid_file, log = tmp_path / "pid", tmp_path / "log.jsonl"
    tasks = [(x, str(pid_file)) for x in range(8)]
    killed_at = []

    def kill_the_worker_of_task_three():
        while not pid_file.exists() or not pid_file.read_text():
            time.sleep(0.02)
        killed_at.append(time.monotonic())
        os.kill(int(pid_file.read_text()), signal.SIGKILL)

    killer = threading.Thread(target=kill_the_worker_of_task_three)
    killer.start()
    raised = []

    def run():
        try:
            with use_executor(LocalExecutor()):
                run_resumable(_sleeps_on_three, tasks, lambda t: str(t[0]), log, lambda row: True, 2, "kill test")
        except BaseException as exc:  # noqa: BLE001
            raised.append((exc, time.monotonic()))

    driver = threading.Thread(target=run, daemon=True)  # a hang fails the test instead of stalling the suite
    driver.start()
    driver.join(60)
    killer.join()
    assert raised, "the run hung after its worker was killed"
    assert isinstance(raised[0][0], WorkerDied), raised[0][0]
    assert raised[0][1] - killed_at[0] < 5  # seconds, not a hang
    message = str(raised[0][0])
    assert "task 4 of 8" in message and "(3, " in message and "SIGKILL" in message and "run the same command" in message
    kept = read_log(log)
    assert "3" not in kept and kept  # the tasks finished before it stay in the log
    pid_file.write_text("")  # the rerun: task 3 no longer sleeps

    def no_longer_sleeps(task):
        return {"task_key": str(task[0]), "x": task[0], "rerun": True}

    with use_executor(LocalExecutor()):
        rows = run_resumable(no_longer_sleeps, tasks, lambda t: str(t[0]), log, lambda row: True, 2, "rerun")
    assert [r["x"] for r in rows] == list(range(8))
    assert {r["task_key"] for r in rows if r.get("rerun")} == {str(x) for x in range(8)} - set(kept)


def test_each_task_can_run_in_a_fresh_process():
    with use_executor(LocalExecutor()):
        pids = run_tasks(_pid, range(3), 1, "fresh", fresh_process=True)
    assert len(set(pids)) == 3 and os.getpid() not in pids


def _pid(_):
    return os.getpid()


DRIVER = """
import json, os, sys, time
from pathlib import Path
from excavrl.runtime.episode_log import run_resumable
from excavrl.runtime.executor import make_executor, use_executor

RUNS = Path(sys.argv[1]) / "executions"

def task(x):
    time.sleep(0.3)
    with open(RUNS, "a") as f:
        f.write(f"{x}\\n")
    with open(RUNS.with_name("worker_pids"), "a") as f:
        f.write(f"{os.getpid()}\\n")
    return {"task_key": str(x), "x": x}

if __name__ == "__main__":
    with use_executor(make_executor(sys.argv[2]), close=True):
        rows = run_resumable(task, list(range(int(sys.argv[3]))), str, Path(sys.argv[1]) / "log.jsonl",
                             lambda row: True, 2, "driver")
    print(json.dumps([r["x"] for r in rows]))
"""


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    try:  # a zombie (exited, not yet reaped by its new parent) is gone too
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split()[2] != "Z"
    except OSError:
        return False


def kill_driver_then_rerun(tmp_path, kind: str, n: int, env=None, timeout=120) -> tuple[list[int], dict, dict]:
    """Start a driver over n tasks, SIGKILL it once 3 are logged, run it again: (its result, the rows
    logged before the kill, how often each task ran)."""
    script = tmp_path / "driver.py"
    script.write_text(textwrap.dedent(DRIVER))
    log = tmp_path / "log.jsonl"
    cmd = [sys.executable, str(script), str(tmp_path), kind, str(n)]
    first = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + timeout
    while len(read_log(log)) < 3:
        assert first.poll() is None and time.monotonic() < deadline, "the driver ended before it was killed"
        time.sleep(0.05)
    first.send_signal(signal.SIGKILL)
    first.wait()
    # The killed driver's local workers end on their own (Ray's workers belong to the cluster).
    pids = {int(p) for p in (tmp_path / "worker_pids").read_text().split()} - {first.pid}
    orphans = pids if kind == "local" else set()
    deadline = time.monotonic() + 10
    while orphans and time.monotonic() < deadline:
        orphans = {pid for pid in orphans if _alive(pid)}
        time.sleep(0.1)
    assert not orphans, f"workers {sorted(orphans)} outlived their killed driver"
    before = read_log(log)
    second = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=timeout)
    assert second.returncode == 0, second.stderr[-3000:]
    runs: dict = {}
    for line in (tmp_path / "executions").read_text().split():
        runs[int(line)] = runs.get(int(line), 0) + 1
    return json.loads(second.stdout.strip().splitlines()[-1]), before, runs


def test_a_killed_driver_restarted_resumes_without_redoing_finished_tasks(tmp_path):
    result, before, runs = kill_driver_then_rerun(tmp_path, "local", 10)
    assert result == list(range(10))
    assert len(before) < 10 and all(runs[int(k)] == 1 for k in before)  # logged before the kill: not run again
    assert set(runs) == set(range(10))


def test_usable_cpus_reads_the_affinity_and_the_cgroup_v2_quota(tmp_path, monkeypatch):
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: {0, 1, 2, 3, 4, 5})
    proc = tmp_path / "cgroup"
    proc.write_text("0::/slurm/job1/step0\n")
    root = tmp_path / "fs"
    (root / "slurm" / "job1" / "step0").mkdir(parents=True)
    assert usable_cpus(root, proc) == 6  # no quota files: the affinity mask
    (root / "slurm" / "job1" / "step0" / "cpu.max").write_text("max 100000\n")
    (root / "slurm" / "job1" / "cpu.max").write_text("250000 100000\n")  # 2.5 CPUs on a parent
    assert usable_cpus(root, proc) == 3
    (root / "slurm" / "cpu.max").write_text("100000 100000\n")
    assert usable_cpus(root, proc) == 1
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: {3})
    (root / "slurm" / "cpu.max").write_text("max 100000\n")
    assert usable_cpus(root, proc) == 1  # the mask is tighter than the quota


def test_usable_cpus_reads_a_cgroup_v1_quota(tmp_path, monkeypatch):
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: set(range(16)))
    proc = tmp_path / "cgroup"
    proc.write_text("12:memory:/docker/abc\n4:cpu,cpuacct:/docker/abc\n")
    d = tmp_path / "fs" / "cpu,cpuacct" / "docker" / "abc"
    d.mkdir(parents=True)
    (d / "cpu.cfs_quota_us").write_text("400000\n")
    (d / "cpu.cfs_period_us").write_text("100000\n")
    assert usable_cpus(tmp_path / "fs", proc) == 4
    (d / "cpu.cfs_quota_us").write_text("-1\n")  # unlimited
    assert usable_cpus(tmp_path / "fs", proc) == 16


def test_this_process_may_use_at_most_its_affinity_mask():
    assert 1 <= usable_cpus() <= len(os.sched_getaffinity(0))
    assert LocalExecutor().workers == usable_cpus() and LocalExecutor(3).workers == 3


def test_the_executor_choices_fail_clearly(monkeypatch):
    with pytest.raises(ExecutorError, match="Unknown executor 'dask'.*valid: local, ray"):
        make_executor("dask")
    with pytest.raises(ExecutorError, match="--address 10.0.0.1:6379 names a Ray cluster: add --executor ray"):
        make_executor("local", "10.0.0.1:6379")
    monkeypatch.setenv("EXCAVRL_EXECUTOR", "local")
    assert isinstance(make_executor(), LocalExecutor)
    monkeypatch.setitem(sys.modules, "ray", None)  # Ray not installed
    with pytest.raises(ExecutorError, match=r"not installed: pip install 'excavrl\[ray\]'"):
        make_executor("ray")
    with pytest.raises(ExecutorError, match="workers"):
        LocalExecutor(0)


def test_the_cli_says_how_to_install_ray_when_it_is_missing(monkeypatch):
    from typer.testing import CliRunner

    from excavrl.cli import app

    monkeypatch.setitem(sys.modules, "ray", None)
    result = CliRunner().invoke(app, ["evaluate", "--policy", "vertical_downward", "--terrain", "sand",
                                      "--episodes", "1", "--executor", "ray"])
    assert result.exit_code == 2 and "excavrl[ray]" in result.output


def test_the_environment_chooses_the_executor_when_no_block_does(monkeypatch):
    monkeypatch.setattr(ex, "_DEFAULT", {})
    monkeypatch.setenv("EXCAVRL_EXECUTOR", "local")
    assert ex.current_executor().name == "local"
    inner = LocalExecutor(1)
    with use_executor(inner):
        assert ex.current_executor() is inner
