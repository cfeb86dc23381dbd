"""Training loops (encoders, IQL, BC), online fine-tuning, and the policy wrapper for the env.

Every loop checkpoints periodically under `<out_dir>/checkpoints/step_<N>/` (every
`checkpoint_every` updates of its config; the cadence never changes the weights), resumes
from the newest intact one (same optimiser state, step count and batch RNG, so the
continued run is the run that was killed; a damaged newer one is moved aside,
`checkpoint.resume_checkpoint`), logs `<out_dir>/curves.csv` and plots `<out_dir>/curves.png`,
and stops at the first non-finite loss with `TrainingDiverged`, leaving the last good
checkpoint in place. Configs are written to `<out_dir>/config.json` and a resumed run
must use the same.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from ..data.episodes import ACT_DIM, OBS_DIM, OBS_NAMES, Episode
from ..primitives import PARAMETER_NAMES
from ..runtime.files import read_json_record, short_hash, write_json_atomic
from ..runtime.progress import progress_bar
from . import checkpoint as ckpt
from .bc import BCAgent, BCConfig
from .configs import from_json, to_json, validate
from .curves import CurveLog, plot_curves
from .diagnostics import encoder_diagnostics
from .encoders import (
    ContextEncoders,
    DemoPool,
    EncoderConfig,
    PaddedEpisodes,
    demo_vae_loss,
    trajectory_vae_loss,
)
from .iql import IQLAgent, IQLConfig, dataset_reward_scale
from .normalization import Normalizer
from .transitions import ReplayBuffer, Transitions, augment_observations, observation_names, to_transitions

ACT_NAMES = tuple(PARAMETER_NAMES)
Agent = IQLAgent | BCAgent
_AGENTS: dict[str, tuple[type, type]] = {"iql": (IQLAgent, IQLConfig), "bc": (BCAgent, BCConfig)}


class TrainingDiverged(RuntimeError):
    """A loss became NaN or infinite; the last good checkpoint is kept."""


# --- the loop every trainer shares -------------------------------------------------------------

def run_loop(step_fn: Callable[[bool], dict[str, torch.Tensor]], start: int, stop: int, *, log_every: int,
             checkpoint_every: int, save: Callable[[int], Path], curves: CurveLog, last_good: Path | None,
             progress: bool = False, description: str = "training") -> Path | None:
    """Call `step_fn(stats)` for steps start..stop-1; log, checkpoint, stop on a non-finite loss.

    `save(step)` writes the checkpoint after `step` updates and returns its path. Returns
    the path of the last checkpoint written.
    """
    bar = progress_bar() if progress else None
    task = bar.add_task(description, total=stop, completed=start) if bar else None
    if bar:
        bar.start()
    try:
        for k in range(start, stop):
            done = k + 1
            log = done % log_every == 0 or done == stop
            info = step_fn(log)
            losses = [v for name, v in info.items() if name.endswith("loss")]
            if losses and not bool(torch.isfinite(torch.stack(losses)).all()):
                bad = {name: float(v) for name, v in info.items() if name.endswith("loss")}
                where = f"the last good checkpoint is {last_good}" if last_good else "no checkpoint was written"
                raise TrainingDiverged(
                    f"{description}: a loss is not finite at update {done} ({bad}); training stopped and "
                    f"{where}. Lower the learning rates, look for outliers in the data, or resume from it.")
            if log:
                curves.write(done, {name: float(v) for name, v in info.items()})
            if done == stop or (checkpoint_every and done % checkpoint_every == 0):
                last_good = save(done)
            if bar:
                bar.update(task, completed=done)
    finally:
        if bar:
            bar.stop()
    return last_good


def _write_config(out_dir: Path, config: dict, resume: bool) -> None:
    """config.json beside the results; a resumed run must have been started with the same.

    The checkpoint cadence (`checkpoint_every`) may differ: it changes which checkpoints
    are written, never the weights. config.json keeps the values the run was started with.
    An unreadable config.json (truncated, not JSON) is moved aside to `config.json.corrupt`
    with a CheckpointWarning and written again from this call's config.
    """
    path = out_dir / "config.json"
    config = json.loads(json.dumps(config))  # as JSON holds it (tuples -> lists)
    old = read_json_record(path, warning=ckpt.CheckpointWarning) if resume else None  # damaged: kept aside
    if old is not None:
        mine, theirs = _without_cadence(config), _without_cadence(old)
        if mine != theirs:
            diff = sorted(k for k in set(mine) | set(theirs) if mine.get(k) != theirs.get(k))
            raise ValueError(f"{out_dir}: this run was started with a different configuration (differs in "
                             f"{', '.join(diff)}, see {path}); use a new out_dir or resume=False to start "
                             "over.")
        return
    write_json_atomic(path, config)


def _weights_fingerprint(agent: Agent) -> str:
    """sha256 of an agent's network weights: names the policy a fine-tuning starts from."""
    parts: list[str | bytes] = []
    for name, t in sorted(ckpt.module_tensors(agent.modules()).items()):
        parts += [name, t.numpy().tobytes()]
    return short_hash(*parts)


def _without_cadence(config: dict) -> dict:
    """`config` without the trainers' `checkpoint_every` (what a resume may change)."""
    return {k: {f: x for f, x in v.items() if f != "checkpoint_every"} if isinstance(v, dict) else v
            for k, v in config.items()}


def _clear_run(out_dir: Path) -> None:
    import shutil

    shutil.rmtree(out_dir / "checkpoints", ignore_errors=True)
    ckpt.remove_leftovers(out_dir)


def _episode_summary(episodes: Sequence[Episode]) -> dict:
    """Counts, and a fingerprint of every observation, action and reward (in order)."""
    parts: list[str | bytes] = []
    for ep in episodes:
        parts += [np.ascontiguousarray(a).tobytes() for a in (ep.observations, ep.actions, ep.rewards, ep.terminations)]
        parts.append(f"{ep.terrain}/{ep.source}/{ep.seed}")
    return {"episodes": len(episodes), "transitions": int(sum(ep.length for ep in episodes)),
            "terrains": sorted({ep.terrain for ep in episodes}),
            "sources": sorted({ep.source for ep in episodes}), "fingerprint": short_hash(*parts)}


# --- encoders ---------------------------------------------------------------------------------

def _encoder_tensors(enc: ContextEncoders) -> dict[str, torch.Tensor]:
    return ckpt.module_tensors({"encoders": enc})


def _encoder_meta(enc: ContextEncoders) -> dict:
    return {**enc.config_json(), "fingerprint": enc.fingerprint()}


def encoders_from(tensors: dict[str, torch.Tensor], meta: dict, where: str) -> ContextEncoders:
    """Rebuild frozen encoders from a checkpoint's tensors and its `encoders` meta."""
    if "demo_decoder" not in meta["encoder_config"]:  # its fingerprint covers a config without the field
        raise ckpt.CheckpointError(f"{where}: these encoders were saved by an excavrl that did not record their "
                                   "demo decoder (`EncoderConfig.demo_decoder`); train them again "
                                   "(`excavrl train-encoders`, or rerun `excavrl reproduce`).")
    cfg = from_json(EncoderConfig, meta["encoder_config"])
    enc = ContextEncoders(cfg, Normalizer.from_json(meta["context_norm"]))
    ckpt.load_modules({"encoders": enc}, tensors, where)
    _freeze(enc)
    if "fingerprint" in meta and enc.fingerprint() != meta["fingerprint"]:
        raise ckpt.CheckpointError(f"{where}: the encoder weights do not match their recorded fingerprint "
                                   f"({enc.fingerprint()} vs {meta['fingerprint']}).")
    return enc


def _freeze(enc: ContextEncoders) -> ContextEncoders:
    enc.eval()
    enc.requires_grad_(False)
    return enc


def load_encoders(path: str | Path) -> ContextEncoders:
    """Encoders from `train_encoders`' out_dir (its `encoders/` folder) or any checkpoint holding them."""
    path = Path(path)
    if (path / "encoders" / ckpt.META_FILE).exists():
        path = path / "encoders"
    tensors, meta = ckpt.read_checkpoint(path)
    if "encoders" not in meta:
        raise ckpt.CheckpointError(f"{path}: this checkpoint holds no encoders.")
    return encoders_from(tensors, meta["encoders"], str(path))


def train_encoders(episodes: Sequence[Episode], out_dir: str | Path, cfg: EncoderConfig | None = None,
                   resume: bool = True, progress: bool = False) -> ContextEncoders:
    """Train both sequence VAEs (one step of each per loop step) and freeze them.

    Writes into `out_dir`: config.json, curves.csv/png, checkpoints/step_<N>/ (while
    training), encoders/ (the final frozen pair: model.safetensors + meta.json, the
    folder `load_encoders` and the policy trainers take), diagnostics.json and
    z_demo_pca.png.
    """
    cfg = cfg or EncoderConfig()
    out_dir = Path(out_dir)
    episodes = list(episodes)
    if not episodes:
        raise ValueError("train_encoders: no episodes.")
    norm = Normalizer.fit(np.concatenate([ep.observations for ep in episodes]), OBS_NAMES)
    enc = ContextEncoders(cfg, norm)
    pool = DemoPool(episodes, cfg.demo_sources)
    pool.require(sorted({ep.terrain for ep in episodes}))
    every = PaddedEpisodes.build(episodes, norm)
    demos = PaddedEpisodes.build(pool.episodes, norm)
    enc.demo.set_change_scale(demos)
    optimizers = {"traj": torch.optim.Adam(enc.traj.parameters(), lr=cfg.lr),
                  "demo": torch.optim.Adam(enc.demo.parameters(), lr=cfg.lr)}
    rng = np.random.default_rng(cfg.seed)
    gen = torch.Generator().manual_seed(cfg.seed)
    config = {"encoders": to_json(cfg), "data": _episode_summary(episodes)}
    if not resume:
        _clear_run(out_dir)
    _write_config(out_dir, config, resume)

    def save(step: int) -> Path:
        tensors = _encoder_tensors(enc)
        opt_tensors, opt_json = ckpt.optimizer_state(optimizers)
        tensors.update(opt_tensors)
        tensors["rng.noise"] = gen.get_state()
        meta = {"algo": "encoders", "step": step, "encoders": _encoder_meta(enc), "optimizers": opt_json,
                "rng_batches": rng.bit_generator.state, "config": config}
        return ckpt.save_run_checkpoint(out_dir, step, tensors, meta)

    start, last_good = 0, ckpt.resume_checkpoint(out_dir) if resume else None
    if last_good is not None:
        tensors, meta = ckpt.read_checkpoint(last_good)
        ckpt.load_modules({"encoders": enc}, tensors, str(last_good))
        ckpt.load_optimizers(optimizers, tensors, meta["optimizers"], str(last_good))
        gen.set_state(tensors["rng.noise"])
        rng.bit_generator.state = meta["rng_batches"]
        start = int(meta["step"])
    else:
        last_good = save(0)
    curves = CurveLog(out_dir / "curves.csv", resume_step=start)

    def step_fn(stats: bool) -> dict[str, torch.Tensor]:
        step = step_fn.k
        step_fn.k += 1
        kl_w = cfg.kl_weight_at(step)
        idx = torch.from_numpy(rng.integers(len(episodes), size=cfg.batch_size))
        loss_t, info_t = trajectory_vae_loss(enc.traj, every.select(idx), kl_w, cfg.decode_horizon, gen)
        sets = pool.sample_sets(cfg.batch_size, cfg.max_demos, rng)
        loss_d, info_d = demo_vae_loss(enc.demo, demos, sets, kl_w, gen)
        for name, loss, module in (("traj", loss_t, enc.traj), ("demo", loss_d, enc.demo)):
            optimizers[name].zero_grad()
            loss.backward()
            if cfg.grad_clip:
                torch.nn.utils.clip_grad_norm_(module.parameters(), cfg.grad_clip)
            optimizers[name].step()
        info = {f"traj_{k}": v.detach() for k, v in info_t.items()}
        info.update({f"demo_{k}": v.detach() for k, v in info_d.items()})
        info["kl_weight"] = torch.tensor(kl_w)
        return info

    step_fn.k = start
    enc.train()
    run_loop(step_fn, start, cfg.steps, log_every=cfg.log_every, checkpoint_every=cfg.checkpoint_every,
             save=save, curves=curves, last_good=last_good, progress=progress, description="encoders")
    _freeze(enc)
    ckpt.write_checkpoint(out_dir / "encoders", _encoder_tensors(enc),
                          {"algo": "encoders", "step": cfg.steps, "encoders": _encoder_meta(enc), "config": config})
    plot_curves(out_dir / "curves.csv", out_dir / "curves.png", "encoders")
    write_json_atomic(out_dir / "diagnostics.json",
                      encoder_diagnostics(enc, episodes, out_dir, seed=cfg.seed, k=cfg.max_demos))
    return enc


# --- policy training (IQL and BC) --------------------------------------------------------------

def _z_demo_by_terrain(encoders: ContextEncoders | None, episodes: Sequence[Episode], k: int, seed: int) -> dict:
    """The test-time z_demo of each terrain with demos: the product over a fixed random K of them."""
    if encoders is None:
        return {}
    pool = DemoPool(episodes, encoders.cfg.demo_sources)
    out = {}
    for terrain in sorted(pool.by_terrain):
        rng = np.random.default_rng([seed, *terrain.encode()])  # each terrain's draw independent of the others
        idx = pool.subset(terrain, k, rng)
        demos = [pool.episodes[i] for i in idx]
        out[terrain] = {"z_demo": encoders.z_demo(demos).tolist(), "demo_seeds": [int(d.seed) for d in demos]}
    return out


def _layout(agent: Agent) -> dict:
    return {"algo": agent.algo, "obs_dim": len(agent.obs_names), "obs_names": list(agent.obs_names),
            "act_dim": len(agent.act_names), "act_names": list(agent.act_names)}


def _agent_checkpoint(agent: Agent, encoders: ContextEncoders | None, buffer: ReplayBuffer | None,
                      extra_meta: dict) -> tuple[dict[str, torch.Tensor], dict]:
    tensors = ckpt.module_tensors(agent.modules())
    opt_tensors, opt_json = ckpt.optimizer_state(agent.optimizers())
    tensors.update(opt_tensors)
    if buffer is not None:
        tensors["rng.sampler"] = buffer.generator.get_state()
    if encoders is not None:
        tensors.update(_encoder_tensors(encoders))
    meta = {**_layout(agent), "obs_norm": agent.obs_norm.to_json(), "config": to_json(agent.cfg),
            "agent": agent.state_json(), "optimizers": opt_json,
            "encoders": _encoder_meta(encoders) if encoders is not None else None, **extra_meta}
    return tensors, meta


def load_agent(path: str | Path, expect: dict | None = None) -> tuple[Agent, ContextEncoders | None, dict]:
    """(agent, encoders or None, meta) from a checkpoint folder or a run folder (its newest).

    `expect` holds layout fields (algo, obs_dim, obs_names, act_dim, act_names,
    encoder_fingerprint) the checkpoint must match; a mismatch is a CheckpointError
    naming the field, the value seen and the value expected.
    """
    agent, encoders, meta, _ = _load_agent(path, expect)
    return agent, encoders, meta


def _load_agent(path: str | Path, expect: dict | None) -> tuple[Agent, ContextEncoders | None, dict, dict]:
    tensors, meta = ckpt.read_checkpoint(path)
    where = meta["path"]
    seen = dict(meta)
    seen["encoder_fingerprint"] = meta["encoders"]["fingerprint"] if meta.get("encoders") else None
    if meta.get("algo") not in _AGENTS:
        raise ckpt.CheckpointError(f"{where}: field 'algo' is {meta.get('algo')!r}, expected one of "
                                   f"{', '.join(_AGENTS)}.")
    ckpt.check_layout(seen, {"act_dim": ACT_DIM, "act_names": ACT_NAMES, **(expect or {})}, where)
    agent_cls, cfg_cls = _AGENTS[meta["algo"]]
    agent = agent_cls(meta["obs_names"], meta["act_names"], from_json(cfg_cls, meta["config"]),
                      Normalizer.from_json(meta["obs_norm"]), meta["agent"]["reward_scale"])
    ckpt.load_modules(agent.modules(), tensors, where)
    ckpt.load_optimizers(agent.optimizers(), tensors, meta["optimizers"], where)
    agent.load_state_json(meta["agent"])
    encoders = encoders_from(tensors, meta["encoders"], where) if meta.get("encoders") else None
    if tuple(meta["obs_names"]) != observation_names(encoders):
        raise ckpt.CheckpointError(f"{where}: field 'obs_names' is {tuple(meta['obs_names'])}, expected "
                                   f"{observation_names(encoders)} for the encoders it holds.")
    return agent, encoders, meta, tensors


def _dataset(episodes: Sequence[Episode], encoders: ContextEncoders | None, seed: int) -> Transitions:
    return to_transitions(episodes, augment_observations(episodes, encoders, seed=seed))


def _train_policy(algo: str, episodes: Sequence[Episode], out_dir: str | Path, cfg: IQLConfig | BCConfig,
                  encoders: ContextEncoders | None, resume: bool, progress: bool) -> Agent:
    out_dir = Path(out_dir)
    episodes = list(episodes)
    if not episodes:
        raise ValueError(f"train_{algo}: no episodes.")
    data = _dataset(episodes, encoders, cfg.seed)
    names = observation_names(encoders)
    returns = [ep.episode_return for ep in episodes]
    scale = dataset_reward_scale(episodes, getattr(cfg, "reward_scaling", "none"))  # BC: none
    latents = encoders.z_names if encoders is not None and getattr(cfg, "latent_scaling", "data") == "prior" else ()
    obs_norm = Normalizer.fit(data.obs, names, unscaled=latents)
    act_norm = Normalizer.fit(data.act, ACT_NAMES)
    agent_cls, _ = _AGENTS[algo]
    agent = agent_cls(names, ACT_NAMES, cfg, obs_norm, scale)
    buffer = ReplayBuffer(data, obs_norm, scale, seed=cfg.seed)
    fingerprint = {"transitions": data.fingerprint(), "reward_scale": scale,
                   "encoders": encoders.fingerprint() if encoders is not None else None}
    config = {algo: to_json(cfg), "data": _episode_summary(episodes), "dataset_fingerprint": fingerprint}
    if not resume:
        _clear_run(out_dir)
    _write_config(out_dir, config, resume)
    extra = {"act_norm": act_norm.to_json(), "dataset_fingerprint": fingerprint, "data": _episode_summary(episodes),
             "z_demo_by_terrain": _z_demo_by_terrain(encoders, episodes, encoders.cfg.max_demos if encoders else 0,
                                                     cfg.seed),
             "return_range": [float(min(returns)), float(max(returns))]}

    def save(step: int) -> Path:
        tensors, meta = _agent_checkpoint(agent, encoders, buffer, extra)
        return ckpt.save_run_checkpoint(out_dir, step, tensors, meta)

    last_good = ckpt.resume_checkpoint(out_dir) if resume else None
    start = 0
    if last_good is not None:
        expect = {"algo": algo, "obs_dim": len(names), "obs_names": names,
                  "encoder_fingerprint": fingerprint["encoders"]}
        loaded, _, meta, tensors = _load_agent(last_good, expect)
        if meta["dataset_fingerprint"] != fingerprint:
            raise ckpt.CheckpointError(f"{last_good}: field 'dataset_fingerprint' is {meta['dataset_fingerprint']}, "
                                       f"expected {fingerprint}: resume with the same episodes and encoders.")
        agent = loaded
        buffer.generator.set_state(tensors["rng.sampler"])
        start = agent.step
    else:
        last_good = save(0)
    curves = CurveLog(out_dir / "curves.csv", resume_step=start)
    run_loop(lambda stats: agent.update(buffer.sample(cfg.batch_size), stats), start, cfg.steps,
             log_every=cfg.log_every, checkpoint_every=cfg.checkpoint_every, save=save, curves=curves,
             last_good=last_good, progress=progress, description=algo)
    plot_curves(out_dir / "curves.csv", out_dir / "curves.png", algo)
    return agent


def train_iql(episodes: Sequence[Episode], out_dir: str | Path, cfg: IQLConfig | None = None,
              encoders: ContextEncoders | None = None, resume: bool = True, progress: bool = False) -> IQLAgent:
    """Offline IQL on s = (c_t, z_t, z_demo) (s = c without encoders).

    Writes into `out_dir`: config.json, curves.csv/png and checkpoints/step_<N>/ (the
    newest two; each a complete policy: actor, V, Q, target Q, optimisers, sampler RNG,
    the frozen encoders, normalisation and the per-terrain test-time z_demo).
    """
    return _train_policy("iql", episodes, out_dir, cfg or IQLConfig(), encoders, resume, progress)


def train_bc(episodes: Sequence[Episode], out_dir: str | Path, cfg: BCConfig | None = None,
             encoders: ContextEncoders | None = None, resume: bool = True, progress: bool = False) -> BCAgent:
    """Behavioural cloning on the same inputs as IQL; writes what `train_iql` writes."""
    return _train_policy("bc", episodes, out_dir, cfg or BCConfig(), encoders, resume, progress)


# --- online fine-tuning -------------------------------------------------------------------------

@dataclass(frozen=True)
class FinetuneConfig:
    """Online fine-tuning of an offline IQL agent (the paper: 20 episodes, ~1500 transitions)."""

    rounds: int = 20  # collect-then-train rounds
    episodes_per_round: int = 1  # episodes collected by the current policy each round
    updates_per_transition: float = 1.0  # gradient updates per collected transition (the reference: 1)
    actor_lr: float | None = None  # constant actor LR while fine-tuning (None: IQLConfig.actor_lr)
    explore: bool = True  # sample actions from the Gaussian actor (the reference) instead of its mean
    seed: int = 0  # action noise and z_demo subsets of the new episodes
    log_every: int = 100  # updates between CSV rows

    def __post_init__(self) -> None:
        validate(self, {
            "rounds": (self.rounds >= 1, ">= 1"),
            "episodes_per_round": (self.episodes_per_round >= 1, ">= 1"),
            "updates_per_transition": (self.updates_per_transition >= 0, ">= 0"),
            "actor_lr": (self.actor_lr is None or self.actor_lr > 0, "None or > 0"),
            "seed": (self.seed >= 0, ">= 0"),
            "log_every": (self.log_every >= 1, ">= 1"),
        })


@dataclass
class FinetuneResult:
    agent: IQLAgent
    episodes: list[Episode]  # the episodes collected online, in order
    checkpoint: Path


def finetune(agent: IQLAgent, collect: Callable[[Policy, int], list[Episode]], episodes: Sequence[Episode],
             terrain: str, out_dir: str | Path, cfg: FinetuneConfig | None = None,
             encoders: ContextEncoders | None = None, progress: bool = False) -> FinetuneResult:
    """Continue IQL online: each round, collect episodes with the current policy, append them, update.

    `episodes` is the offline data the buffer starts with (the same list the agent was
    trained on, plus, for an unseen terrain, its freshly collected scripted demos: z_demo
    comes from `terrain`'s demos among them). The reward scale and the observation
    statistics stay those of the offline training. The actor LR becomes a fresh
    constant (`FinetuneConfig.actor_lr`). Writes into `out_dir`: config.json,
    curves.csv/png, rounds.csv (one row per round) and checkpoints/step_<N>/.
    """
    cfg = cfg or FinetuneConfig()
    if not isinstance(agent, IQLAgent):
        raise TypeError(f"finetune: expected an IQLAgent, got {type(agent).__name__}.")
    out_dir = Path(out_dir)
    ckpt.remove_leftovers(out_dir)
    episodes = list(episodes)
    names = observation_names(encoders)
    if agent.obs_names != names:
        raise ckpt.CheckpointError(f"finetune: field 'obs_names' of the agent is {agent.obs_names}, expected "
                                   f"{names} for these encoders.")
    data = _dataset(episodes, encoders, agent.cfg.seed)
    buffer = ReplayBuffer(data, agent.obs_norm, agent.reward_scale, seed=cfg.seed)
    z_demo = _policy_z_demo(encoders, episodes, terrain, seed=agent.cfg.seed)
    config = {"finetune": to_json(cfg), "terrain": terrain, "offline_data": _episode_summary(episodes),
              "start_step": agent.step, "start_weights": _weights_fingerprint(agent)}
    if ckpt.checkpoints(out_dir):
        # Fine-tuning does not resume (its online episodes are not kept): the same fine-tuning
        # again (killed, or finished) starts over; another one is refused rather than mixed in.
        if read_json_record(out_dir / "config.json", keep_aside=False) != json.loads(json.dumps(config)):
            raise ValueError(f"finetune: {out_dir} already holds checkpoints of another fine-tuning (its config.json "
                             "differs); give it a new folder.")
        _clear_run(out_dir)
    _write_config(out_dir, config, resume=False)
    agent.start_finetuning(cfg.actor_lr)
    policy = Policy(agent, encoders, z_demo, stochastic=cfg.explore)
    collected: list[Episode] = []
    curves = CurveLog(out_dir / "curves.csv")
    rounds = CurveLog(out_dir / "rounds.csv")
    rng = np.random.default_rng(cfg.seed)
    extra = {"finetune": config, "z_demo_by_terrain": {terrain: {"z_demo": None if z_demo is None
                                                                  else z_demo.tolist()}}}
    def save(step: int) -> Path:
        tensors, meta = _agent_checkpoint(agent, encoders, buffer, extra)
        return ckpt.save_run_checkpoint(out_dir, step, tensors, meta)

    last = save(agent.step)
    for r in range(cfg.rounds):
        new = list(collect(policy, cfg.episodes_per_round))
        if not new:
            raise ValueError(f"finetune: collect returned no episodes in round {r + 1}.")
        collected.extend(new)
        pool = [*episodes, *collected]
        buffer.extend(to_transitions(new, augment_observations(new, encoders, demo_episodes=pool,
                                                                seed=int(rng.integers(2**31)))))
        n_updates = int(round(cfg.updates_per_transition * sum(ep.length for ep in new)))
        start = agent.step
        last = run_loop(lambda stats: agent.update(buffer.sample(agent.cfg.batch_size), stats), start,
                        start + n_updates, log_every=cfg.log_every, checkpoint_every=0, save=save, curves=curves,
                        last_good=last, progress=progress, description=f"finetune round {r + 1}/{cfg.rounds}")
        if n_updates == 0:
            last = save(agent.step)  # one checkpoint per round even without updates
        rounds.write(r + 1, {"episodes": len(collected), "transitions": len(buffer),
                             "mean_return": float(np.mean([ep.episode_return for ep in new])),
                             "success_rate": float(np.mean([ep.success for ep in new])),
                             "jam_rate": float(np.mean([ep.jammed for ep in new])),
                             "updates": agent.step, "actor_lr": agent.actor_lr})
    plot_curves(out_dir / "curves.csv", out_dir / "curves.png", "finetune")
    return FinetuneResult(agent, collected, last)


# --- the policy the environment runs ------------------------------------------------------------

def _policy_z_demo(encoders: ContextEncoders | None, episodes: Sequence[Episode], terrain: str,
                   seed: int) -> np.ndarray | None:
    if encoders is None:
        return None
    z = _z_demo_by_terrain(encoders, [ep for ep in episodes if ep.terrain == terrain], encoders.cfg.max_demos, seed)
    if terrain not in z:
        DemoPool(episodes, encoders.cfg.demo_sources).require([terrain])
    return np.asarray(z[terrain]["z_demo"], np.float32)


class Policy:
    """Raw 9-float observations -> actions in [-1, 1]^8 with a trained agent.

    Keeps the frozen trajectory encoder's state across `act` calls (call `act` once
    per observation of an episode, in order, starting with the reset observation) and
    a fixed z_demo; `reset(rng)` starts a new episode. Acts with the actor's mean
    unless `stochastic` (IQL only: sampled from the Gaussian and clipped to [-1, 1]).
    """

    raw_velocity = False

    def __init__(self, agent: Agent, encoders: ContextEncoders | None, z_demo: np.ndarray | None,
                 stochastic: bool = False, name: str | None = None):
        if (encoders is None) != (z_demo is None):
            raise ValueError("Policy: encoders and z_demo come together (both or neither).")
        if encoders is not None and np.asarray(z_demo).shape != (encoders.cfg.z_demo_dim,):
            raise ValueError(f"Policy: z_demo has shape {np.asarray(z_demo).shape}, expected "
                             f"({encoders.cfg.z_demo_dim},).")
        if stochastic and not isinstance(agent, IQLAgent):
            raise ValueError(f"Policy: stochastic actions need a Gaussian actor (IQL), not {agent.algo}.")
        self.agent = agent
        self.encoders = encoders
        self.z_demo = None if z_demo is None else np.asarray(z_demo, np.float32)
        self.stochastic = stochastic
        self.name = name or agent.algo
        self.state = encoders.trajectory_state() if encoders is not None else None
        self.generator = torch.Generator().manual_seed(0)

    def reset(self, rng: np.random.Generator | None = None) -> None:
        if self.state is not None:
            self.state.reset()
        if rng is not None:
            self.generator.manual_seed(int(rng.integers(2**63)))

    def observation(self, obs: np.ndarray) -> np.ndarray:
        """The augmented observation s for this step (advances the trajectory encoder)."""
        c = np.asarray(obs, np.float32)
        if c.shape != (OBS_DIM,):
            raise ValueError(f"Policy.act: observation has shape {c.shape}, expected ({OBS_DIM},).")
        if self.state is None:
            return c
        return np.concatenate([c, self.state.step(c), self.z_demo])

    @torch.no_grad()
    def act(self, obs: np.ndarray) -> np.ndarray:
        s = torch.from_numpy(self.agent.obs_norm.normalize(self.observation(obs))).unsqueeze(0)
        if self.stochastic:
            a = self.agent.actor.sample(s, self.generator).clamp(-1.0, 1.0)
        else:
            a = self.agent.act(s)
        return a[0].numpy().astype(np.float32)


def z_demo_for(encoders: ContextEncoders | None, meta: dict, terrain: str | None = None,
               demos: Sequence[Episode] | None = None) -> np.ndarray | None:
    """The z_demo a checkpoint's policy runs with on `terrain` (the one answer: evaluation, the
    pipeline and `load_policy` all ask here), first that applies: none without encoders; the
    product over the first `max_demos` of `demos` (scripted episodes of the terrain: the
    test-time protocol, and the only way on a terrain the policy has not seen); the one
    recorded for `terrain` at training time (`meta["z_demo_by_terrain"]`); the recorded one
    when the checkpoint knows a single terrain."""
    if encoders is None:
        return None
    if demos:
        return encoders.z_demo(list(demos)[: encoders.cfg.max_demos])
    table = recorded_z_demos(meta)
    if terrain is None and len(table) == 1:
        terrain = next(iter(table))
    if terrain not in table:
        raise ValueError(f"The policy {meta.get('path', '')} has no recorded z_demo for terrain={terrain!r}; "
                         f"recorded: {', '.join(sorted(table)) or 'none'}. Give scripted demos of the terrain: "
                         f"`excavrl collect --terrain {terrain} --source scripted --episodes 10` collects them.")
    return np.asarray(table[terrain], np.float32)


def recorded_z_demos(meta: dict) -> dict[str, list[float]]:
    """{terrain: z_demo} as a checkpoint recorded them at training time."""
    return {t: v["z_demo"] for t, v in (meta.get("z_demo_by_terrain") or {}).items() if v.get("z_demo")}


def load_policy(path: str | Path, terrain: str | None = None, demos: Sequence[Episode] | None = None,
                z_demo: np.ndarray | None = None, stochastic: bool = False) -> Policy:
    """A `Policy` from a checkpoint (or a run folder: its newest checkpoint).

    z_demo: `z_demo` itself, else `z_demo_for(encoders, meta, terrain, demos)`. Checkpoints
    without encoders need none.
    """
    agent, encoders, meta = load_agent(path)
    if encoders is None:
        return Policy(agent, None, None, stochastic=stochastic)
    if z_demo is None:
        z_demo = z_demo_for(encoders, meta, terrain, demos)
    return Policy(agent, encoders, np.asarray(z_demo, np.float32), stochastic=stochastic)
