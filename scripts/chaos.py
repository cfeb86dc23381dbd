"""Chaos test: hard kills at random moments of collect, train, fine-tune and a tiny reproduce,
each followed by a rerun; and damaged files between runs.

    PYTHONPATH=src python scripts/chaos.py                       # small: 20 kills + corrupt mode
    PYTHONPATH=src python scripts/chaos.py --scale large --kills 60
    PYTHONPATH=src python scripts/chaos.py --mode kill --kills 4 --jobs collect,train

Every job runs as `python -m excavrl.cli ...` in a process group of its own. First an
uninterrupted reference of each job, in its own folder. Then, per job, a chain in a fresh
folder: the job is started and its process group SIGKILLed at a moment drawn uniformly
from (0, the reference's wall time), seeded (the shortest uninterrupted run's, once a
chain's first attempt ran to the end); started again in the same folder and killed
again at a fresh moment, ...; once the job's kills are spent, run to completion. An
attempt that finishes before its moment ends the chain (a resumed job has less left to
do); the job's remaining kills go to a new chain. After each kill: no orphan process
(every child carries a tag in its environment) and every file the project reads
opens. After the final run: the same again, and the folder is identical to the reference:

* datasets: the arrays and attributes of every Minari HDF5 file and staged `.npz`
  episode, read back, so a difference is named by its field; a file of equal contents
  but other bytes (an HDF5 layout is not part of the data) is listed, not failed;
* weights: every tensor of every `.safetensors` file, bit for bit;
* JSON, JSON lines and CSV files parsed, every field equal except `IGNORED` below (wall
  times, CPU shares, what a resumed run reports about itself), each run's folders
  written as `<job>`; the set of files equal (temporary files, hidden builds `data` does
  not point at, and files set aside as corrupt are left out and reported as leftovers).
  Pictures and rendered text (PNG, HTML, Markdown) are not compared: they show the
  numbers compared here and the wall times that differ.

Corrupt mode: copies of the finished references, in each one file the project reads
damaged (truncated, or bytes flipped), then the job or a command that reads the file is
run. It passes on exit 0 with outputs identical to the reference and every file opening
(an automatic repair), or on a non-zero exit with an `error:` line that names the damaged
file or its folder and no traceback (a clear error). A traceback, an error that does not
say which file (an unclear error), or exit 0 with other outputs (a wrong result) fails.

Prints a table, writes `--json`, exits 1 when a check fails. `--out` keeps the folders
(default: a temporary folder, removed when every check passed).
"""

from __future__ import annotations

import argparse
import csv
import fnmatch
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import time
import uuid
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

TAG_VAR = "EXCAVRL_CHAOS_TAG"
TERRAIN = "sand"  # the fastest terrain by far: the particle terrains simulate 5-30x slower

# (file pattern, field pattern) pairs whose values legitimately differ between two runs of
# the same job, matched with fnmatch against "<relative path>" and "<dotted field path>".
IGNORED = [
    # How long it took, on what share of the CPU, in how much memory.
    ("results.json", "wall_time_s.*"),
    ("results.json", "cpu_share_by_stage.*"),
    ("results.json", "peak_rss_MB"),
    ("stages/*.json", "wall_s"),
    ("stages/*.json", "cpu_share.*"),
    ("stages/*.json", "peak_rss_MB"),
    ("finetune/*/done.json", "wall_s"),
    # What a rerun says about itself: the stages it resumed or found done, the tasks it ran
    # (with their wall and CPU seconds), the episodes it collected.
    ("results.json", "resumed_stages*"),
    ("results.json", "skipped_stages*"),
    ("stages/*.json", "resumed"),
    ("stages/*.json", "maps*"),
    ("stages/data.json", "outputs.collect.collected"),
]
COMPARED = (".safetensors", ".npz", ".hdf5", ".json", ".jsonl", ".csv")


# --------------------------------------------------------------------------- jobs

@dataclass(frozen=True)
class Scale:
    episodes: int  # collect: scripted sand episodes
    collect_workers: int
    encoder_steps: int
    iql_steps: int
    finetune_rounds: int
    reproduce_sets: tuple[str, ...]  # --set overrides of the tiny preset
    kills: int  # the default --kills


SMALL_SETS = ("held_out_terrains=[]", "scripted_episodes=2", "teleop_episodes=0", "demo_k=1", "encoder_steps=4",
              "iql_steps=20", "bc_steps=20", "filmstrips=false", "ablations=[]")
SCALES = {
    "small": Scale(3, 1, 10, 200, 1, SMALL_SETS, 20),
    # The tiny preset as shipped, but for its held-out particle terrain and its filmstrips.
    "large": Scale(8, 2, 40, 1000, 2, ("held_out_terrains=[]", "filmstrips=false"), 60),
}
JOBS = ("collect", "train-encoders", "train", "finetune", "reproduce")  # what --jobs chooses from
# A job reads the reference outputs of these (they run first). `summary` reads the datasets (corrupt mode).
NEEDS = {"collect": (), "train-encoders": ("collect",), "train": ("collect", "train-encoders"),
         "finetune": ("collect", "train"), "reproduce": (), "summary": ("collect",)}


def job_argv(job: str, folder: Path, refs: dict[str, Path], sc: Scale) -> list[str]:
    """The excavrl command line of `job` writing into `folder` (inputs: the reference outputs `refs`)."""
    data = str(refs.get("collect", folder) / "data")
    if job == "collect":
        return ["collect", "--terrain", TERRAIN, "--source", "scripted", "--episodes", str(sc.episodes),
                "--workers", str(sc.collect_workers), "--data-dir", str(folder / "data")]
    if job == "train-encoders":
        return ["train-encoders", "--terrain", TERRAIN, "--steps", str(sc.encoder_steps), "--out", str(folder),
                "--data-dir", data]
    if job == "train":
        return ["train", "--algo", "iql", "--terrain", TERRAIN, "--steps", str(sc.iql_steps), "--encoders",
                str(refs["train-encoders"] / "encoders"), "--out", str(folder), "--data-dir", data]
    if job == "finetune":
        return ["finetune", "--policy", str(refs["train"]), "--terrain", TERRAIN, "--rounds", str(sc.finetune_rounds),
                "--out", str(folder), "--data-dir", data]
    if job == "reproduce":
        sets = [x for s in sc.reproduce_sets for x in ("--set", s)]
        return ["reproduce", "--preset", "tiny", *sets, "--workers", "1", "--out", str(folder)]
    if job == "summary":
        return ["data", "summary", "--data-dir", data, "--out", str(folder)]
    raise ValueError(f"unknown job {job!r}; valid: {', '.join(JOBS)}")


@dataclass
class Attempt:
    rc: int | None
    killed: bool
    wall_s: float
    log: Path

    def tail(self, n: int = 3) -> str:
        lines = [x for x in self.log.read_text(errors="replace").splitlines() if x.strip()]
        return " | ".join(lines[-n:])


class Runner:
    """Starts excavrl commands in their own process group, each child tagged for the orphan check."""

    def __init__(self, logs: Path):
        self.logs = logs
        logs.mkdir(parents=True, exist_ok=True)
        self.count = 0
        self.tag = uuid.uuid4().hex

    def run(self, argv: list[str], name: str, kill_after: float | None = None, timeout: float = 1800) -> Attempt:
        self.count += 1
        log = self.logs / f"{self.count:03d}-{name}.txt"
        # One torch thread (the weights depend on the thread count; and one core), no line wrapping.
        env = {**os.environ, TAG_VAR: self.tag, "EXCAVRL_TORCH_THREADS": "1", "COLUMNS": "200"}
        t0 = time.perf_counter()
        with open(log, "w") as f:
            proc = subprocess.Popen([sys.executable, "-m", "excavrl.cli", *argv], stdout=f, stderr=subprocess.STDOUT,
                                    stdin=subprocess.DEVNULL, env=env, start_new_session=True)
            try:
                proc.wait(timeout=kill_after if kill_after is not None else timeout)
            except subprocess.TimeoutExpired:
                try:
                    os.killpg(proc.pid, signal.SIGKILL)
                except ProcessLookupError:
                    pass
                proc.wait()
        wall = time.perf_counter() - t0
        return Attempt(proc.returncode, proc.returncode == -signal.SIGKILL and kill_after is not None, wall, log)

    def orphans(self) -> list[str]:
        """Live processes carrying this runner's tag (waits up to 3 s for the kernel to reap them); killed."""
        found: list[str] = []
        for _ in range(30):
            found = []
            for proc in Path("/proc").iterdir():
                if not proc.name.isdigit():
                    continue
                try:
                    if (proc / "stat").read_text().rsplit(")", 1)[1].split()[0] == "Z":
                        continue
                    if f"{TAG_VAR}={self.tag}".encode() in (proc / "environ").read_bytes().split(b"\0"):
                        cmd = (proc / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
                        found.append(f"{proc.name} {cmd[:120]}")
                except (OSError, IndexError):
                    continue
            if not found:
                return []
            time.sleep(0.1)
        for line in found:
            try:
                os.kill(int(line.split()[0]), signal.SIGKILL)
            except OSError:
                pass
        return found


# --------------------------------------------------------------------------- reading and comparing files

def is_debris(path: Path) -> bool:
    """A temporary file or folder of a write in flight, a hidden build `data` does not use, a file set aside."""
    name = path.name
    if name.endswith(".tmp") or re.search(r"\.corrupt(-\d+)?$", name):
        return True
    if name.startswith(".data-") or name.startswith(".data.") or name.startswith(".link-"):
        link = path.parent / "data"
        return not (link.is_symlink() and os.readlink(link) == name)
    return False


def walk(root: Path) -> tuple[dict[str, Path], list[str]]:
    """({relative path: file} of what the project reads, following `data` links, [debris])."""
    files, debris = {}, []
    for dirpath, dirnames, filenames in os.walk(root, followlinks=True):
        here = Path(dirpath)
        for name in list(dirnames) + filenames:
            if is_debris(here / name):
                debris.append(str((here / name).relative_to(root)))
        # published builds are read through `data`; a folder set aside is debris, not read
        dirnames[:] = [d for d in dirnames if not d.startswith(".") and not is_debris(here / d)]
        for name in filenames:
            if not name.startswith(".") and not is_debris(here / name):
                files[str((here / name).relative_to(root))] = here / name
    return files, sorted(debris)


def read_any(path: Path, aliases: dict[str, str] | None = None):
    """The contents of a file in comparable form, each path of `aliases` in its text written as its
    placeholder (a run folder as `<job>`); raises when it does not open."""
    suffix = path.suffix
    if suffix == ".safetensors":
        from safetensors.numpy import load_file

        return dict(load_file(str(path)))
    if suffix == ".npz":
        with np.load(path, allow_pickle=False) as z:
            return {k: z[k] for k in z.files}
    if suffix == ".hdf5":
        import h5py

        out = {}
        with h5py.File(path, "r") as f:
            def visit(name, obj):
                out[name + "/@attrs"] = {k: _plain(v) for k, v in obj.attrs.items()}
                if isinstance(obj, h5py.Dataset):
                    out[name] = obj[()]
            f.visititems(visit)
            out["/@attrs"] = {k: _plain(v) for k, v in f.attrs.items()}
        return out
    text = path.read_text()
    for folder in sorted(aliases or {}, key=len, reverse=True):  # /x/train-encoders before /x/train
        text = text.replace(folder, aliases[folder])
    if suffix == ".json":
        return json.loads(text)
    if suffix == ".jsonl":
        rows, torn = {}, 0
        for i, line in enumerate(text.splitlines()):
            try:
                row = json.loads(line)
            except json.JSONDecodeError:
                torn += 1  # a line a killed writer left half-written: readers skip it (runtime.episode_log)
                continue
            rows[str(row.get("task_key", i))] = row
        return rows
    if suffix == ".csv":
        return list(csv.reader(text.splitlines()))
    return path.read_bytes()


def _plain(v):
    if isinstance(v, bytes):
        return v.decode(errors="replace")
    if isinstance(v, np.ndarray):
        return v.tolist()
    if isinstance(v, np.generic):
        return v.item()
    return v


def ignored(rel: str, key: str) -> bool:
    return any(fnmatch.fnmatch(rel, f) and fnmatch.fnmatch(key, k) for f, k in IGNORED)


def diff(a, b, rel: str, key: str = "") -> list[str]:
    """Where two file contents differ (dotted paths), the IGNORED fields aside."""
    if key and ignored(rel, key):
        return []
    if isinstance(a, dict) and isinstance(b, dict):
        out = []
        for k in sorted(set(a) | set(b), key=str):
            sub = f"{key}.{k}" if key else str(k)
            if k not in a or k not in b:
                if not ignored(rel, sub):
                    out.append(f"{rel}:{sub} only in {'reference' if k in a else 'rerun'}")
                continue
            out += diff(a[k], b[k], rel, sub)
        return out
    if isinstance(a, list) and isinstance(b, list):
        if len(a) != len(b):
            return [f"{rel}:{key or '<top>'} has {len(b)} items, the reference {len(a)}"]
        return [d for i, (x, y) in enumerate(zip(a, b, strict=True)) for d in diff(x, y, rel, f"{key}.{i}" if key
                                                                                       else str(i))]
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        a, b = np.asarray(a), np.asarray(b)
        same = a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes()
        return [] if same else [f"{rel}:{key or '<array>'} differs ({a.dtype}{a.shape} vs {b.dtype}{b.shape})"]
    if type(a) is not type(b) or a != b:
        if isinstance(a, float) and isinstance(b, float) and np.isnan(a) and np.isnan(b):
            return []
        return [f"{rel}:{key or '<value>'} is {str(b)[:60]!r}, the reference {str(a)[:60]!r}"]
    return []


def unreadable(root: Path) -> list[str]:
    """Files the project reads under `root` that do not open (debris aside)."""
    files, _ = walk(root)
    bad = []
    for rel, path in files.items():
        if path.suffix in COMPARED:
            try:
                read_any(path)
            except Exception as exc:  # any failure to open is the finding
                bad.append(f"{rel}: {type(exc).__name__}: {str(exc)[:80]}")
    return bad


def compare(ref: Path, run: Path, aliases: dict[str, str], bytes_differ: list[str] | None = None) -> list[str]:
    """How the folder `run` differs from the reference folder `ref` (empty: identical); the paths of
    `aliases` are written as their placeholders on both sides (each run names its own folders).
    Datasets and weights whose contents are equal but bytes are not go to `bytes_differ`."""
    a, _ = walk(ref)
    b, _ = walk(run)
    out = [f"{rel} only in the reference" for rel in sorted(set(a) - set(b))]
    out += [f"{rel} only in the rerun" for rel in sorted(set(b) - set(a))]
    for rel in sorted(set(a) & set(b)):
        if a[rel].suffix not in COMPARED:
            continue
        try:
            found = diff(read_any(a[rel], aliases), read_any(b[rel], aliases), rel)
        except Exception as exc:
            found = [f"{rel}: does not open ({type(exc).__name__}: {str(exc)[:80]})"]
        out += found
        binary = a[rel].suffix in (".safetensors", ".npz", ".hdf5")
        if not found and binary and bytes_differ is not None and a[rel].read_bytes() != b[rel].read_bytes():
            bytes_differ.append(rel)
    return out


# --------------------------------------------------------------------------- kill mode

@dataclass
class JobResult:
    job: str
    kills: int = 0
    reruns: int = 0
    chains: int = 0
    missed: int = 0  # attempts that finished before their kill moment
    identical: bool = True
    differences: list[str] = field(default_factory=list)
    corrupt: list[str] = field(default_factory=list)  # files that did not open, after a kill or at the end
    leftovers: list[str] = field(default_factory=list)  # debris left at the end of a chain
    bytes_differ: list[str] = field(default_factory=list)  # binary files of equal contents, other bytes
    orphans: list[str] = field(default_factory=list)
    errors: list[str] = field(default_factory=list)  # attempts that failed (exit status, last lines)
    kill_after_s: list[float] = field(default_factory=list)  # each killed attempt's run time
    wall_s: float = 0.0

    @property
    def passed(self) -> bool:
        return self.identical and not (self.corrupt or self.orphans or self.errors)


class References:
    """The uninterrupted run of each job, in `<root>/reference/<job>`, made when first asked for
    (with the references it reads)."""

    def __init__(self, root: Path, runner: Runner, sc: Scale, log):
        self.root, self.runner, self.sc, self.log = root, runner, sc, log
        self.folders: dict[str, Path] = {}
        self.walls: dict[str, float] = {}

    def get(self, job: str) -> Path:
        if job not in self.folders:
            for need in NEEDS[job]:
                self.get(need)
            folder = self.root / "reference" / job
            a = self.runner.run(job_argv(job, folder, self.folders, self.sc), f"reference-{job}")
            if a.rc != 0:
                raise RuntimeError(f"the reference {job} failed (exit {a.rc}): {a.tail()}; log: {a.log}")
            self.folders[job], self.walls[job] = folder, a.wall_s
            self.log(f"reference {job}: {a.wall_s:.1f} s")
        return self.folders[job]

    def aliases(self) -> dict[str, str]:
        return {str(folder): f"<{job}>" for job, folder in self.folders.items()}


def kill_job(job: str, kills: int, refs: References, root: Path, runner: Runner, rng: np.random.Generator,
             log) -> JobResult:
    """`kills` hard kills of `job` at random moments, in chains each run to completion and compared."""
    refs.get(job)
    ref_wall = refs.walls[job]
    res = JobResult(job)
    t_job = time.perf_counter()
    while res.kills < kills or res.chains == 0:
        if res.chains >= 2 * kills + 2:
            res.errors.append(f"{res.chains} chains and only {res.kills} of {kills} kills landed")
            break
        res.chains += 1
        folder = root / "kill" / f"{job}-{res.chains}"
        argv = job_argv(job, folder, refs.folders, refs.sc)
        attempt_no = 0
        while True:
            delay = float(rng.uniform(0, ref_wall)) if res.kills < kills else None
            attempt_no += 1
            res.reruns += attempt_no > 1
            a = runner.run(argv, f"{job}-{res.chains}-{attempt_no}", kill_after=delay,
                           timeout=max(600.0, 20 * ref_wall))
            res.orphans += runner.orphans()
            if a.killed:
                res.kills += 1
                res.kill_after_s.append(round(delay, 2))
                res.corrupt += [f"after kill {res.kills}: {b}" for b in unreadable(folder)] if folder.exists() else []
                continue
            res.missed += delay is not None  # it finished first: this chain is done, the next one starts afresh
            if attempt_no == 1 and a.rc == 0:
                ref_wall = min(ref_wall, a.wall_s)  # a whole run this quick: later moments fall within it
            if a.rc != 0:
                res.errors.append(f"chain {res.chains}, attempt {attempt_no}: exit {a.rc}: {a.tail()}")
                break
            res.corrupt += unreadable(folder)
            res.differences += compare(refs.folders[job], folder, {**refs.aliases(), str(folder): f"<{job}>"},
                                       res.bytes_differ)
            res.leftovers += [f"chain {res.chains}: {d}" for d in walk(folder)[1]]
            break
        if res.errors:
            break
    res.identical = not (res.differences or res.errors)
    res.wall_s = time.perf_counter() - t_job
    log(f"kill {job}: {res.kills} kills, {res.reruns} reruns, {res.chains} chain(s), "
        f"{'identical' if res.identical else 'DIFFERENT'}, {res.wall_s:.0f} s")
    return res


# --------------------------------------------------------------------------- corrupt mode

@dataclass(frozen=True)
class Case:
    id: str  # what --cases names
    name: str
    job: str  # whose reference folder is copied and damaged
    pattern: str  # glob of the files to damage, relative to that folder
    consumer: str  # the command run afterwards: "rerun" (the job itself), or a job reading the damaged copy


CASES = (
    Case("npz", "staged episode (.npz)", "collect", "data/staging/*/*/ep_*.npz", "rerun"),
    Case("hdf5", "Minari dataset (.hdf5)", "collect", "data/minari/excavrl/*/scripted-v0/data/main_data.hdf5",
         "summary"),
    Case("metadata", "Minari metadata.json", "collect", "data/minari/excavrl/*/*/data/metadata.json", "rerun"),
    Case("encoders", "encoders (.safetensors)", "train-encoders", "encoders/model.safetensors", "train"),
    Case("checkpoint", "checkpoint (.safetensors)", "train", "checkpoints/step_*/model.safetensors", "rerun"),
    Case("meta", "checkpoint meta.json", "train", "checkpoints/step_*/meta.json", "finetune"),
    Case("stage", "stage record (stages/*.json)", "reproduce", "stages/*.json", "rerun"),
    Case("results", "results.json", "reproduce", "results.json", "rerun"),
    Case("cells", "evaluation cells.json", "reproduce", "evaluate/cells.json", "rerun"),
)


def damage(path: Path, rng: np.random.Generator) -> str:
    """Truncate `path` or flip some of its bytes (through a symbolic link: the file it names)."""
    path = path.resolve()
    data = bytearray(path.read_bytes())
    if rng.random() < 0.5 or len(data) < 16:
        keep = int(rng.integers(0, max(1, len(data))))
        path.write_bytes(bytes(data[:keep]))
        return f"truncated to {keep} of {len(data)} bytes"
    at = rng.choice(len(data), size=min(8, len(data)), replace=False)
    for i in at:
        data[i] ^= int(rng.integers(1, 256))
    path.write_bytes(bytes(data))
    return f"{len(at)} bytes flipped"


def set_aside_only(found: list[str], target: Path, folder: Path) -> tuple[list[str], str]:
    """A finished run's older checkpoint that was damaged is moved aside, not trained again (the
    final weights are intact): its absence is then the only difference. (differences left, note)"""
    step = target.parent
    if not step.name.startswith("step_") or not list(step.parent.glob(step.name + ".corrupt*")):
        return found, ""
    rel = str(step.relative_to(folder)) + "/"
    left = [f for f in found if not (f.startswith(rel) and f.endswith(" only in the reference"))]
    return left, (" (an older checkpoint set aside)" if len(left) < len(found) else "")


def corrupt_case(case: Case, refs: References, root: Path, runner: Runner, rng: np.random.Generator, log) -> dict:
    """Damage one file of a copy of `case.job`'s reference, run the consumer, judge what it did.

    repaired / correct result: exit 0, and the folder it wrote (the job's own, on a rerun)
    identical to the reference's with every file opening. clear error: a non-zero exit,
    an `error:` line naming the damaged file or its folder, no traceback. Anything else fails."""
    number = CASES.index(case) + 1
    folder = root / "corrupt" / f"{number}-{case.job}"
    shutil.copytree(refs.get(case.job), folder, symlinks=True)
    candidates = sorted(folder.glob(case.pattern))
    row = {"case": case.id, "name": case.name, "job": case.job, "consumer": case.consumer, "passed": False}
    if not candidates:
        row.update(outcome="no such file", detail=f"nothing matches {case.pattern} in {refs.get(case.job)}")
        return row
    target = candidates[int(rng.integers(len(candidates)))]
    row["file"] = str(target.relative_to(folder))
    row["damage"] = damage(target, rng)
    aliases = {**refs.aliases(), str(folder): f"<{case.job}>"}
    what = case.job if case.consumer == "rerun" else case.consumer
    out = folder if case.consumer == "rerun" else root / "corrupt" / f"{number}-{case.consumer}"
    aliases[str(out)] = f"<{what}>"
    inputs = {**{n: refs.get(n) for n in NEEDS[what]}, case.job: folder}
    a = runner.run(job_argv(what, out, inputs, refs.sc), f"corrupt-{case.id}", timeout=1800)
    runner.orphans()
    text = a.log.read_text(errors="replace")
    errors = [x.strip() for x in text.splitlines() if x.strip().startswith("error:")]
    row.update(rc=a.rc, wall_s=round(a.wall_s, 1), last_lines=a.tail())
    if "Traceback" in text:
        raised = [x.strip() for x in text.splitlines() if re.match(r"^\w*(Error|Exception|BadZipFile): ", x.strip())]
        row.update(outcome="traceback", error=(raised or [a.tail(1)])[-1][:300])
    elif a.rc == 0:
        found = compare(refs.get(what), out, {**aliases, **refs.aliases()}) + unreadable(out)
        found, kept_aside = set_aside_only(found, target, folder)
        good = ("repaired" if case.consumer == "rerun" else "correct result") + kept_aside
        row.update(outcome=good if not found else "wrong result", differences=found[:10], passed=not found)
    elif errors:
        named = any(str(target.name) in e or str(target.parent) in e for e in errors)
        row.update(outcome="clear error" if named else "unclear error", error=errors[0][:300], passed=named)
    else:
        row.update(outcome=f"exit {a.rc} without an error line")
    log(f"corrupt {case.id}: {row['file']} {row['damage']}; {case.consumer}: {row['outcome']}")
    return row


# --------------------------------------------------------------------------- main

def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--kills", type=int, default=None, help="hard kills in all, spread evenly over the jobs "
                   "(default: 20 at --scale small, 60 at large); 0: each job run twice uninterrupted")
    p.add_argument("--mode", choices=("kill", "corrupt", "both"), default="both")
    p.add_argument("--seed", type=int, default=0, help="seeds the kill moments, the files damaged and how")
    p.add_argument("--scale", choices=tuple(SCALES), default="small")
    p.add_argument("--jobs", default=",".join(JOBS), help=f"comma list of {', '.join(JOBS)} (the jobs they read "
                   "run as references too)")
    p.add_argument("--out", type=Path, default=None, help="folder for the runs (default: a temporary folder, "
                   "removed when every check passed)")
    p.add_argument("--cases", default=",".join(c.id for c in CASES), help="corrupt mode: comma list of "
                   f"{', '.join(c.id for c in CASES)} (those of the jobs --jobs names run)")
    p.add_argument("--json", type=Path, default=None, help="write the report here")
    args = p.parse_args(argv)
    sc = SCALES[args.scale]
    kills = sc.kills if args.kills is None else args.kills
    jobs = [j.strip() for j in args.jobs.split(",") if j.strip()]
    cases = [c for c in CASES if c.id in args.cases.split(",") and c.job in jobs]
    bad = sorted(set(jobs) - set(JOBS)) + sorted(set(args.cases.split(",")) - {c.id for c in CASES})
    if bad or kills < 0 or not jobs:
        p.error(f"unknown --jobs or --cases: {', '.join(bad)}; jobs: {', '.join(JOBS)}; cases: "
                f"{', '.join(c.id for c in CASES)}" if bad else "give --kills >= 0 and at least one job")
    root = args.out or Path(tempfile.mkdtemp(prefix="excavrl-chaos-"))
    if root.exists() and any(root.iterdir()):
        p.error(f"--out {root} is not empty: give a new or empty folder")
    root.mkdir(parents=True, exist_ok=True)
    root = root.resolve()
    runner = Runner(root / "logs")
    t0 = time.perf_counter()

    def log(msg: str) -> None:
        print(f"[{time.perf_counter() - t0:6.0f} s] {msg}", flush=True)

    refs = References(root, runner, sc, log)
    report = {"scale": args.scale, "seed": args.seed, "mode": args.mode, "settings": sc.__dict__,
              "ignored_fields": IGNORED, "kill": [], "corrupt": []}
    if args.mode in ("kill", "both"):
        rng = np.random.default_rng([args.seed, 0])  # the kill moments
        share = [kills // len(jobs) + (i < kills % len(jobs)) for i in range(len(jobs))]
        for job, k in zip(jobs, share, strict=True):
            report["kill"].append(kill_job(job, k, refs, root, runner, rng, log))
    if args.mode in ("corrupt", "both"):
        rng = np.random.default_rng([args.seed, 1])  # the files and their damage
        for case in cases:
            report["corrupt"].append(corrupt_case(case, refs, root, runner, rng, log))
    report["reference_wall_s"] = {k: round(v, 1) for k, v in refs.walls.items()}
    report["wall_s"] = round(time.perf_counter() - t0, 1)
    report["kill"] = [{**r.__dict__, "passed": r.passed} for r in report["kill"]]
    report["passed"] = all(r["passed"] for r in report["kill"] + report["corrupt"])
    print_tables(report)
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(report, indent=2, default=str) + "\n")
        print(f"wrote {args.json}")
    if report["passed"] and args.out is None:
        shutil.rmtree(root, ignore_errors=True)
    elif not report["passed"]:
        print(f"runs and logs kept in {root}")
    return 0 if report["passed"] else 1


def print_tables(report: dict) -> None:
    if report["kill"]:
        print(f"\n{'job':<16}{'kills':>6}{'reruns':>8}{'chains':>8}  {'identical':<10}{'corrupt':>8}"
              f"{'leftovers':>10}{'orphans':>8}  passed")
        for r in report["kill"]:
            same = "yes" if r["identical"] else "NO"
            print(f"{r['job']:<16}{r['kills']:>6}{r['reruns']:>8}{r['chains']:>8}  {same:<10}"
                  f"{len(r['corrupt']):>8}{len(r['leftovers']):>10}{len(r['orphans']):>8}  "
                  f"{'yes' if r['passed'] else 'NO'}")
            for line in (r["errors"] + r["differences"][:5] + r["corrupt"][:5] + r["orphans"][:3]):
                print(f"    {line}")
    if report["corrupt"]:
        print(f"\n{'damaged file':<32}{'consumer':<16}{'outcome':<50}passed")
        for r in report["corrupt"]:
            print(f"{r['name']:<32}{r['consumer']:<16}{r['outcome']:<50}{'yes' if r['passed'] else 'NO'}")
            detail = r.get("error") or (r.get("last_lines", "") if not r["passed"] else "")
            if detail:
                print(f"    {r.get('file', '')} ({r.get('damage', '')}): {detail[:200]}")
    print(f"\n{'PASSED' if report['passed'] else 'FAILED'} in {report['wall_s']:.0f} s")


if __name__ == "__main__":
    sys.exit(main())
