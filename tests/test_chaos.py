"""scripts/chaos.py: its comparison of two runs, and the chaos test itself at a reduced size."""

import importlib.util
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

SCRIPT = Path(__file__).resolve().parents[1] / "scripts" / "chaos.py"


@pytest.fixture(scope="module")
def chaos():
    spec = importlib.util.spec_from_file_location("chaos", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    sys.modules["chaos"] = module  # dataclasses look their module up
    spec.loader.exec_module(module)
    yield module
    del sys.modules["chaos"]


def _run_folder(root: Path, weight: float, wall_s: float) -> Path:
    from safetensors.numpy import save_file

    (root / "checkpoints" / "step_1").mkdir(parents=True)
    save_file({"w": np.array([1.0, weight], np.float32)}, str(root / "checkpoints" / "step_1" / "model.safetensors"))
    np.savez(root / "ep_0.npz", obs=np.arange(6.0).reshape(2, 3))
    (root / "stages").mkdir()
    (root / "stages" / "data.json").write_text(json.dumps({"hash": "abc", "wall_s": wall_s,
                                                           "path": str(root / "data")}))
    return root


def test_compare_finds_one_ulp_and_ignores_only_the_listed_fields(chaos, tmp_path):
    ref = _run_folder(tmp_path / "ref", 2.0, wall_s=1.0)
    same = _run_folder(tmp_path / "same", 2.0, wall_s=9.0)  # another wall time, the npz written later
    (same / ".ep_1.npz.123.abcd.tmp").write_bytes(b"half")  # a killed write: debris, not compared
    aliases = {str(ref): "<job>", str(same): "<job>"}
    assert chaos.compare(ref, same, aliases) == []
    assert chaos.walk(same)[1] == [".ep_1.npz.123.abcd.tmp"]
    other = _run_folder(tmp_path / "other", float(np.nextafter(np.float32(2.0), np.float32(3.0))), wall_s=1.0)
    (other / "stages" / "data.json").write_text(json.dumps({"hash": "abd", "wall_s": 1.0, "path": str(other)}))
    found = chaos.compare(ref, other, {**aliases, str(other): "<job>"})
    assert any("model.safetensors:w differs" in d for d in found)
    assert any("stages/data.json:hash" in d for d in found) and any("stages/data.json:path" in d for d in found)
    (other / "ep_0.npz").write_bytes((other / "ep_0.npz").read_bytes()[:40])
    assert [b.split(":")[0] for b in chaos.unreadable(other)] == ["ep_0.npz"]


def test_kills_and_damaged_files_at_a_reduced_size(tmp_path):
    """Two hard kills of collect and of train-encoders, each chain rerun to the end and identical to
    an uninterrupted run; three damaged files: a staged episode and a dataset's metadata.json,
    repaired by the rerun, and the encoders' weights, a clear error. The other cases need the
    train, finetune and reproduce references (minutes): `python scripts/chaos.py` runs them all."""
    report_path = tmp_path / "chaos.json"
    proc = subprocess.run([sys.executable, str(SCRIPT), "--kills", "4", "--jobs", "collect,train-encoders",
                           "--cases", "npz,metadata,encoders", "--out", str(tmp_path / "runs"), "--json",
                           str(report_path)], capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    report = json.loads(report_path.read_text())
    assert [(r["job"], r["kills"], r["identical"], r["corrupt"], r["orphans"]) for r in report["kill"]] == [
        ("collect", 2, True, [], []), ("train-encoders", 2, True, [], [])]
    assert [(r["case"], r["outcome"]) for r in report["corrupt"]] == [
        ("npz", "repaired"), ("metadata", "repaired"), ("encoders", "clear error")]
