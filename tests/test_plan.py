"""The cost model of `reproduce --plan`: list schedules by hand, stage records in, wall times out."""

import json

import pytest

from excavrl.pipeline.plan import plan_run, schedule, stage_costs


def test_schedule_starts_tasks_in_order_on_the_first_free_worker():
    assert schedule([3, 1, 1, 1], 2) == 3  # 3 | 1 1 1
    assert schedule([1, 1, 1, 3], 2) == 4  # 1 1 | 1 3: the long task last waits
    assert schedule([2, 2, 2], 1) == 6 and schedule([2, 2, 2], 8) == 2 and schedule([], 4) == 0
    with pytest.raises(ValueError, match="workers=0"):
        schedule([1], 0)


def _record(wall_s, maps, workers=2, resumed=False):
    return {"hash": "h", "wall_s": wall_s, "workers": workers, "resumed": resumed, "maps": maps}


def _map(walls, cpus, map_wall, workers=2, cpus_per_task=1):
    return {"description": "m", "executor": "local", "workers": workers, "cpus_per_task": cpus_per_task,
            "wall_s": map_wall, "task_wall_s": walls, "task_cpu_s": cpus}


def _run(tmp_path, records: dict):
    (tmp_path / "stages").mkdir()
    for name, rec in records.items():
        (tmp_path / "stages" / f"{name}.json").write_text(json.dumps(rec))
    return tmp_path


def test_a_stage_is_its_serial_part_plus_each_maps_overhead_and_schedule(tmp_path):
    out = _run(tmp_path, {
        # 4 tasks of 2 s wall (1.5 s CPU) on 2 workers took 5 s: 1 s of overhead; 3 s more in the driver
        "data": _record(8.0, [_map([2.0] * 4, [1.5] * 4, 5.0)]),
        "encoders": _record(10.0, []),  # all in the driver
        # trainings of 2 CPUs each: on 2 CPUs they ran one at a time, 2 x 4 s
        "policies": _record(8.0, [_map([4.0, 4.0], [8.0, 8.0], 8.0, workers=1, cpus_per_task=2)]),
        "report": _record(2.0, [], workers=None),
    })
    wall = plan_run(out, (1, 2, 4, 8), "wall")
    data = wall["stages"]["data"]
    assert data["serial_s"] == 3.0 and data["tasks"] == 4
    assert data["predicted_s"] == {"1": 3 + 8.0, "2": 3 + 1 + 4.0, "4": 3 + 1 + 2.0, "8": 3 + 1 + 2.0}
    assert data["predicted_s"]["2"] == data["measured_s"]  # its own worker count gives back what it measured
    assert wall["stages"]["encoders"]["predicted_s"]["8"] == 10.0
    assert wall["stages"]["policies"]["predicted_s"] == {"1": 8.0, "2": 8.0, "4": 4.0, "8": 4.0}
    assert wall["stages"]["report"]["predicted_s"]["8"] == 2.0
    assert wall["predicted_total_s"]["2"] == wall["measured_total_s"] == 28.0
    assert wall["floor_total_s"] == 3 + 1 + 2 + 10 + 4 + 2
    assert wall["task_wall_over_cpu"] == pytest.approx((8 + 8) / (6 + 16))
    cores = plan_run(out, (1, 4), "cpu")  # a core per worker: a task lasts its CPU seconds over its CPUs
    assert cores["stages"]["data"]["predicted_s"] == {"1": 3 + 6.0, "4": 3 + 1 + 1.5}
    assert cores["stages"]["policies"]["predicted_s"] == {"1": 8.0, "4": 4.0}


def test_the_fixed_action_search_runs_beside_the_encoders_on_the_workers_they_leave(tmp_path):
    out = _run(tmp_path, {
        "fixed_action": _record(6.0, [_map([1.0] * 6, [1.0] * 6, 6.0, workers=1)], workers=1),
        # one training of one CPU in a process of its own, 1 s of it in the driver
        "encoders": _record(8.0, [_map([7.0], [7.0], 7.0, workers=1)]),
        "ablations": _record(3.0, []),
    })
    plan = plan_run(out, (1, 2, 3), "cpu")
    assert plan["stages"]["ablations"]["predicted_s"]["2"] == 3.0  # a stage of the pipeline like the others
    assert plan["stages"]["fixed_action"]["predicted_s"] == {"1": 6.0, "2": 6.0, "3": 3.0}  # on N - 1 workers
    assert plan["predicted_total_s"]["1"] == 6 + 8 + 3  # no worker to spare: one after the other
    assert plan["predicted_total_s"]["2"] == max(8, 6) + 3  # the search on the one worker left
    assert plan["predicted_total_s"]["3"] == max(8, 3) + 3  # on two


def test_the_plan_names_resumed_stages_and_refuses_what_it_cannot_read(tmp_path):
    with pytest.raises(ValueError, match="holds no stage records.*run `excavrl reproduce"):
        plan_run(tmp_path / "none")
    out = _run(tmp_path, {"data": _record(1.0, [], resumed=True), "encoders": {"hash": "h", "wall_s": 2.0}})
    with pytest.raises(ValueError, match="encoders.json was written before stage records timed their tasks"):
        stage_costs(out)
    (out / "stages" / "encoders.json").unlink()
    assert plan_run(out, (2,))["resumed_stages"] == ["data"]
    with pytest.raises(ValueError, match="durations='gpu'"):
        plan_run(out, (2,), "gpu")
    with pytest.raises(ValueError, match="worker counts >= 1"):
        plan_run(out, (0,))


def test_the_cli_prints_the_plan_and_writes_it(tmp_path):
    from typer.testing import CliRunner

    from excavrl.cli import app

    out = _run(tmp_path, {"data": _record(8.0, [_map([2.0] * 4, [1.5] * 4, 5.0)])})
    result = CliRunner().invoke(app, ["reproduce", "--plan", "--out", str(out), "--workers", "3"])
    assert result.exit_code == 0, result.output
    assert "measured and predicted on N workers" in " ".join(result.output.split()) and "data" in result.output
    assert "took 1.33x their CPU time" in " ".join(result.output.split())  # 2 s tasks of 1.5 s CPU
    saved = json.loads((out / "plan.json").read_text())
    assert saved["cores"]["workers"] == [1, 2, 3, 8, 32, 128]
    assert saved["cores"]["stages"]["data"]["predicted_s"]["3"] == 3 + 1 + 3.0  # 1.5 1.5 | 1.5 ... on 3
