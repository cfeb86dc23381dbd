"""Every study under studies/ smoke-run at its tiny scale, as its command line runs it."""
import json
import runpy
import shutil
import sys
from pathlib import Path

import pytest

STUDIES = Path(__file__).resolve().parents[1] / "studies"
# study -> (extra arguments, the report's list of results, keys each result has)
EXPECT = {
    "halt_sweep": (["--workers", "1"], "cells", {"terrain", "policy", "halt_N", "jam_rate", "peak_reached_rate"}),
    "plunge_speed": (["--workers", "1"], "cells", {"terrain", "speed_m_s", "jammed_rate", "success_rate"}),
    "operator_variants": (["--workers", "1"], "cells", {"terrain", "variant", "difference_to_scripted",
                                                       "difference_ci95"}),
    "finetune_actor_lr": ([], "policies", {"policy", "actor_lr", "return_mean", "success_rate"}),
    "learning_curve": (["--workers", "1"], "rows", {"terrain", "method", "iql_steps", "return_iqm", "seed_means"}),
    "scripted_variants": (["--workers", "1"], "cells", {"terrain", "variant", "success", "jam",
                                                        "difference_to_today"}),
    "demo_information": ([], "cells", {"split", "linear_raw", "mlp_raw", "lstm_supervised", "raw_mean_of_k"}),
    "zdemo_target": ([], "cells", {"variant", "single_demo_probe", "raw_statistics_probe", "products_probe"}),
    "encoder_variants": (["--workers", "1"], "cells", {"variant", "terrain", "method", "return_iqm", "n_jammed"}),
}


def test_every_study_has_a_smoke_run():
    assert {p.stem for p in STUDIES.glob("*.py")} == set(EXPECT)


@pytest.mark.parametrize("name", sorted(EXPECT))
def test_study_runs_at_tiny_scale_and_writes_its_report(name, tmp_path, monkeypatch):
    extra, key, fields = EXPECT[name]
    monkeypatch.setattr(sys, "argv", [f"{name}.py", "--scale", "tiny", "--out", str(tmp_path), *extra])
    runpy.run_path(str(STUDIES / f"{name}.py"), run_name="__main__")
    report = json.loads((tmp_path / f"{name}.json").read_text())
    assert report["scale"] == "tiny" and report[key]
    for row in report[key]:
        assert fields <= set(row), f"{name}: {sorted(fields - set(row))} missing"
    if name == "halt_sweep":  # the default threshold given explicitly is the same physics: the same episodes
        at_default = [r for r in report["episodes"] if r["halt_N"] in (None, report["default_halt_N"])]
        assert len({(r["jammed"], r["steps"], r["max_contact_force_N"]) for r in at_default}) == 1


def test_learning_curve_rule_picks_the_smallest_count_no_longer_run_beats():
    verdict = runpy.run_path(str(STUDIES / "learning_curve.py"))["verdict"]
    rng = __import__("numpy").random.default_rng(0)

    def run(mean):  # one cell of 20 evaluation seeds on one terrain
        return {"cells": {"sand": {"iql": {"trials": [{"seed": s, "return": mean + rng.normal(0, 1)}
                                                      for s in range(20)]}}}}

    rising_then_flat = {10: run(-60.0), 20: run(-30.0), 50: run(-30.0)}
    assert verdict(rising_then_flat)["enough"] == 20
    still_rising = {10: run(-60.0), 20: run(-45.0), 50: run(-30.0)}
    assert verdict(still_rising)["enough"] is None
    assert verdict({10: run(-30.0), 20: run(-60.0)})["enough"] == 10  # longer is worse: 10 is enough


def test_learning_curve_reads_recorded_counts_and_refuses_a_record_of_other_encoders(tmp_path, monkeypatch):
    def study(out, *extra):
        monkeypatch.setattr(sys, "argv", ["learning_curve.py", "--scale", "tiny", "--workers", "1",
                                          "--out", str(out), *extra])
        runpy.run_path(str(STUDIES / "learning_curve.py"), run_name="__main__")
        return json.loads((out / "learning_curve.json").read_text())

    first = study(tmp_path / "first")
    again = study(tmp_path / "again", "--measured", str(tmp_path / "first" / "record"))
    assert again["rows"] == first["rows"] and again["complete"]
    assert not list((tmp_path / "again").glob("iql-*")), "recorded counts must not be run again"

    other = tmp_path / "other"
    shutil.copytree(tmp_path / "first" / "record" / "iql-40", other / "iql-40")
    partial = study(tmp_path / "partial", "--measured", str(other), "--report-only")  # runs nothing
    assert partial["finished"] == [40] and not partial["complete"]
    assert partial["rows"] == [r for r in first["rows"] if r["iql_steps"] == 40]
    diag = json.loads((other / "iql-40" / "encoder-diagnostics.json").read_text())
    diag["reconstruction"]["trajectory_mse"] += 1e-9  # encoders trained on another CPU model
    (other / "iql-40" / "encoder-diagnostics.json").write_text(json.dumps(diag))
    with pytest.raises(SystemExit, match="encoders differ"):
        study(tmp_path / "mixed", "--measured", str(other))

    results = json.loads((other / "iql-40" / "results.json").read_text())
    results["config"]["eval_trials"] += 1
    (other / "iql-40" / "results.json").write_text(json.dumps(results))
    with pytest.raises(SystemExit, match="another configuration .*eval_trials"):
        study(tmp_path / "refused", "--measured", str(other))
