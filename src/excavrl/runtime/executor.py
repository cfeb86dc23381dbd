"""Where independent tasks run: worker processes on this machine, or a Ray cluster.

Every parallel stage of excavrl (collection, check-sim, the demonstrator comparison,
trainings, fine-tunings, evaluation trials, filmstrips, bench sim) maps a pure function
over tasks, each fully determined by its (config, seed), through one `Executor`:

    LocalExecutor   worker processes of this process (the default). A worker that dies
                    (the out-of-memory killer, a crash in native code, a kill) is seen
                    the moment it exits, through its process sentinel: the map stops with
                    `WorkerDied`, naming the task and the signal; the results handed over
                    before are kept, and running the same command again runs the rest.
    RayExecutor     a Ray cluster (`ray.init`: a local one, or the cluster at `address` /
                    `$RAY_ADDRESS`). A task whose worker dies is retried by Ray
                    (`max_retries`), so a lost node or a killed worker costs only that
                    task's time. A task asks Ray for the CPUs it uses (`cpus`), so
                    trainings and simulations share a node without oversubscribing it.

Results go back to the driver, which alone writes the resumable logs: they stay the one
record of what is done, whatever ran the tasks. Results do not depend on the executor or
the worker count. Each finished task also reports its wall and CPU seconds, which the
pipeline keeps in its stage records (`record_tasks`) for the cost model.

The executor in use is chosen with `use_executor` (the CLI's `--executor`/`--address`),
else by `$EXCAVRL_EXECUTOR` (`local` | `ray`; Ray reads `$RAY_ADDRESS` itself).
"""

from __future__ import annotations

import contextlib
import math
import multiprocessing as mp
import os
import signal
import sys
import threading
import time
import traceback
from collections import deque
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from multiprocessing.connection import wait
from pathlib import Path

EXECUTORS = ("local", "ray")
RAY_INSTALL_HINT = "pip install 'excavrl[ray]'"
# Environment variables a Ray worker needs to behave as the driver's processes would
# (the cache of settled beds, the data folder, rendering, torch threads).
FORWARDED_ENV_PREFIXES = ("EXCAVRL_", "MUJOCO_GL", "PYOPENGL_PLATFORM")


# ----------------------------------------------------------------------------- resources

def usable_cpus(cgroup_root: str | Path = "/sys/fs/cgroup", proc_cgroup: str | Path = "/proc/self/cgroup") -> int:
    """The CPUs this process may use: its affinity mask, capped by any cgroup CPU quota.

    `os.cpu_count()` counts the machine's cores; under Slurm (`--cpus-per-task`),
    `taskset`, Docker `--cpus` or a Kubernetes CPU limit the process may use fewer, and
    a pool of cpu_count workers then oversubscribes them. The quota is read for cgroup v2
    (`cpu.max` of this process's cgroup and every parent) and v1 (`cpu.cfs_quota_us` /
    `cpu.cfs_period_us`); a fractional quota rounds up (1.5 CPUs: 2 workers).
    """
    try:
        cpus = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        cpus = os.cpu_count() or 1
    quota = _cgroup_cpu_quota(Path(cgroup_root), Path(proc_cgroup))
    if quota is not None:
        cpus = min(cpus, max(1, math.ceil(quota - 1e-9)))
    return max(1, cpus)


def _cgroup_cpu_quota(root: Path, proc_cgroup: Path) -> float | None:
    """The tightest CPU quota (in CPUs) over this process's cgroup and its parents; None if unlimited."""
    try:
        lines = proc_cgroup.read_text().splitlines()
    except OSError:
        return None
    quotas = []
    for line in lines:
        parts = line.split(":", 2)
        if len(parts) != 3:
            continue
        _, controllers, path = parts
        rel = Path(path.lstrip("/"))
        chain = [rel, *rel.parents]  # the process's cgroup, then each parent up to the root
        if controllers == "":  # cgroup v2: one unified hierarchy
            for d in chain:
                try:
                    quota, period = (root / d / "cpu.max").read_text().split()[:2]
                except (OSError, ValueError):
                    continue
                if quota != "max":
                    quotas.append(int(quota) / int(period))
        elif "cpu" in controllers.split(","):  # cgroup v1: the cpu controller's own hierarchy
            for base in (root / controllers, root / "cpu", root / "cpu,cpuacct"):
                for d in chain:
                    try:
                        quota = int((base / d / "cpu.cfs_quota_us").read_text())
                        period = int((base / d / "cpu.cfs_period_us").read_text())
                    except (OSError, ValueError):
                        continue
                    if quota > 0 and period > 0:
                        quotas.append(quota / period)
                if quotas:
                    break
    return min(quotas) if quotas else None


# ----------------------------------------------------------------------------- errors

class WorkerDied(RuntimeError):
    """A worker process ended while it ran a task (killed, out of memory, crashed)."""


class ExecutorError(ValueError):
    """An executor that cannot be made as asked (an unknown name, Ray missing, a bad address)."""


def describe_task(task, limit: int = 160) -> str:
    """A task as an error message shows it (its `str`, shortened)."""
    text = str(task)
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _signal_text(exitcode: int | None) -> str:
    if exitcode is None:
        return "exit status unknown"
    if exitcode < 0:
        try:
            name = signal.Signals(-exitcode).name
        except ValueError:
            name = f"signal {-exitcode}"
        return f"killed by {name} (exit code {exitcode})"
    return f"exit code {exitcode}"


# ----------------------------------------------------------------------------- timings

@dataclass
class MapRecord:
    """One map over tasks: what it was, how it ran, and each task's wall and CPU seconds (submission order)."""

    description: str
    executor: str
    workers: int  # tasks at once, at most
    cpus_per_task: float  # CPUs each task asked for
    wall_s: float = 0.0
    task_wall_s: list = field(default_factory=list)
    task_cpu_s: list = field(default_factory=list)

    def to_dict(self) -> dict:
        return {"description": self.description, "executor": self.executor, "workers": self.workers,
                "cpus_per_task": self.cpus_per_task, "wall_s": self.wall_s, "task_wall_s": self.task_wall_s,
                "task_cpu_s": self.task_cpu_s}


# Per thread: two stages that run side by side in two threads (the pipeline's encoders
# beside its fixed-action search) each record only their own maps.
_RECORDING = threading.local()


def _recorders() -> list[list[MapRecord]]:
    if not hasattr(_RECORDING, "open"):
        _RECORDING.open = []
    return _RECORDING.open


@contextlib.contextmanager
def record_tasks() -> Iterator[list[MapRecord]]:
    """Collect a `MapRecord` of every map this thread runs inside the block (the pipeline keeps them per stage)."""
    records: list[MapRecord] = []
    _recorders().append(records)
    try:
        yield records
    finally:
        _recorders().remove(records)


def _publish(record: MapRecord) -> None:
    for rec in _recorders():
        rec.append(record)


def _timed_call(fn: Callable, task) -> tuple:
    """Run one task; (value, wall seconds, CPU seconds of this process over the task)."""
    t0, c0 = time.perf_counter(), time.process_time()
    value = fn(task)
    return value, time.perf_counter() - t0, time.process_time() - c0


# ----------------------------------------------------------------------------- executors

OnDone = Callable[[int, object], None]


class Executor:
    """Runs `fn` over tasks; `on_done(index, value)` sees each result in the driver as it finishes."""

    name = "executor"

    @property
    def workers(self) -> int:
        """How many one-CPU tasks can run at once."""
        raise NotImplementedError

    def map(self, fn: Callable, tasks: Sequence, on_done: OnDone, *, workers: int, cpus: float = 1,
            start_method: str = "fork", fresh_process: bool = False, description: str = "") -> None:
        """Run every task, at most `workers` at a time, each given `cpus` CPUs.

        `start_method` ("fork" | "forkserver" | "spawn") is how a local worker starts
        ("forkserver" once this process has run torch: its OpenMP threads do not survive a
        fork). `fresh_process=True` runs each task in a process of its own (a benchmark's
        peak memory is then its own).
        """
        record = MapRecord(description, self.name, workers, cpus, task_wall_s=[None] * len(tasks),
                           task_cpu_s=[None] * len(tasks))
        t0 = time.perf_counter()

        def done(i: int, result: tuple) -> None:
            value, record.task_wall_s[i], record.task_cpu_s[i] = result
            on_done(i, value)

        try:
            self._map(fn, list(tasks), done, max(1, workers), cpus, start_method, fresh_process, description)
        finally:
            record.wall_s = time.perf_counter() - t0
            _publish(record)

    def _map(self, fn, tasks, done, workers, cpus, start_method, fresh_process, description) -> None:
        raise NotImplementedError

    def close(self) -> None:
        """Release what the executor holds (nothing for the local pool)."""


class LocalExecutor(Executor):
    """Worker processes on this machine, watched: a worker's death ends the map with `WorkerDied` at once.

    Each worker holds one task at a time, over a pipe of its own, so the driver always
    knows which task a worker runs and sees its exit (`multiprocessing.connection.wait`
    on the pipes and the process sentinels together). With one worker (or one task) the
    tasks run in this process.
    """

    name = "local"

    def __init__(self, max_workers: int | None = None):
        if max_workers is not None and max_workers < 1:
            raise ExecutorError(f"LocalExecutor(max_workers={max_workers}): give 1 or more worker processes.")
        self.max_workers = max_workers

    @property
    def workers(self) -> int:
        return self.max_workers or usable_cpus()

    def _map(self, fn, tasks, done, workers, cpus, start_method, fresh_process, description) -> None:
        if not tasks:
            return
        if (workers <= 1 or len(tasks) <= 1) and not fresh_process:
            for i, task in enumerate(tasks):
                done(i, _timed_call(fn, task))
            return
        _Pool(fn, tasks, done, min(workers, len(tasks)), start_method, fresh_process).run()


DRIVER_WATCH_S = 1.0  # how often a worker checks that its driver is alive


def _exit_when_orphaned(driver_pid: int) -> None:
    """End this worker once its driver is gone (killed): the pipe alone does not tell, since
    the other workers forked from the driver hold copies of its end, and a task or a send
    into a full pipe could wait forever."""
    while os.getppid() == driver_pid:
        time.sleep(DRIVER_WATCH_S)
    os._exit(0)


def _worker_main(conn, fn, one_task: bool) -> None:
    """A local worker: receive (index, task), send (index, ok, value or exception, traceback)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the driver's: it stops the workers
    threading.Thread(target=_exit_when_orphaned, args=(os.getppid(),), daemon=True,
                     name="excavrl-driver-watch").start()
    while True:
        try:
            msg = conn.recv()
        except (EOFError, OSError):
            return  # the driver is gone
        if msg is None:
            return
        i, task = msg
        try:
            reply = (i, True, _timed_call(fn, task), None)
        except BaseException as exc:  # noqa: BLE001 (every failure goes back to the driver)
            reply = (i, False, exc, traceback.format_exc())
        try:
            conn.send(reply)
        except (BrokenPipeError, ConnectionResetError, EOFError):
            return  # the driver is gone (killed): nobody waits for the result
        except Exception as exc:  # noqa: BLE001 (an unpicklable result or exception)
            conn.send((i, False, RuntimeError(f"{type(exc).__name__}: {exc} (sending the result back)"),
                       traceback.format_exc()))
        if one_task:
            return


class _RemoteTraceback(Exception):
    def __init__(self, tb: str):
        super().__init__(tb)
        self.tb = tb

    def __str__(self) -> str:
        return "\n" + self.tb


@dataclass
class _Worker:
    proc: object
    conn: object
    index: int | None = None  # the task it runs


class _Pool:
    """One map's worker processes and the driver's loop over them (see `LocalExecutor`)."""

    def __init__(self, fn, tasks, done, workers, start_method, fresh_process):
        self.fn, self.tasks, self.done = fn, tasks, done
        self.size, self.fresh = workers, fresh_process
        self.ctx = mp.get_context(start_method)
        self.workers: list[_Worker] = []

    def _start(self) -> _Worker:
        parent, child = self.ctx.Pipe()
        proc = self.ctx.Process(target=_worker_main, args=(child, self.fn, self.fresh), daemon=True,
                                name="excavrl-worker")
        proc.start()
        child.close()
        w = _Worker(proc, parent)
        self.workers.append(w)
        return w

    def run(self) -> None:
        pending = deque(range(len(self.tasks)))
        finished = 0
        try:
            for _ in range(self.size):
                self._start()
            while pending or any(w.index is not None for w in self.workers):
                for w in self.workers:
                    if w.index is None and pending:
                        w.index = pending.popleft()
                        try:
                            w.conn.send((w.index, self.tasks[w.index]))
                        except (BrokenPipeError, ConnectionResetError):
                            self._died(w, finished)  # it ended between two tasks
                busy = [w for w in self.workers if w.index is not None]
                ready = set(wait([w.conn for w in busy] + [w.proc.sentinel for w in busy]))
                for w in busy:
                    if w.conn in ready or w.proc.sentinel in ready:
                        reply = self._receive(w)
                        if reply is None:
                            self._died(w, finished)
                        i, ok, value, tb = reply
                        if not ok:
                            self._failed(w, i, value, tb)
                        w.index = None
                        self.done(i, value)
                        finished += 1
                        if self.fresh:
                            self._retire(w)
                            if pending:
                                self._start()
        finally:
            self._stop_all()

    def _receive(self, w: _Worker):
        """The worker's reply, or None if it died without one."""
        try:
            if w.conn.poll():
                return w.conn.recv()
        except (EOFError, OSError):
            pass
        w.proc.join(timeout=5)
        return None

    def _died(self, w: _Worker, finished: int) -> None:
        i = w.index
        raise WorkerDied(
            f"A worker process (pid {w.proc.pid}) stopped while it ran task {i + 1} of {len(self.tasks)} "
            f"({describe_task(self.tasks[i])}): {_signal_text(w.proc.exitcode)}. The {finished} tasks finished before "
            "it are kept; run the same command again to run the rest. A worker killed by SIGKILL is most often "
            "the out-of-memory killer (`dmesg` says); SIGSEGV or SIGABRT is a crash in native code. With "
            "`--executor ray` a task whose worker dies is retried instead.")

    def _failed(self, w: _Worker, i: int, exc: BaseException, tb: str | None) -> None:
        if tb is not None:
            exc.__cause__ = _RemoteTraceback(tb)
        with contextlib.suppress(AttributeError, TypeError):
            exc.add_note(f"(in task {i + 1} of {len(self.tasks)}, worker pid {w.proc.pid}: "
                         f"{describe_task(self.tasks[i])})")
        raise exc

    def _retire(self, w: _Worker) -> None:
        w.proc.join(timeout=30)
        w.conn.close()
        self.workers.remove(w)

    def _stop_all(self) -> None:
        for w in self.workers:
            if w.index is None and w.proc.is_alive():
                with contextlib.suppress(OSError, ValueError):
                    w.conn.send(None)
            else:
                w.proc.terminate()  # a task still running: the map is over (an error or Ctrl-C)
        deadline = time.monotonic() + 10
        for w in self.workers:
            w.proc.join(timeout=max(0.1, deadline - time.monotonic()))
            if w.proc.is_alive():
                w.proc.kill()
                w.proc.join()
            w.conn.close()
        self.workers = []


class RayExecutor(Executor):
    """Tasks on a Ray cluster: a local one started here, or the running cluster at `address`.

    `address=None` lets Ray decide (`$RAY_ADDRESS`, else a new local cluster of this
    process's usable CPUs on 127.0.0.1); "auto" joins the cluster this node belongs to;
    "HOST:PORT" joins that head. A task whose worker dies is retried up to `max_retries`
    times; an exception raised by the task itself is not retried (it would raise again).
    """

    name = "ray"

    def __init__(self, address: str | None = None, max_retries: int = 3, num_cpus: int | None = None):
        local = address is None and not os.environ.get("RAY_ADDRESS")
        if local and "ray" not in sys.modules:
            # A cluster of this machine alone listens on loopback only (Ray's switch for a
            # single-node cluster; `ray start --head` makes one that other nodes can join).
            os.environ.setdefault("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "0")
        try:
            import ray
        except ImportError:
            raise ExecutorError(f"--executor ray needs Ray, which is not installed: {RAY_INSTALL_HINT} (or use "
                                "--executor local, the default).") from None
        if max_retries < 0:
            raise ExecutorError(f"RayExecutor(max_retries={max_retries}) must be >= 0.")
        self.ray, self.max_retries = ray, max_retries
        self.started_here = False
        if not ray.is_initialized():
            env = {k: v for k, v in os.environ.items() if k.startswith(FORWARDED_ENV_PREFIXES)}
            kwargs: dict = {"address": address, "include_dashboard": False, "log_to_driver": True,
                            "runtime_env": {"env_vars": env} if env else None}
            if local:  # a new cluster of this machine, sized to the CPUs this process may use
                kwargs["num_cpus"] = num_cpus or usable_cpus()
            try:
                ray.init(**kwargs)
            except (ConnectionError, ValueError, RuntimeError) as exc:
                where = address or os.environ.get("RAY_ADDRESS") or "a new local cluster"
                raise ExecutorError(f"Could not start or join the Ray cluster at {where}: {exc}. Start its head "
                                    "with `ray start --head`, then give its address (--address HOST:6379 or "
                                    "$RAY_ADDRESS), or leave both unset for a local cluster.") from exc
            self.started_here = True
        self._remote = ray.remote(_timed_call)
        self._remote_once = ray.remote(max_calls=1)(_timed_call)  # its worker exits after the task

    @property
    def workers(self) -> int:
        return max(1, int(self.ray.cluster_resources().get("CPU", 1)))

    def _map(self, fn, tasks, done, workers, cpus, start_method, fresh_process, description) -> None:
        if not tasks:
            return
        ray = self.ray
        remote = (self._remote_once if fresh_process else self._remote).options(
            num_cpus=cpus, max_retries=self.max_retries, retry_exceptions=False, name=description or "excavrl task")
        fn_ref = ray.put(fn)
        pending = deque(range(len(tasks)))
        running: dict = {}
        try:
            while pending or running:
                while pending and len(running) < workers:  # in submission order, like the local pool
                    i = pending.popleft()
                    running[remote.remote(fn_ref, tasks[i])] = i
                ready, _ = ray.wait(list(running), num_returns=1)
                for ref in ready:
                    i = running.pop(ref)
                    try:
                        result = ray.get(ref)
                    except ray.exceptions.RayTaskError as exc:  # the task raised: its own exception
                        cause = exc.as_instanceof_cause()
                        with contextlib.suppress(AttributeError, TypeError):
                            cause.add_note(f"(in task {i + 1} of {len(tasks)} on Ray: {describe_task(tasks[i])})")
                        raise cause from None
                    except (ray.exceptions.WorkerCrashedError, ray.exceptions.NodeDiedError,
                            ray.exceptions.ObjectLostError, ray.exceptions.OwnerDiedError) as exc:
                        raise WorkerDied(
                            f"Task {i + 1} of {len(tasks)} ({describe_task(tasks[i])}) lost its Ray worker "
                            f"{self.max_retries + 1} times: {type(exc).__name__}: {exc}. The tasks finished before "
                            "are kept; run the same command again to run the rest.") from exc
                    done(i, result)
        finally:
            for ref in running:
                with contextlib.suppress(Exception):
                    ray.cancel(ref, force=True)

    def close(self) -> None:
        if self.started_here and self.ray.is_initialized():
            self.ray.shutdown()


# ----------------------------------------------------------------------------- the current executor

_CURRENT: list[Executor] = []
_DEFAULT: dict[str, Executor] = {}
_LOCK = threading.Lock()


def make_executor(kind: str | None = None, address: str | None = None, workers: int | None = None) -> Executor:
    """The executor `kind` names ("local" | "ray"; None: `$EXCAVRL_EXECUTOR`, else "local").

    `address` (Ray only) is the head to join; `workers` caps a local pool's processes.
    """
    kind = (kind or os.environ.get("EXCAVRL_EXECUTOR") or "local").strip().lower()
    if kind not in EXECUTORS:
        raise ExecutorError(f"Unknown executor {kind!r} (from --executor or $EXCAVRL_EXECUTOR); valid: "
                            f"{', '.join(EXECUTORS)}.")
    if kind == "local":
        if address:
            raise ExecutorError(f"--address {address} names a Ray cluster: add --executor ray (or drop --address "
                                "to run on this machine's worker processes).")
        return LocalExecutor(workers or None)
    return RayExecutor(address or None)


def current_executor() -> Executor:
    """The executor of the innermost `use_executor` block, else the environment's (made once)."""
    if _CURRENT:
        return _CURRENT[-1]
    with _LOCK:
        if "env" not in _DEFAULT:
            _DEFAULT["env"] = make_executor()
        return _DEFAULT["env"]


@contextlib.contextmanager
def use_executor(executor: Executor, close: bool = False) -> Iterator[Executor]:
    """Run every map inside the block on `executor` (closed at the end when `close`)."""
    _CURRENT.append(executor)
    try:
        yield executor
    finally:
        _CURRENT.remove(executor)
        if close:
            executor.close()
