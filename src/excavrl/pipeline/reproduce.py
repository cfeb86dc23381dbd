"""`excavrl reproduce`: the paper in simulation, as stages that resume and re-run only what changed.

Stages, in order (each writes under `<out>/<stage>/`):
    data        demonstrations per training terrain (scripted + simulated teleop) and
                `demo_k` fresh scripted episodes per held-out terrain (its z_demo)
    fixed_action  the best constant action per training terrain, on training beds;
                it runs beside the encoders, on the workers their training leaves
    encoders    the two LSTM VAEs on the training terrains' episodes, then frozen (keyed by
                those episodes only: another held-out terrain does not retrain them)
    policies    BC and IQL per training terrain, and the general IQL policy on all of
                them, for every training seed
    ablations   the config's IQL variants (learning.ablations), for every training seed
    finetune    online IQL from each per-terrain policy (on its terrain) and from the
                general policy (on every terrain, the held-out ones included)
    evaluate    every (terrain, method) cell on the shared evaluation seeds
    filmstrips  one penetration per terrain: vertical downward and the learned policy
    report      results.json, tables, figures, report.md/html (report.write_report)
A stage is skipped when `<out>/stages/<stage>.json` records the hash of its inputs
(its settings and the hashes of the stages it depends on); otherwise its folder is
cleared and it runs again. So an interrupted run resumes where it stopped, changing one
setting re-runs only what depends on it, and outputs of different configs are never
mixed. Inside a stage: the data stage keeps every committed episode, the trainers resume
from their newest checkpoint, a finished fine-tuning job is kept (`done.json`; one killed
mid-way starts again) and the evaluation logs each trial (`evaluate/trials.jsonl`, keyed
by policy weights, z_demo and seed) and runs only the trials it lacks.
"""

from __future__ import annotations

import dataclasses
import json
import multiprocessing
import shutil
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..data.episodes import DEMO_SOURCES
from ..envs import PenetrationConfig
from ..envs.beds import settle_strips, uncached_strips
from ..learning.ablations import get_ablation, z_demo_donor
from ..report.tables import METHODS
from ..runtime.executor import current_executor, record_tasks
from ..runtime.files import move_aside, read_json_record, short_hash, write_json_atomic
from ..runtime.parallel import default_workers, run_tasks
from ..runtime.provenance import CPUShare, TreeMemory, code_version, hardware, versions
from .config import ReproduceConfig
from .jobs import (
    EncoderJob,
    FinetuneJob,
    TrainJob,
    episodes_of,
    filmstrip_job,
    run_encoder_job,
    run_finetune_job,
    run_train_job,
)

# The evaluation starts this many trials of every cell before the rest of any cell, so a
# run summarized while it evaluates (`summarize_evaluation`) has every cell measured.
FIRST_TRIALS = 3


def _hash(payload) -> str:
    return short_hash(json.dumps(payload, sort_keys=True, default=str))


@dataclass
class Pipeline:
    cfg: ReproduceConfig
    out: Path
    workers: int = field(default_factory=default_workers)
    log: callable = print
    wall: dict = field(default_factory=dict)  # this run's totals (the stages' own times are in `records`)
    hashes: dict = field(default_factory=dict)
    records: dict = field(default_factory=dict)  # per stage: its record (wall_s, cpu_share, resumed, peak_rss_MB)
    skipped: set = field(default_factory=set)  # stages already done by an earlier run (their record is its)
    # False: a stage computed by another code version (runtime.provenance.code_version) is
    # computed again. True: it is kept, and the report flags it.
    reuse_other_code: bool = False

    def __post_init__(self) -> None:
        # Absolute: the jobs name their folders by path, and a Ray worker's working directory is not ours.
        self.out = Path(self.out).resolve()

    # --------------------------------------------------------------- what the methods need
    def wants(self, *methods: str) -> bool:
        """Whether the config evaluates any of `methods` (what decides which work a stage does)."""
        return any(m in self.cfg.methods for m in methods)

    def policy_kinds(self) -> tuple[str, ...]:
        """The offline policies to train: those the evaluated methods use (fine-tuned ones start from them)."""
        users = {"general": ("general", "general_finetuned"), "iql": ("iql", "iql_finetuned"), "bc": ("bc",)}
        return tuple(kind for kind, methods in users.items() if self.wants(*methods))

    # --------------------------------------------------------------- stage bookkeeping
    def _stage(self, name: str, key: dict, fn, folder_key: dict | None = None, intact: tuple[str, ...] = ()) -> dict:
        """Run `fn(folder)` unless the stage's recorded hash matches; returns its record.

        The stage folder is cleared first when it holds outputs of other inputs
        (`folder_key`, default all of `key`): never a mix of two configs. `intact`: the
        outputs (in the stage folder; JSON files or checkpoint folders) later stages read:
        one missing or damaged is kept aside and the stage runs again (resuming its work).
        """
        code = code_version()
        # The code is an input too, unless the user keeps other code's results on purpose.
        pinned = {} if self.reuse_other_code else {"code": code["source_hash"]}
        h = _hash({"stage": name, **key, **pinned})
        fh = h if folder_key is None else _hash({"stage": name, **folder_key, **pinned})
        self.hashes[name] = h
        marker = self.out / "stages" / f"{name}.json"
        folder = self.out / name
        record = read_json_record(marker)  # a damaged marker is kept aside: the stage runs again
        if record is not None:
            theirs = (record.get("code") or {}).get("source_hash")
            if self.reuse_other_code and record.get("hash") == _hash({"stage": name, **key, "code": theirs}):
                # These inputs, computed by the code the record names: kept under that record's
                # hash, which the later stages' keys then carry (so they can be kept too).
                h = self.hashes[name] = record["hash"]
            if record.get("hash") != h:
                self.log(f"stage {name}: its inputs changed, running it again")
            elif damaged := self._damaged_outputs(folder, intact):
                self.log(f"stage {name}: {'; '.join(damaged)}: running it again")
            else:
                other = "" if theirs == code["source_hash"] else f", computed by other code ({theirs or 'unrecorded'})"
                self.log(f"stage {name}: up to date (inputs {h}{other}), skipped")
                self.records[name] = record
                self.skipped.add(name)
                return record
            marker.unlink()
        if folder.exists() and (folder / ".inputs").exists() and (folder / ".inputs").read_text() != fh:
            shutil.rmtree(folder)  # outputs of other settings: never mix them with these
        # Its own outputs from an interrupted run are kept (checkpoints, finished jobs, logged
        # trials): then wall_s is this run's time only, and the record says so.
        resumed = folder.exists() and any(p.name != ".inputs" for p in folder.iterdir())
        folder.mkdir(parents=True, exist_ok=True)
        (folder / ".inputs").write_text(fh)
        self.log(f"stage {name}: {'resuming' if resumed else 'running'}")
        t0, share, memory = time.perf_counter(), CPUShare(), TreeMemory()
        try:
            with record_tasks() as maps:
                outputs = fn(folder)
        finally:
            peak_mb = memory.stop()
        # Each map's tasks with their wall and CPU seconds: what the cost model (pipeline.plan) reads.
        record = {"hash": h, "wall_s": time.perf_counter() - t0, "cpu_share": share.result(), "resumed": resumed,
                  "peak_rss_MB": peak_mb, "executor": current_executor().name, "workers": self.workers,
                  "maps": [m.to_dict() for m in maps], "code": code, "outputs": outputs}
        self.records[name] = record
        write_json_atomic(marker, record)
        return record

    @staticmethod
    def _damaged_outputs(folder: Path, intact: tuple[str, ...]) -> list[str]:
        """What is wrong with each of a finished stage's `intact` outputs (damaged ones moved aside)."""
        from ..learning.checkpoint import checkpoint_damage

        found = []
        for rel in intact:
            path = folder / rel
            if not path.exists():
                found.append(f"{path} is missing")
            elif path.suffix == ".json":
                if read_json_record(path) is None:  # warns, and keeps the damaged file aside
                    found.append(f"{path} was damaged")
            elif (damage := checkpoint_damage(path)) is not None:
                found.append(f"{path}: {damage}")
                move_aside(path)
        return found

    # --------------------------------------------------------------- stages
    def data(self) -> dict:
        from ..data.collect import CollectionRequest, collect, copy_recorded, remove_stale

        c = self.cfg
        reqs = [CollectionRequest(t, "scripted", c.scripted_episodes, c.data_seed) for t in c.training_terrains]
        reqs += [CollectionRequest(t, "teleop", c.teleop_episodes, c.data_seed)
                 for t in c.training_terrains if c.teleop_episodes]
        reqs += [CollectionRequest(t, "scripted", c.demo_k, c.data_seed) for t in c.held_out_terrains]
        key = {"requests": [dataclasses.asdict(r) for r in reqs],
               "sim": _sim_key(c.training_terrains + c.held_out_terrains), "demonstrators": _demonstrator_versions()}
        self._seeds = {(r.terrain, r.source): set(r.seeds()) for r in reqs}
        # What the encoders and the offline policies learn from: the training terrains'
        # episodes only. Another held-out terrain re-runs fine-tuning and evaluation, not them.
        self.hashes["training_data"] = _hash({"requests": [dataclasses.asdict(r) for r in reqs
                                                           if r.terrain in c.training_terrains],
                                              "sim": _sim_key(c.training_terrains),
                                              "demonstrators": key["demonstrators"]})
        # More or fewer episodes keep the ones collected (episodes are selected by seed);
        # another demonstrator version or other physics re-collects only the (terrain,
        # source) pairs it concerns; other seeds clear the folder.
        def run(folder: Path) -> dict:
            removed = remove_stale(reqs, folder)
            if removed:
                self.log(f"stage data: re-collecting {', '.join(removed)} (other demonstrator or physics)")
            copied = None
            if c.demonstrations_from and not Path(c.demonstrations_from).is_dir():
                self.log(f"stage data: {c.demonstrations_from} (demonstrations_from) is not a folder here; "
                         "simulating every episode")
            elif c.demonstrations_from:
                copied = copy_recorded(reqs, c.demonstrations_from, folder)
                self.log(f"stage data: {copied['copied']} episodes copied from {c.demonstrations_from}"
                         + (f" ({copied['not_copied']} there not usable: {copied['why']})" if copied["not_copied"]
                            else ""))
            return {"collect": _jsonable(collect(reqs, folder, self.workers)), "re_collected": removed,
                    "copied": copied}

        return self._stage("data", key, run, folder_key={"data_seed": c.data_seed})

    def episodes(self, terrain: str, source: str | None = None) -> list:
        """This config's episodes of `terrain` (its seeds only), scripted and teleop unless `source`."""
        return episodes_of(self.out, self._seeds, terrain, source)

    def encoders(self, beside: bool = False) -> dict:
        """The encoders stage; `beside`: another stage runs meanwhile (`_encoders_beside_fixed_action`),
        so the training runs in a worker process of its own, without a progress bar."""
        from ..learning import EncoderConfig

        c = self.cfg
        cfg = EncoderConfig(steps=c.encoder_steps, max_demos=c.demo_k, z_demo_dim=c.z_demo_dim,
                            demo_decoder=c.demo_decoder, kl_warmup_steps=max(1, c.encoder_steps // 4),
                            checkpoint_every=0, log_every=max(1, c.encoder_steps // 20))
        key = {"training_data": self.hashes["training_data"], "encoder": dataclasses.asdict(cfg)}

        def run(folder: Path) -> dict:
            job = EncoderJob(str(self.out), self._seeds, tuple(c.training_terrains), str(folder),
                             dataclasses.asdict(cfg), c.torch_threads, progress=not beside)
            if beside:  # one task in a process of its own: the driver's thread only waits for it
                current_executor().map(run_encoder_job, [job], lambda i, value: None, workers=1,
                                       cpus=c.torch_threads, start_method="forkserver", fresh_process=True,
                                       description="encoders")
            else:
                run_encoder_job(job)
            return {"path": str(folder / "encoders")}

        return self._stage("encoders", key, run, intact=("encoders", "diagnostics.json"))

    def _encoders_beside_fixed_action(self) -> None:
        """The encoders stage and the fixed-action search at once: both need only the data, and
        the encoders train on `torch_threads` cores (one by default) for most of a quarter hour
        of the paper preset, while the search (135 episodes) would otherwise wait for them or
        leave them a core idle. The search gets the workers the encoders leave; with none to
        spare, the two run one after the other. Their results do not depend on it."""
        spare = self.workers - self.cfg.torch_threads
        if spare < 1:
            self.fixed_action()
            self.encoders()
            return
        with ThreadPoolExecutor(1, thread_name_prefix="excavrl-encoders") as pool:
            encoders = pool.submit(self.encoders, True)
            try:
                self.fixed_action(workers=spare)
            finally:
                encoders.result()  # its error first: the search's (if any) follows once it is done

    def policy_dir(self, kind: str, terrain: str | None, seed: int) -> Path:
        stage = "finetune" if kind.endswith("_finetuned") else "policies"
        return self.out / stage / kind / (terrain or "all") / f"seed{seed}"

    def train_settings(self) -> dict[str, dict]:
        """The training-loop settings of each policy kind ("iql" also serves the general policy)."""
        c = self.cfg
        return {algo: {"steps": n, "log_every": max(1, n // 50), "checkpoint_every": max(1, n // 4)}
                for algo, n in (("iql", c.iql_steps), ("bc", c.bc_steps))}

    def train_task(self, kind: str, terrain: str | None, seed: int) -> TrainJob:
        """The job training policy `kind` ("iql", "bc", "general", or an ablation's name) on `terrain`
        (None: all training terrains)."""
        c = self.cfg
        if kind in c.ablations:
            a = get_ablation(kind)
            return TrainJob(str(self.out), self._seeds, "iql", c.training_terrains if terrain is None else (terrain,),
                             str(self._ablation_dir(kind, terrain, seed)), seed,
                             {**self.train_settings()["iql"], **a.iql}, c.torch_threads, a.encoders)
        settings = self.train_settings()["bc" if kind == "bc" else "iql"]
        return TrainJob(str(self.out), self._seeds, kind, c.training_terrains if terrain is None else (terrain,),
                         str(self.policy_dir(kind, terrain, seed)), seed, settings, c.torch_threads)

    def _ablation_dir(self, name: str, terrain: str | None, seed: int) -> Path:
        return self.out / "ablations" / name / (terrain or "all") / f"seed{seed}"

    def ablations(self) -> dict:
        """Train every ablation of the config (learning.ablations) for every training seed."""
        c = self.cfg
        key = {"encoders": self.hashes["encoders"], **self.train_settings(), "seeds": c.train_seeds,
               "terrains": c.training_terrains, "torch_threads": c.torch_threads,
               "ablations": {n: dataclasses.asdict(get_ablation(n)) for n in c.ablations}}

        def run(folder: Path) -> dict:
            jobs = []
            for name in (n for n in c.ablations if get_ablation(n).trains):
                terrains = [None] if get_ablation(name).kind == "general" else list(c.training_terrains)
                jobs += [(name, t, seed) for seed in c.train_seeds for t in terrains]
            run_tasks(run_train_job, [self.train_task(*j) for j in jobs], self.job_workers(),
                      "ablations (IQL variants)", on_result=lambda m: self.log(f"  {m}"),
                      start_method="forkserver", cpus=c.torch_threads)
            return {}

        return self._stage("ablations", key, run)

    def job_workers(self) -> int:
        """How many training or fine-tuning jobs run at once: the workers' CPUs, `torch_threads` to a job."""
        return max(1, self.workers // self.cfg.torch_threads)

    def finetune_task(self, kind: str, terrain: str, seed: int) -> FinetuneJob:
        """The job fine-tuning policy `kind` ("iql": terrain's own, "general") online on `terrain`."""
        c = self.cfg
        source = self.policy_dir(kind, None if kind == "general" else terrain, seed)
        return FinetuneJob(str(self.out), self._seeds, kind, str(source), terrain, c.training_terrains,
                            terrain in c.held_out_terrains, str(self.policy_dir(f"{kind}_finetuned", terrain, seed)),
                            seed, c.finetune_rounds, c.torch_threads)

    def policies(self) -> dict:
        c = self.cfg
        kinds = self.policy_kinds()
        key = {"encoders": self.hashes["encoders"], **self.train_settings(), "seeds": c.train_seeds,
               "terrains": c.training_terrains, "torch_threads": c.torch_threads, "kinds": kinds}

        def run(folder: Path) -> dict:
            jobs = []  # IQL first: the longest jobs start first, so the pool's tail is short
            for seed in c.train_seeds:
                jobs += [("general", None, seed)] if "general" in kinds else []
                jobs += [("iql", t, seed) for t in c.training_terrains if "iql" in kinds]
            jobs += [("bc", t, seed) for seed in c.train_seeds for t in c.training_terrains if "bc" in kinds]
            tasks = [self.train_task(kind, t, seed) for kind, t, seed in jobs]
            run_tasks(run_train_job, tasks, self.job_workers(), "policies (BC, IQL, general IQL)",
                      on_result=lambda m: self.log(f"  {m}"), start_method="forkserver", cpus=c.torch_threads)
            return {}

        return self._stage("policies", key, run)

    def finetune(self) -> dict:
        c = self.cfg
        # The held-out terrains' demos too (policies depend on the training data only).
        kinds = [k for k in ("general", "iql") if self.wants(f"{k}_finetuned")]
        key = {"policies": self.hashes["policies"], "data": self.hashes["data"], "rounds": c.finetune_rounds,
               "torch_threads": c.torch_threads, "kinds": kinds}

        def run(folder: Path) -> dict:
            jobs = []  # held-out terrains first: their episodes are the slowest to simulate
            for seed in c.train_seeds:
                jobs += [("general", t, seed) for t in c.held_out_terrains + c.training_terrains if "general" in kinds]
                jobs += [("iql", t, seed) for t in c.training_terrains if "iql" in kinds]
            tasks = [self.finetune_task(kind, terrain, seed) for kind, terrain, seed in jobs]
            run_tasks(run_finetune_job, tasks, self.job_workers(), "fine-tuning (online IQL)",
                      on_result=lambda m: self.log(f"  {m}"), start_method="forkserver", cpus=c.torch_threads)
            return {}

        return self._stage("finetune", key, run)

    def fixed_action(self, workers: int | None = None) -> dict:
        """The best constant action per training terrain, searched on training beds (the baseline of claim 0),
        on `workers` (default the run's)."""
        from .fixed_action import search

        c = self.cfg
        workers = self.workers if workers is None else workers
        wanted = self.wants("fixed_action")
        key = {"terrains": list(c.training_terrains), "levels": c.fixed_action_levels,
               "episodes": c.fixed_action_episodes, "sim": _sim_key(c.training_terrains), "wanted": wanted}

        def run(folder: Path) -> dict:
            if not wanted:
                return {"search": {}}
            return {"search": search(list(c.training_terrains), c.fixed_action_levels, c.fixed_action_episodes,
                                     workers, folder / "episodes.jsonl")}

        return self._stage("fixed_action", key, run)

    def _encoders(self):
        """The frozen encoders of the encoders stage, loaded once per run (it runs before every user)."""
        if getattr(self, "_frozen", None) is None:
            from ..learning import load_encoders

            self._frozen = load_encoders(self.out / "encoders" / "encoders")
        return self._frozen

    def z_demo(self, terrain: str) -> list[float]:
        """z_demo of a terrain from `demo_k` of its scripted demos (the test-time protocol: `learning.z_demo_for`)."""
        from ..learning import z_demo_for

        demos = self.episodes(terrain, "scripted")[: self.cfg.demo_k]
        return [float(v) for v in z_demo_for(self._encoders(), {}, terrain, demos)]

    def _z_demo_points(self):
        """z_demo of every scripted demo (K = 1), held-out terrains included, and the probes' accuracies
        (one demo; products of K, as the policy sees z_demo)."""
        from ..learning.diagnostics import z_demo_table

        enc = self._encoders()
        c = self.cfg
        demos = [ep for t in c.training_terrains + c.held_out_terrains for ep in self.episodes(t, "scripted")]
        z1, t1, _, _ = z_demo_table(enc, demos, c.demo_k, 1, np.random.default_rng(0))
        diag = json.loads((self.out / "encoders" / "diagnostics.json").read_text())
        probe = (diag.get("linear_probe") or {}).get("test_accuracy")
        products = diag.get("linear_probe_products") or {}
        return np.asarray(z1).tolist(), [str(t) for t in t1], probe, products.get("test_accuracy"), products.get("k")

    def evaluate(self) -> dict:
        from .evaluate import eval_seeds, evaluate_cells, states_file
        from .policies import checkpoint_spec

        c = self.cfg
        key = {"finetune": self.hashes["finetune"], "fixed_action": self.hashes["fixed_action"],
               "ablations": self.hashes["ablations"], "trials": c.eval_trials, "methods": c.methods}
        best = self.records["fixed_action"]["outputs"]["search"]

        def run(folder: Path) -> dict:
            z_demos: dict = {}  # per terrain (each costs the encoders a pass over its demos)

            def z(terrain: str) -> list[float]:
                if terrain not in z_demos:
                    z_demos[terrain] = self.z_demo(terrain)
                return z_demos[terrain]

            def spec(terrain: str, method: str, s: int | None) -> dict:
                if method == "vertical_downward":
                    return {"kind": "baseline", "name": "vertical_downward"}
                if method == "fixed_action":
                    return {"kind": "fixed", "action": best[terrain]["best"]["action"]}
                if method.startswith("demos_"):
                    return {"kind": "demonstrator", "name": method.removeprefix("demos_")}
                if method not in c.ablations:
                    return checkpoint_spec(self.policy_dir(method, None if method == "general" else terrain, s),
                                           z(terrain))
                a = get_ablation(method)
                if a.trains:
                    return checkpoint_spec(self._ablation_dir(method, terrain if a.kind == "iql" else None, s),
                                           z(terrain) if a.encoders else None)
                # The full policy's weights, with another z_demo.
                other = ([0.0] * len(z(terrain)) if a.z_demo == "zero"
                         else z(z_demo_donor(terrain, c.training_terrains)))
                return checkpoint_spec(self.policy_dir(a.kind, terrain if a.kind == "iql" else None, s), other)

            # (terrain, method, train seed) -> (terrain, policy spec, train seed)
            runs = {cell: (cell[0], spec(*cell), cell[2]) for cell in self.evaluated_cells()}
            seeds = eval_seeds(c.eval_trials)
            # The trials the filmstrips show record their states: the pictures cost no second simulation.
            films = [k for k in self._filmstrip_cells() if k in runs]
            states = {k: states_file(folder / "states", k[0], k[1], (k[0], runs[k][1], seeds[0])) for k in films}
            trials = evaluate_cells(runs, seeds, self.workers, "evaluate (every cell)",
                                    log=folder / "trials.jsonl", first=FIRST_TRIALS, states=states)
            cells: dict = {terrain: {} for terrain in c.training_terrains + c.held_out_terrains}
            for (terrain, method, _), tr in trials.items():  # seeds of one method in order: seed 0's trials first
                cells[terrain].setdefault(method, []).extend(tr)
            order = [*METHODS, *c.ablations]
            cells = {t: dict(sorted(row.items(), key=lambda kv: order.index(kv[0]))) for t, row in cells.items()}
            write_json_atomic(folder / "cells.json", cells)
            return {"cells": str(folder / "cells.json"),
                    "filmstrips": [[k[0], k[1], runs[k][1], str(states[k])] for k in films]}

        return self._stage("evaluate", key, run, intact=("cells.json",))

    def evaluated_cells(self) -> list[tuple[str, str, int | None]]:
        """Every cell the evaluate stage runs, (terrain, method or ablation, train seed; None for a
        baseline or demonstrator), in the order it submits them."""
        c = self.cfg
        cells = []
        for terrain in c.training_terrains + c.held_out_terrains:
            training = terrain in c.training_terrains
            if self.wants("vertical_downward"):
                cells.append((terrain, "vertical_downward", None))
            # The demonstrators run on the evaluation seeds too, so every comparison with
            # them is paired: on a particle terrain the bed and contact point move a
            # demonstrator's mean return by more than the methods differ (docs/data.md).
            if training:
                baselines = ["fixed_action"] + [f"demos_{s}" for s in (DEMO_SOURCES if c.teleop_episodes
                                                                       else ("scripted",))]
                cells += [(terrain, m, None) for m in baselines if self.wants(m)]
            methods = (["bc", "iql", "iql_finetuned"] if training else []) + ["general", "general_finetuned"]
            methods += [n for n in c.ablations if training or get_ablation(n).kind != "iql"]
            cells += [(terrain, m, s) for m in methods if self.wants(m) or m in c.ablations for s in c.train_seeds]
        return cells

    def _filmstrip_cells(self) -> list[tuple[str, str, int | None]]:
        """The cells the filmstrips show, (terrain, method, train seed): on every terrain the
        plunge and the row's learned policy (the first of these the config evaluates there),
        each in its first evaluation trial."""
        c = self.cfg
        if not c.filmstrips:
            return []
        cells = []
        for terrain in c.training_terrains + c.held_out_terrains:
            cells.append((terrain, "vertical_downward", None))
            own = ("iql", "iql_finetuned") if terrain in c.training_terrains else ()
            learned = next((m for m in (*own, "general_finetuned", "general") if self.wants(m)), None)
            if learned is not None:
                cells.append((terrain, learned, c.train_seeds[0]))
        return cells

    def filmstrips(self) -> dict:
        from .evaluate import eval_seeds

        c = self.cfg
        key = {"finetune": self.hashes["finetune"], "evaluate": self.hashes["evaluate"], "enabled": c.filmstrips,
               "methods": c.methods}

        def run(folder: Path) -> dict:
            strips: dict = {}
            if not c.filmstrips:
                return {"filmstrips": strips}
            seed = eval_seeds(1)[0]
            # The cells the evaluation recorded: their policy specs and where their states are.
            recorded = self.records["evaluate"]["outputs"].get("filmstrips", [])
            tasks = [(terrain, name, spec, str(folder / f"{terrain}_{name}.png"), seed, states)
                     for terrain, name, spec, states in recorded]
            # Each job renders its strip from the trial's recorded states, or (none recorded)
            # simulates that trial again (policies.render).
            done = run_tasks(filmstrip_job, tasks, self.workers, "filmstrips", start_method="forkserver")
            errors = [err for _, _, err in done if err]
            if errors:  # no OpenGL here: the report notes the missing pictures
                self.log(f"  no filmstrips: {errors[0]}")
                return {"filmstrips": {}, "error": errors[0]}
            for (terrain, name, _, path, _, _), _ in zip(tasks, done, strict=True):
                strips.setdefault(terrain, {})[name] = str(Path(path).relative_to(self.out))
            return {"filmstrips": strips}

        return self._stage("filmstrips", key, run)

    def report(self, films: dict) -> dict:
        from ..report.report import write_report

        c = self.cfg
        cells = json.loads((self.out / "evaluate" / "cells.json").read_text())
        curves = {}
        for stage in ("encoders", "policies", "finetune"):
            for csv in sorted((self.out / stage).rglob("curves.csv")):
                curves[str(csv.parent.relative_to(self.out))] = str(csv.relative_to(self.out))
        z_points, z_terrains, probe, products_probe, products_k = self._z_demo_points()
        beds = PenetrationConfig()
        results = {
            "preset": c.preset, "config": c.to_dict(), "versions": versions(), "hardware": hardware(),
            "terrains": {"training": list(c.training_terrains), "held_out": list(c.held_out_terrains)},
            "methods": [*c.methods, *c.ablations],
            "cells": {t: {m: {"n": len(tr), "trials": tr} for m, tr in row.items()} for t, row in cells.items()},
            "training_curves": curves,
            "z_demo": {"points": z_points, "terrains": z_terrains, "probe_accuracy": probe,
                       "products_probe_accuracy": products_probe, "products_k": products_k} if z_points else None,
            "filmstrips": films.get("filmstrips", {}),
            # From the stages' records, so a rerun that skips stages still reports theirs (older
            # records lack some keys: no peak memory then, "not measured").
            "wall_time_s": {**{n: r.get("wall_s", 0.0) for n, r in self.records.items()}, **self.wall},
            "cpu_share_by_stage": {n: r.get("cpu_share") for n, r in self.records.items()},
            "resumed_stages": sorted(n for n, r in self.records.items() if r.get("resumed")),
            "skipped_stages": sorted(self.skipped),
            "peak_rss_MB": None if any(r.get("peak_rss_MB") is None for r in self.records.values())
            else max((r["peak_rss_MB"] for r in self.records.values()), default=None),
            "stage_hashes": dict(self.hashes),
            # The code version each stage's numbers came from (None: recorded before versions were kept).
            "stage_code": {n: r.get("code") for n, r in self.records.items()},
            # Which beds each use drew from (envs.PenetrationConfig.bed_range): evaluation never
            # runs on a bed that made demonstrations, fine-tuning episodes or the fixed-action search.
            "beds": {"demonstrations": "training", "fixed_action_search": "training", "finetuning": "training",
                     "evaluation": "evaluation",
                     "per_split": {"training": beds.training_beds, "evaluation": beds.evaluation_beds}},
        }
        write_json_atomic(self.out / "results.json", results)
        return write_report(self.out, progress=lambda m: self.log(f"  report: {m}"))

    def run(self) -> dict:
        self._refuse_another_preset()
        self.out.mkdir(parents=True, exist_ok=True)
        write_json_atomic(self.out / "config.json", {"config": self.cfg.to_dict(), "versions": versions(),
                                                     "hardware": hardware()})
        t0 = time.perf_counter()
        self.data()
        beds = self._settle_evaluation_beds_meanwhile()
        self._encoders_beside_fixed_action()
        self.policies()
        self.ablations()
        self.finetune()
        if beds is not None:
            beds.join()
            if beds.exitcode:
                self.log(f"settling the evaluation beds in the background failed (exit code {beds.exitcode}); "
                         "the evaluate stage settles them itself")
        self.evaluate()
        films = self.filmstrips()["outputs"]
        self.wall["total_before_report"] = time.perf_counter() - t0
        t_report = time.perf_counter()
        rep = self.report(films)
        self.wall["total"] = time.perf_counter() - t0
        # The report's time, for the cost model (pipeline.plan): it runs in the driver, after every stage.
        write_json_atomic(self.out / "stages" / "report.json",
                          {"wall_s": time.perf_counter() - t_report, "workers": self.workers, "resumed": False,
                           "maps": []})
        return rep

    def _settle_evaluation_beds_meanwhile(self) -> multiprocessing.Process | None:
        """Start settling the uncached evaluation bed strips in a background process: it runs
        beside the encoders and the fixed-action search until the policies train, and the
        evaluate stage would otherwise settle them first (51 s of the quick preset's
        evaluation). Only on the local executor, whose workers share this machine's bed cache."""
        from .evaluate import eval_seeds

        c = self.cfg
        if self.workers < 2 or current_executor().name != "local":
            return None
        terrains = c.training_terrains + c.held_out_terrains
        todo = uncached_strips([(t, s) for t in terrains for s in eval_seeds(c.eval_trials)], "evaluation")
        if not todo:
            return None
        proc = multiprocessing.get_context("forkserver").Process(target=settle_strips, args=(todo,), daemon=True)
        proc.start()
        self.log(f"settling {len(todo)} evaluation bed strip(s) in the background")
        return proc

    def _refuse_another_preset(self) -> None:
        """Refuse a run folder of another preset rather than clear its stages: a mistyped --out
        would otherwise lose hours of the paper preset's work. The same preset with changed
        settings resumes (the stages whose inputs still match are kept)."""
        path = self.out / "config.json"
        if not path.exists():
            return
        try:
            held = json.loads(path.read_text())["config"]["preset"]
        except (OSError, ValueError, KeyError, TypeError):
            raise ValueError(f"{path} is not a reproduction's config.json, so {self.out} may hold something else: "
                             f"give --out a new or empty folder.") from None
        if held != self.cfg.preset:
            raise ValueError(f"{self.out} holds a run of the {held!r} preset; running {self.cfg.preset!r} there "
                             f"would clear its stages. Give --out a new folder (or delete {self.out} to start "
                             f"over).")


def summarize_evaluation(out: str | Path) -> dict:
    """Cell statistics of the trials `<out>/evaluate/trials.jsonl` holds so far: of a run still
    evaluating, or one cut short. Runs nothing.

    A logged trial is placed by its key (terrain, policy spec, seed): a checkpoint's method
    and training seed come from its folder in the run (`policies/<method>/<terrain>/seed<S>`,
    `finetune/...`). Only the config's evaluation seeds count, and a checkpoint's trials only
    while they are of its current weights (a retrained policy's older trials are left out).
    Returns {"preset", "trials", "trials_expected", "cells": {terrain: {method: cell stats}}}.
    """
    from ..report.stats import cell_stats
    from ..runtime.episode_log import read_log
    from .evaluate import eval_seeds
    from .policies import checkpoint_spec

    out = Path(out).resolve()
    try:
        cfg = ReproduceConfig(**json.loads((out / "config.json").read_text())["config"])
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise ValueError(f"{out} holds no reproduction's config.json ({exc}): give --out the folder of a run "
                         "started by `excavrl reproduce`.") from None
    seeds = set(eval_seeds(cfg.eval_trials))
    weights: dict[str, str | None] = {}

    def current(path: str) -> str | None:
        if path not in weights:
            try:
                weights[path] = checkpoint_spec(path, None)["weights"]
            except (OSError, ValueError):
                weights[path] = None  # not trained (yet), or removed
        return weights[path]

    cells: dict = {}
    rows = read_log(out / "evaluate" / "trials.jsonl")
    for key, row in rows.items():
        terrain, spec, seed = json.loads(key)
        if seed not in seeds:
            continue
        train_seed = None
        if spec["kind"] == "baseline":
            method = spec["name"]
        elif spec["kind"] == "demonstrator":
            method = f"demos_{spec['name']}"
        else:
            try:
                parts = Path(spec["path"]).resolve().relative_to(out).parts
            except ValueError:
                continue  # a checkpoint of another run
            if len(parts) != 4 or parts[0] not in ("policies", "finetune") or not parts[3].startswith("seed"):
                continue
            if current(spec["path"]) != spec.get("weights"):
                continue
            method, train_seed = parts[1], int(parts[3].removeprefix("seed"))
        trial = {k: v for k, v in row.items() if k != "task_key"}
        cells.setdefault(terrain, {}).setdefault(method, []).append({**trial, "train_seed": train_seed})
    expected = cfg.eval_trials * len(Pipeline(cfg, out).evaluated_cells())
    ordered = {t: {m: cell_stats(sorted(tr, key=lambda t: (t["train_seed"] or 0, t["seed"])))
                   for m, tr in sorted(row.items(), key=lambda kv: METHODS.index(kv[0])
                                       if kv[0] in METHODS else len(METHODS))}
               for t, row in cells.items()}
    return {"preset": cfg.preset, "out": str(out), "trials": sum(c["n"] for r in ordered.values()
                                                                for c in r.values()),
            "trials_expected": expected, "cells": ordered}


def _sim_key(terrains: tuple[str, ...]) -> dict:
    from ..envs.config import physics_payload

    return {t: physics_payload(t) for t in terrains}


def _demonstrator_versions() -> dict:
    from ..data.collect import make_source_policy

    return {src: make_source_policy(src).version for src in DEMO_SOURCES}


def _jsonable(obj):
    return json.loads(json.dumps(obj, default=str))
