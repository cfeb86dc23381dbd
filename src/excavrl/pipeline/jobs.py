"""The pipeline's jobs, each picklable so a worker process (local or on Ray) runs it alone:
the encoders' training (`EncoderJob`), offline training (`TrainJob`), online fine-tuning
(`FinetuneJob`) and a filmstrip; and the
episodes of a run (`episodes_of`) and of fine-tuning (`online_collector`) they read.
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import time
from dataclasses import dataclass
from pathlib import Path

from ..data.episodes import DEMO_SOURCES
from ..runtime.files import read_json_record, write_json_atomic
from ..runtime.parallel import torch_threads


def episodes_of(out: Path, seeds: dict, terrain: str, source: str | None = None) -> list:
    """The run's staged episodes of `terrain` whose seeds the config asked for (`seeds[(terrain, source)]`)."""
    from ..data.store import staged_episodes

    sources = DEMO_SOURCES if source is None else (source,)
    return [ep for s in sources for ep in staged_episodes(Path(out) / "data", terrain, s)
            if ep.seed in seeds.get((terrain, s), ())]


@dataclass(frozen=True)
class EncoderJob:
    """The two sequence VAEs on a run's training terrains, picklable: the worker loads the episodes itself."""

    out: str
    seeds: dict  # (terrain, source) -> episode seeds of this config
    terrains: tuple[str, ...]
    dest: str
    config: dict  # EncoderConfig fields
    threads: int  # torch threads (ReproduceConfig.torch_threads)
    progress: bool = False  # a progress bar (off where another stage's bar shares the terminal)


def run_encoder_job(job: EncoderJob) -> str:
    from ..learning import EncoderConfig, train_encoders

    t0 = time.perf_counter()
    eps = [ep for t in job.terrains for ep in episodes_of(Path(job.out), job.seeds, t)]
    # On `torch_threads` like every training: on two threads the float sums come in no fixed
    # order, and two runs of one config gave encoders that differed in the last digits, and a
    # verdict with them (docs/report.md, "The quick preset").
    with torch_threads(job.threads):
        train_encoders(eps, job.dest, EncoderConfig(**job.config), progress=job.progress)
    return f"encoders on {', '.join(job.terrains)}: {time.perf_counter() - t0:.0f} s"


@dataclass(frozen=True)
class TrainJob:
    """One offline training, picklable: the worker loads its episodes and the frozen encoders itself."""

    out: str
    seeds: dict  # (terrain, source) -> episode seeds of this config
    kind: str  # iql | bc (one terrain) | general (IQL on all training terrains)
    terrains: tuple[str, ...]
    dest: str
    seed: int
    settings: dict  # IQLConfig / BCConfig fields
    threads: int  # torch threads (ReproduceConfig.torch_threads)
    encoders: bool = True  # False: s = c (an ablation without the encoders)

    def __str__(self) -> str:
        return f"train {self.kind} on {', '.join(self.terrains)}, seed {self.seed} -> {self.dest}"


def run_train_job(job: TrainJob) -> str:
    from ..learning import BCConfig, IQLConfig, load_encoders, train_bc, train_iql

    t0 = time.perf_counter()
    with torch_threads(job.threads):
        eps = [ep for t in job.terrains for ep in episodes_of(Path(job.out), job.seeds, t)]
        enc = load_encoders(Path(job.out) / "encoders" / "encoders") if job.encoders else None
        if job.kind == "bc":
            train_bc(eps, job.dest, BCConfig(seed=job.seed, **job.settings), encoders=enc)
        else:
            train_iql(eps, job.dest, IQLConfig(seed=job.seed, **job.settings), encoders=enc)
    return f"{job.kind} on {', '.join(job.terrains)}, seed {job.seed}: {time.perf_counter() - t0:.0f} s"


@dataclass(frozen=True)
class FinetuneJob:
    """Online fine-tuning of one offline policy on one terrain, picklable like `TrainJob`."""

    out: str
    seeds: dict
    kind: str  # iql (per terrain) | general
    source: str  # the offline policy's run folder
    terrain: str
    training_terrains: tuple[str, ...]
    held_out: bool
    dest: str
    seed: int
    rounds: int
    threads: int  # torch threads (ReproduceConfig.torch_threads)

    def __str__(self) -> str:
        return f"fine-tune {self.kind} on {self.terrain}, seed {self.seed} -> {self.dest}"


def run_finetune_job(job: FinetuneJob) -> str:
    from ..learning import FinetuneConfig, finetune, load_agent

    t0 = time.perf_counter()
    out, dest = Path(job.out), Path(job.dest)
    done = dest / "done.json"  # a finished job of a stage that was interrupted later is kept
    record = read_json_record(done, keep_aside=False)  # damaged: the job runs again (its folder is cleared)
    if record is not None and record.get("job") == finetune_record(job):
        return f"fine-tuned {job.kind} on {job.terrain}, seed {job.seed}: done before, kept"
    if dest.exists():
        shutil.rmtree(dest)  # a job killed mid-way does not resume (online episodes): start it again
    with torch_threads(job.threads):
        agent, enc, _ = load_agent(job.source)
        offline = ([ep for t in job.training_terrains for ep in episodes_of(out, job.seeds, t)]
                   if job.kind == "general" else episodes_of(out, job.seeds, job.terrain))
        if job.held_out:
            offline = offline + episodes_of(out, job.seeds, job.terrain, "scripted")  # its z_demo comes from these
        finetune(agent, online_collector(job.terrain, job.seed), offline, job.terrain, dest,
                 FinetuneConfig(rounds=job.rounds, seed=job.seed), encoders=enc)
        write_json_atomic(done, {"job": finetune_record(job), "wall_s": time.perf_counter() - t0})
    return f"fine-tuned {job.kind} on {job.terrain}, seed {job.seed}: {time.perf_counter() - t0:.0f} s"


def finetune_record(job: FinetuneJob) -> dict:
    """What a finished fine-tuning depended on, as JSON: paths relative to the run (a moved run
    folder keeps its jobs); its torch threads too (the weights depend on them)."""
    rec = {k: v for k, v in dataclasses.asdict(job).items() if k not in ("out", "seeds")}
    rec.update(source=os.path.relpath(job.source, job.out), dest=os.path.relpath(job.dest, job.out))
    rec["seeds"] = sorted([t, s, sorted(v)] for (t, s), v in job.seeds.items())
    return json.loads(json.dumps(rec))


def filmstrip_job(task: tuple) -> tuple[str, str, str | None]:
    """Render one evaluation trial to a filmstrip PNG: from its recorded states where the
    evaluation kept them, else by simulating it again; (terrain, name, error or None)."""
    import torch

    from ..policies.render import render_episode, render_states
    from .evaluate import load_states
    from .policies import build_policy

    terrain, name, spec, path, seed, states_path = task
    torch.set_num_threads(1)  # one worker per core
    try:
        states = load_states(states_path, (terrain, spec, seed))
        try:
            if states is not None:
                render_states(terrain, states, path, seed, bed_split="evaluation")
                return terrain, name, None
        except ValueError:  # states that do not fit this episode's model: simulate it instead
            pass
        render_episode(terrain, build_policy(spec), path, seed, bed_split="evaluation")
    except RuntimeError as exc:
        return terrain, name, str(exc)
    return terrain, name, None


def online_collector(terrain: str, seed: int, env=None):
    """`collect(policy, n)` for fine-tuning: episodes of the current policy on `terrain` (in `env`
    when given, e.g. one of another `PenetrationConfig`; else the process's env of `terrain`)."""
    from ..data.recording import record_episode
    from ..runtime.parallel import env_for
    from ..runtime.seeds import online_seed_base

    counter = {"i": 0}
    base = online_seed_base(seed)  # disjoint from the data's seeds and the evaluation's (`runtime.seeds`)

    def collect(policy, n: int) -> list:
        out = []
        for _ in range(n):
            out.append(record_episode(env or env_for(terrain), policy, base + counter["i"], source="policy"))
            counter["i"] += 1
        return out

    return collect
