"""The Ray executor on a local cluster of this machine (loopback): retries, resume, CPUs, the same results."""

import dataclasses
import hashlib
import json
import os
import signal
import sys
import time

import pytest

ray = pytest.importorskip("ray")  # the optional extra; scripts/setup.sh installs it for the tests

from test_executor import kill_driver_then_rerun  # noqa: E402

from excavrl.runtime.executor import LocalExecutor, RayExecutor, record_tasks, use_executor  # noqa: E402
from excavrl.runtime.parallel import run_tasks  # noqa: E402

# One test process runs the whole module (`--dist loadgroup`): one Ray cluster, not one per process.
pytestmark = pytest.mark.xdist_group("ray")


@pytest.fixture(scope="module")
def cluster():
    """One local Ray cluster of 2 CPUs for the module, on loopback, stopped at the end."""
    assert not ray.is_initialized()
    ray.init(num_cpus=2, include_dashboard=False, object_store_memory=100 * 2**20, log_to_driver=False)
    ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])  # Ray workers cannot import tests/
    try:
        yield ray.get_runtime_context().gcs_address
    finally:
        ray.shutdown()


def _dies_once(task):
    x, marker = task
    if x == 2 and not os.path.exists(marker):
        open(marker, "w").close()
        os.kill(os.getpid(), signal.SIGKILL)  # this Ray worker dies mid-task, once
    return x * 10


def test_the_cluster_listens_on_loopback(cluster):
    assert cluster.startswith("127.0.0.1:")


def test_a_task_whose_worker_is_killed_is_retried_and_the_run_completes(cluster, tmp_path):
    marker = tmp_path / "killed"
    with use_executor(RayExecutor()):
        out = run_tasks(_dies_once, [(x, str(marker)) for x in range(5)], 2, "dies once")
    assert marker.exists() and out == [0, 10, 20, 30, 40]


def _raises(x):
    if x == 1:
        raise KeyError(f"no such thing: {x}")
    return x


def test_a_task_that_raises_is_not_retried_and_raises_its_own_exception(cluster):
    with use_executor(RayExecutor()), pytest.raises(KeyError, match="no such thing") as info:
        run_tasks(_raises, range(3), 2, "raises")
    assert any("task 2 of 3 on Ray" in note for note in info.value.__notes__)


def _interval(x):
    t0 = time.time()
    time.sleep(0.4)
    return (t0, time.time())


def _meet(task):
    """Say this task runs, then wait (up to 30 s) for the other one: True if both ran at once."""
    i, folder = task
    open(os.path.join(folder, str(i)), "w").close()
    deadline = time.time() + 30
    while time.time() < deadline:
        if os.path.exists(os.path.join(folder, str(1 - i))):
            return True
        time.sleep(0.05)
    return False


def test_a_task_gets_the_cpus_it_asks_for_so_two_cpu_tasks_never_overlap_on_two_cpus(cluster, tmp_path):
    executor = RayExecutor()
    assert executor.workers == 2
    with use_executor(executor), record_tasks() as maps:
        met = run_tasks(_meet, [(0, str(tmp_path)), (1, str(tmp_path))], 2, "one cpu each", cpus=1)
        two = run_tasks(_interval, range(3), 4, "two cpus each", cpus=2)
    assert met == [True, True]  # one CPU each: both ran at once
    overlap = lambda a, b: a[0] < b[1] and b[0] < a[1]  # noqa: E731
    assert not any(overlap(a, b) for i, a in enumerate(two) for b in two[i + 1:])  # two CPUs each: one at a time
    assert [m.executor for m in maps] == ["ray", "ray"] and maps[1].cpus_per_task == 2
    assert all(w >= 0.39 for w in maps[1].task_wall_s)


def test_a_killed_driver_on_ray_restarted_resumes_without_redoing_finished_tasks(cluster, tmp_path):
    env = {**os.environ, "RAY_ADDRESS": cluster}  # the driver joins the module's cluster
    result, before, runs = kill_driver_then_rerun(tmp_path, "ray", 12, env=env, timeout=180)
    assert result == list(range(12))
    assert len(before) < 12 and all(runs[int(k)] == 1 for k in before)
    assert set(runs) == set(range(12))


def _fingerprint(out):
    """What must not depend on the executor: every checkpoint's weights and every trial's metrics."""
    weights = {str(p.relative_to(out)): hashlib.sha256(p.read_bytes()).hexdigest()
               for p in sorted(out.rglob("*.safetensors"))}
    cells = json.loads((out / "results.json").read_text())["cells"]
    return weights, cells


def test_the_tiny_pipeline_gives_the_same_weights_and_trials_on_the_local_pool_and_on_ray(cluster, tmp_path):
    import torch

    from excavrl.pipeline.config import preset
    from excavrl.pipeline.reproduce import Pipeline

    torch.set_num_threads(1)  # the encoders train in the driver: the same threads for both runs
    # The tiny preset on sand alone, without filmstrips and ablations: every kind of stage that
    # runs tasks, in a third of the time (wood blocks' episodes and the rendering are the slow part).
    cfg = dataclasses.replace(preset("tiny"), held_out_terrains=(), filmstrips=False, ablations=())
    runs = {}
    for name, executor in (("local", LocalExecutor()), ("ray", RayExecutor())):
        with use_executor(executor):
            Pipeline(cfg, tmp_path / name, workers=2, log=lambda m: None).run()
        runs[name] = _fingerprint(tmp_path / name)
        stages = {p.stem: json.loads(p.read_text()) for p in (tmp_path / name / "stages").glob("*.json")}
        assert stages["policies"]["executor"] == name and stages["policies"]["maps"][0]["executor"] == name
    (local_weights, local_cells), (ray_weights, ray_cells) = runs["local"], runs["ray"]
    assert len(local_weights) >= 10 and any("finetune" in k for k in local_weights)
    assert ray_weights == local_weights
    assert ray_cells == local_cells and local_cells["sand"]["iql_finetuned"]["n"] == 1
    # Every stage's record times its tasks: the cost model at the run's own worker count gives back its time.
    from excavrl.pipeline.plan import plan_run

    plan = plan_run(tmp_path / "ray", (2,), "wall")
    # 9 cells of one trial: the plunge, the fixed action, 2 demonstrators, BC, IQL, fine-tuned IQL, general x 2
    assert plan["stages"]["evaluate"]["tasks"] == 9 and plan["stages"]["policies"]["tasks"] == 3
    for name, st in plan["stages"].items():
        assert st["predicted_s"]["2"] == pytest.approx(st["measured_s"], rel=0.05, abs=0.5), name


def test_the_cli_runs_on_ray(cluster, tmp_path):
    from typer.testing import CliRunner

    from excavrl.cli import app

    out = tmp_path / "vd.json"
    result = CliRunner().invoke(app, ["evaluate", "--policy", "vertical_downward", "--terrain", "sand",
                                      "--episodes", "2", "--executor", "ray", "--json", str(out)])
    assert result.exit_code == 0, result.output
    trials = json.loads(out.read_text())["trials"]
    assert [t["seed"] for t in trials] == [5_000_000, 5_000_001]
    assert ray.is_initialized()  # the command joined the module's cluster and left it running
