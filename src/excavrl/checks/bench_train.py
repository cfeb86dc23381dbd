"""`bench_train`: IQL gradient updates per second on this machine, and how much of it they use.

Variants (batch 256, s of 22 channels, 8 actions, 2 x 256 networks, batches sampled
from a 45k-transition buffer as in training):

* `eager`: the reference's update written out plainly (`ReferenceIQL`): two separate
  critic MLPs and two target MLPs, the target Q evaluated again for the actor, V
  evaluated separately on s and s', one backward per network, the default (for-loop)
  Adam, a Python-loop Polyak update.
* `eager_foreach_adam`, `eager_fused_adam`: the same with torch.optim.Adam(foreach=True)
  or (fused=True).
* `agent_*`: `IQLAgent.update`, the same math with the twin critic fused into one
  stacked module (one matmul per layer for both Qs), the target Q computed once, V on
  [s; s'] in one forward, actor and critic in one backward, with each Adam
  implementation; `agent_fused_adam` is what training uses.
* `agent_compiled`: `IQLAgent.update` with `IQLConfig(compile=True)`: the update under
  torch.compile (its compile time reported).
* `agent_bf16_matmul`: `IQLAgent.update` with float32 matmuls computed from
  bfloat16-rounded inputs (torch.set_float32_matmul_precision("medium"), AMX on this
  CPU): not the same math (inputs keep 8 mantissa bits), reported for comparison only.
* `stacked_<E>`: E independent agents (seeds) in one update, every network of every
  agent stacked into batched matmuls; `updates_per_s` counts agent-updates (E per step).
  Each member's update is exactly a single agent's (tested).

Achieved GFLOP/s counts the forward and backward matmuls analytically (2 B in out per
dense layer forward, the same for the weight gradient and again for the input gradient
of every layer but the first); the machine's peak is a large float32 matmul timed in
the same run with the same thread count. Each variant is timed in several short
windows interleaved with the others; the best window is reported (the least disturbed
by other processes) with the median beside it, and the rate per CPU-second of this
process (with one thread, nearly independent of other processes taking turns on the
cores). The load average before and after is in the result.

Two bounds frame the numbers: `matmul_ceiling`, the rate if an update were only its
matmuls (no same-math float32 update on torch's matmuls is faster), and
`parallel_jobs`, one one-thread job per core at once, the layout the pipeline trains in
(the machine's agent-updates/s, summed over the jobs).
"""

from __future__ import annotations

import copy
import os
import queue
import statistics
import time
from collections.abc import Callable

import numpy as np
import torch
from torch import nn

from ..learning.iql import (
    Batch,
    IQLAgent,
    IQLConfig,
    LRSchedule,
    actor_loss,
    advantage_weights,
    critic_loss,
    make_adam,
    polyak_update_,
    q_backup,
    value_loss,
)
from ..learning.networks import LOG_STD_MAX, LOG_STD_MIN, StackedMLP
from ..learning.normalization import Normalizer
from ..learning.transitions import ReplayBuffer, Transitions
from ..runtime.parallel import torch_threads
from ..runtime.provenance import CPUShare

OBS_DIM, ACT_DIM, BATCH = 22, 8, 256
GOAL_UPDATES_PER_S = 250  # about twice a plain eager update's rate on two threads (docs/learning.md, "Speed")


class ReferenceIQL:
    """The reference's update order and structure, transliterated without optimisation.

    Built from an `IQLAgent` (same initial weights), so tests can check that the agent's
    faster update computes the same thing.
    """

    def __init__(self, agent: IQLAgent, adam: str = "for-loop"):
        self.cfg = cfg = agent.cfg
        self.actor = copy.deepcopy(agent.actor)
        self.value = copy.deepcopy(agent.value)
        self.q = nn.ModuleList([agent.critic.net.member(i) for i in range(2)])
        self.q_target = nn.ModuleList([agent.target_critic.net.member(i) for i in range(2)]).requires_grad_(False)
        self.actor_opt = make_adam(self.actor.parameters(), cfg.actor_lr, adam)
        self.value_opt = make_adam(self.value.parameters(), cfg.value_lr, adam)
        self.critic_opt = make_adam(self.q.parameters(), cfg.critic_lr, adam)
        self.schedule = LRSchedule(cfg.actor_schedule, cfg.actor_lr, cfg.steps)
        self.step = 0

    def _q(self, nets: nn.ModuleList, obs: torch.Tensor, act: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        sa = torch.cat([obs, act], -1)
        return nets[0](sa).squeeze(-1), nets[1](sa).squeeze(-1)

    def update(self, batch: Batch) -> dict[str, torch.Tensor]:
        cfg = self.cfg
        # update_v
        with torch.no_grad():
            q1, q2 = self._q(self.q_target, batch.obs, batch.act)
        loss_v = value_loss(self.value(batch.obs), torch.minimum(q1, q2), cfg.expectile)
        self.value_opt.zero_grad()
        loss_v.backward()
        self.value_opt.step()
        # awr_update_actor
        with torch.no_grad():
            v = self.value(batch.obs)
            q1, q2 = self._q(self.q_target, batch.obs, batch.act)
            w = advantage_weights(torch.minimum(q1, q2), v, cfg.beta, cfg.adv_weight_clip)
        for g in self.actor_opt.param_groups:
            g["lr"] = self.schedule.lr(self.step)
        loss_pi = actor_loss(self.actor.log_prob(batch.obs, batch.act), w)
        self.actor_opt.zero_grad()
        loss_pi.backward()
        self.actor_opt.step()
        # update_q
        with torch.no_grad():
            y = q_backup(batch.rew, batch.mask, self.value(batch.next_obs), cfg.discount)
        q1, q2 = self._q(self.q, batch.obs, batch.act)
        loss_q = ((q1 - y) ** 2 + (q2 - y) ** 2).mean()
        self.critic_opt.zero_grad()
        loss_q.backward()
        self.critic_opt.step()
        # target_update: p * tau + tp * (1 - tau)
        with torch.no_grad():
            for p, tp in zip(self.q.parameters(), self.q_target.parameters(), strict=True):
                tp.copy_(p * cfg.polyak + tp * (1 - cfg.polyak))
        self.step += 1
        return {"value_loss": loss_v.detach(), "actor_loss": loss_pi.detach(), "critic_loss": loss_q.detach()}


class StackedIQL:
    """E independent IQL agents whose networks are stacked: one batched matmul per layer for all.

    Member e sees its own batch; the losses are summed over members, so each member's
    gradient (and Adam update) is its own.
    """

    def __init__(self, members: int, obs_dim: int, act_dim: int, cfg: IQLConfig, seed: int = 0):
        g = torch.Generator().manual_seed(seed)
        self.e, self.cfg = members, cfg
        self.actor = StackedMLP(members, obs_dim, cfg.hidden, act_dim, g)
        self.log_std = nn.Parameter(torch.zeros(members, 1, act_dim))
        self.value = StackedMLP(members, obs_dim, cfg.hidden, 1, g)
        self.critic = StackedMLP(2 * members, obs_dim + act_dim, cfg.hidden, 1, g)
        self.target = copy.deepcopy(self.critic).requires_grad_(False)
        self.actor_opt = make_adam([*self.actor.parameters(), self.log_std], cfg.actor_lr, cfg.adam)
        self.value_opt = make_adam(self.value.parameters(), cfg.value_lr, cfg.adam)
        self.critic_opt = make_adam(self.critic.parameters(), cfg.critic_lr, cfg.adam)
        self._cp, self._tp = list(self.critic.parameters()), list(self.target.parameters())

    def member_agent(self, i: int, obs_names, act_names, obs_norm: Normalizer) -> IQLAgent:
        """Member i as an `IQLAgent` (copied weights; fresh optimisers)."""
        agent = IQLAgent(obs_names, act_names, self.cfg, obs_norm)
        with torch.no_grad():
            agent.actor.net.load_state_dict(self.actor.member(i).state_dict())
            agent.actor.log_std.copy_(self.log_std[i, 0])
            agent.value.net.load_state_dict(self.value.member(i).state_dict())
            for twin, stacked in ((agent.critic.net, self.critic), (agent.target_critic.net, self.target)):
                for w, b, sw, sb in zip(twin.weights, twin.biases, stacked.weights, stacked.biases, strict=True):
                    w.copy_(sw[2 * i: 2 * i + 2])
                    b.copy_(sb[2 * i: 2 * i + 2])
        return agent

    def _q(self, net: StackedMLP, sa: torch.Tensor) -> torch.Tensor:
        """Member e's twin Qs are stacked members 2e and 2e + 1: (E, B, in) -> (E, 2, B)."""
        e, b = sa.shape[0], sa.shape[1]
        x = sa.unsqueeze(1).expand(e, 2, b, sa.shape[2]).reshape(2 * e, b, sa.shape[2])
        return net(x).view(e, 2, b)

    def update(self, obs, act, rew, mask, next_obs) -> dict[str, torch.Tensor]:
        cfg, n = self.cfg, obs.shape[1]
        sa = torch.cat([obs, act], -1)
        with torch.no_grad():
            q_t = self._q(self.target, sa).min(-2).values
        loss_v = value_loss(self.value(obs).squeeze(-1), q_t, cfg.expectile).sum()
        self.value_opt.zero_grad()
        loss_v.backward()
        self.value_opt.step()
        with torch.no_grad():
            v = self.value(torch.cat([obs, next_obs], 1)).squeeze(-1)
            w = advantage_weights(q_t, v[:, :n], cfg.beta, cfg.adv_weight_clip)
            y = q_backup(rew, mask, v[:, n:], cfg.discount)
        log_std = self.log_std.clamp(LOG_STD_MIN, LOG_STD_MAX)
        z = (act - torch.tanh(self.actor(obs))) * torch.exp(-log_std)
        log_prob = (-0.5 * z.square() - log_std).sum(-1) - 0.5 * np.log(2 * np.pi) * act.shape[-1]
        loss = actor_loss(log_prob, w).sum() + critic_loss(self._q(self.critic, sa), y).sum()
        self.actor_opt.zero_grad()
        self.critic_opt.zero_grad()
        loss.backward()
        self.actor_opt.step()
        self.critic_opt.step()
        polyak_update_(self._tp, self._cp, cfg.polyak)
        return {"loss": loss.detach()}


# --- FLOPs ----------------------------------------------------------------------------------

Matmul = tuple[int, int, int, int]  # (members, rows, inner, cols): (members, rows, inner) @ (members, inner, cols)


def mlp_matmuls(dims: list[int], rows: int, backward: bool, members: int = 1) -> list[Matmul]:
    """The matmuls of one MLP pass over `rows` inputs: forward, then the weight gradient and
    the input gradient of every layer but the first (the inputs need no gradient)."""
    out = []
    for i, (d_in, d_out) in enumerate(zip(dims[:-1], dims[1:], strict=True)):
        out.append((members, rows, d_in, d_out))
        if backward:
            out.append((members, d_in, rows, d_out))
            if i > 0:
                out.append((members, rows, d_out, d_in))
    return out


def update_matmuls(variant: str, hidden=(256, 256), b: int = BATCH, o: int = OBS_DIM, a: int = ACT_DIM,
                   agents: int = 1) -> list[Matmul]:
    """Every matmul of one update of `agents` agents (stacked as batched matmuls)."""
    v, pi, q = [o, *hidden, 1], [o, *hidden, a], [o + a, *hidden, 1]
    mm = mlp_matmuls(q, b, False, 2 * agents)  # target Qs for V
    mm += mlp_matmuls(v, b, True, agents)  # V
    mm += mlp_matmuls(pi, b, True, agents)  # actor
    mm += mlp_matmuls(q, b, True, 2 * agents)  # Qs
    mm += mlp_matmuls(v, 2 * b, False, agents)  # V(s) for the advantages, V(s') for the backup
    if variant.startswith("eager"):
        mm += mlp_matmuls(q, b, False, 2 * agents)  # the target Qs evaluated again for the actor
    return mm


def update_flops(variant: str, hidden=(256, 256), b: int = BATCH, o: int = OBS_DIM, a: int = ACT_DIM) -> int:
    """Matmul FLOPs of one agent's update (2 per multiply-add)."""
    return sum(2 * m * r * k * c for m, r, k, c in update_matmuls(variant, hidden, b, o, a))


def matmul_peak_gflops(n: int = 2048, reps: int = 3) -> float:
    """Best-of-`reps` float32 GFLOP/s of an n x n matmul with the current thread count."""
    x, y = torch.randn(n, n), torch.randn(n, n)
    x @ y
    best = 0.0
    for _ in range(reps):
        t = time.perf_counter()
        x @ y
        best = max(best, 2 * n**3 / (time.perf_counter() - t) / 1e9)
    return best


def matmul_ceiling(agents: int = 1, windows: int = 5, updates: int = 40) -> float:
    """Agent-updates/s if an update were nothing but its matmuls (`update_matmuls`, the
    exact shapes, torch float32 with the current thread count; best window).

    No same-math float32 implementation built on torch's matmuls updates faster: the
    elementwise work, the optimiser and the dispatch only add to this time.
    """
    ops = []
    for m, r, k, c in update_matmuls("agent", agents=agents):
        x, y = torch.randn(m, r, k), torch.randn(m, k, c)
        ops.append((x[0], y[0], torch.empty(r, c)) if m == 1 else (x, y, torch.empty(m, r, c)))

    def step() -> None:
        for x, y, out in ops:
            torch.matmul(x, y, out=out)

    for _ in range(5):
        step()
    return agents * max(_time(step, max(5, updates // agents))[0] for _ in range(windows))


# --- the benchmark ----------------------------------------------------------------------------

def _buffer(seed: int, n: int = 45_000) -> ReplayBuffer:
    rng = np.random.default_rng(seed)
    obs = rng.standard_normal((n + 1, OBS_DIM)).astype(np.float32)
    t = Transitions(obs=obs[:-1], act=rng.uniform(-1, 1, (n, ACT_DIM)).astype(np.float32),
                    rew=rng.standard_normal(n).astype(np.float32),
                    terminal=(rng.random(n) < 0.01).astype(np.float32), next_obs=obs[1:])
    return ReplayBuffer(t, Normalizer.identity([f"s{i}" for i in range(OBS_DIM)]), 1.0, seed=seed)


def _agent(adam: str, seed: int = 0, compile: bool = False) -> IQLAgent:
    names = [f"s{i}" for i in range(OBS_DIM)]
    cfg = IQLConfig(adam=adam, seed=seed, steps=1_000_000, compile=compile)
    return IQLAgent(names, [f"a{i}" for i in range(ACT_DIM)], cfg, Normalizer.identity(names))


def _time(step: Callable[[], None], updates: int) -> tuple[float, float]:
    """(updates per wall-clock second, updates per CPU-second of this process)."""
    w, c = time.perf_counter(), time.process_time()
    for _ in range(updates):
        step()
    return updates / (time.perf_counter() - w), updates / max(time.process_time() - c, 1e-9)


def _stacked_step(buffer: ReplayBuffer, agents: int, seed: int) -> Callable[[], None]:
    """One `StackedIQL` update of `agents` agents, each on its own batch."""
    ens = StackedIQL(agents, OBS_DIM, ACT_DIM, IQLConfig(seed=seed))

    def step() -> None:
        idx = torch.randint(len(buffer), (agents * BATCH,), generator=buffer.generator)
        b = buffer.split(buffer.data.index_select(0, idx))
        ens.update(*(x.reshape(agents, BATCH, *x.shape[1:]) for x in b))

    return step


def _job_rate(agents: int, seconds: float, seed: int, barrier, results) -> None:
    """A one-thread job of the parallel layout: agent-updates/s over `seconds`, started with the others."""
    torch.set_num_threads(1)
    buffer = _buffer(seed)
    if agents == 1:
        agent = _agent("fused", seed)

        def step() -> None:
            agent.update(buffer.sample(BATCH))
    else:
        step = _stacked_step(buffer, agents, seed)
    for _ in range(10):
        step()
    barrier.wait()
    t, n = time.perf_counter(), 0
    while time.perf_counter() - t < seconds:
        step()
        n += 1
    results.put(agents * n / (time.perf_counter() - t))


def parallel_jobs(processes: int, agents: int = 1, seconds: float = 8.0, seed: int = 0) -> list[float]:
    """Agent-updates/s of each of `processes` one-thread jobs running at once (the layout the
    pipeline uses for its trainings: one job per core), `agents` stacked per job."""
    import multiprocessing as mp

    ctx = mp.get_context("spawn")
    barrier, results = ctx.Barrier(processes), ctx.Queue()
    jobs = [ctx.Process(target=_job_rate, args=(agents, seconds, seed + i, barrier, results))
            for i in range(processes)]
    for job in jobs:
        job.start()
    try:
        rates = [results.get(timeout=120 + 4 * seconds) for _ in jobs]
    except queue.Empty:
        for job in jobs:
            job.terminate()
        codes = [job.exitcode for job in jobs]
        raise RuntimeError(f"parallel_jobs: a job gave no rate (exit codes {codes}); its traceback is above. "
                           "Run the bench with processes=0 to skip this part.") from None
    for job in jobs:
        job.join()
    return sorted(rates)


class _Bf16Matmul:
    """Float32 matmuls computed from bfloat16-rounded inputs (AMX), for the enclosed steps only."""

    def __init__(self, step: Callable[[], None]):
        self.step = step

    def __call__(self) -> None:
        previous = torch.get_float32_matmul_precision()
        torch.set_float32_matmul_precision("medium")
        try:
            self.step()
        finally:
            torch.set_float32_matmul_precision(previous)


def bench_train(threads: int = 2, updates: int = 200, repeats: int = 5, stacked: tuple[int, ...] = (4, 8),
                compile: bool = True, seed: int = 0, only: tuple[str, ...] | None = None,
                processes: int | None = None, job_seconds: float = 8.0) -> dict:
    """Measure every variant; returns a dict (prints nothing). Restores the thread count after.

    `updates` per timing window, `repeats` windows per variant (interleaved), E in
    `stacked` for the several-agents-per-update variant, `compile` adds torch.compile
    (tens of seconds of compilation), `only` keeps just the named variants. Then the
    matmul ceiling of one agent and of each stack, and `processes` one-thread jobs at once
    for `job_seconds` (default one per core; 0 skips them), single agents and the first stack.
    """
    with torch_threads(threads):
        report = _bench_train(threads, updates, repeats, stacked, compile, seed, only)
        report["matmul_ceiling"] = {"agent": matmul_ceiling(1), **{f"stacked_{e}": matmul_ceiling(e) for e in stacked}}
    processes = (os.cpu_count() or 1) if processes is None else processes
    if processes > 0:
        layouts = {"agent_fused_adam": 1, **({f"stacked_{stacked[0]}": stacked[0]} if stacked else {})}
        report["parallel_jobs"] = {"processes": processes, "threads_each": 1, "seconds": job_seconds}
        for name, agents in layouts.items():
            rates = parallel_jobs(processes, agents, job_seconds, seed)
            report["parallel_jobs"][name] = {"updates_per_s": sum(rates), "per_job": rates}
    report["load_average_after"] = list(os.getloadavg())
    rows = summary_rows(report)
    report["goal"] = {"updates_per_s": GOAL_UPDATES_PER_S,
                      "met_by": [name for name, rate, _ in rows if rate >= GOAL_UPDATES_PER_S]}
    return report


def summary_rows(report: dict) -> list[tuple[str, float, str]]:
    """(what, agent-updates/s, how) for every measured rate of a `bench_train` report, in its order."""
    rows = []
    for name, v in report["variants"].items():
        how = f"{v['fraction_of_peak']:.0%} of peak"
        if v["agents_per_update"] > 1:
            how += f", {v['agents_per_update']} agents per update"
        rows.append((name, v["updates_per_s"], how if v["exact"] else how + ", not the same math"))
    for name, rate in report.get("matmul_ceiling", {}).items():
        rows.append((f"matmul ceiling, {name}", rate, "its matmuls alone"))
    jobs = report.get("parallel_jobs")
    if jobs:
        for name, v in jobs.items():
            if isinstance(v, dict):
                rows.append((f"{jobs['processes']} one-thread jobs, {name}", v["updates_per_s"], "summed over jobs"))
    return rows


def _bench_train(threads: int, updates: int, repeats: int, stacked: tuple[int, ...], compile: bool, seed: int,
                 only: tuple[str, ...] | None) -> dict:
    load_before = os.getloadavg()
    share = CPUShare()
    buffer = _buffer(seed)
    steps: dict[str, Callable[[], None]] = {}
    agents_per_step: dict[str, int] = {}
    exact: dict[str, bool] = {}
    compile_s = None
    for name, adam in (("eager", "for-loop"), ("eager_foreach_adam", "foreach"), ("eager_fused_adam", "fused")):
        ref = ReferenceIQL(_agent("fused", seed), adam=adam)
        steps[name] = lambda ref=ref: ref.update(buffer.sample(BATCH))
    for name, adam in (("agent_for_loop_adam", "for-loop"), ("agent_foreach_adam", "foreach"),
                       ("agent_fused_adam", "fused")):
        agent = _agent(adam, seed)
        steps[name] = lambda agent=agent: agent.update(buffer.sample(BATCH))
    compile_error = None
    if compile:
        agent = _agent("fused", seed, compile=True)
        update = agent.update
        t = time.perf_counter()
        try:
            for _ in range(3):
                update(buffer.sample(BATCH))
        except Exception as exc:  # no C++ toolchain, an unsupported op: report, do not fail the bench
            compile_error = f"{type(exc).__name__}: {exc}"[:300]
        else:
            compile_s = time.perf_counter() - t
            steps["agent_compiled"] = lambda: update(buffer.sample(BATCH))
    agent = _agent("fused", seed)
    steps["agent_bf16_matmul"] = _Bf16Matmul(lambda: agent.update(buffer.sample(BATCH)))
    for e in stacked:
        steps[f"stacked_{e}"] = _stacked_step(buffer, e, seed)
        agents_per_step[f"stacked_{e}"] = e
    if only is not None:
        unknown = sorted(set(only) - set(steps))
        if unknown:
            raise ValueError(f"bench_train: unknown variant(s) {', '.join(unknown)}; valid: {', '.join(steps)}.")
        steps = {name: step for name, step in steps.items() if name in only}
    for name in steps:
        exact[name] = name != "agent_bf16_matmul"
        agents_per_step.setdefault(name, 1)
    for step in steps.values():  # warm-up: allocator, first-call paths
        for _ in range(10):
            step()
    wall: dict[str, list[float]] = {name: [] for name in steps}
    cpu: dict[str, list[float]] = {name: [] for name in steps}
    peaks = []
    for _ in range(repeats):
        peaks.append(matmul_peak_gflops())
        for name, step in steps.items():
            e = agents_per_step[name]
            w, c = _time(step, max(20, updates // e))
            wall[name].append(e * w)
            cpu[name].append(e * c)
    peak = max(peaks)
    variants = {}
    for name in steps:
        e = agents_per_step[name]
        flops = update_flops(name)
        best = max(wall[name])
        variants[name] = {
            "updates_per_s": best, "updates_per_s_median": statistics.median(wall[name]),
            "updates_per_cpu_s": max(cpu[name]), "gflop_per_update": flops / 1e9,
            "gflops": best * flops / 1e9, "fraction_of_peak": best * flops / 1e9 / peak,
            "agents_per_update": e, "exact": exact[name],
        }
    if compile_s is not None:
        variants["agent_compiled"]["compile_s"] = compile_s
    single = [n for n in variants if variants[n]["agents_per_update"] == 1 and variants[n]["exact"]] or [None]
    return {
        "threads": threads, "batch_size": BATCH, "obs_dim": OBS_DIM, "act_dim": ACT_DIM, "hidden": [256, 256],
        "updates_per_window": updates, "windows": repeats,
        "matmul_peak_gflops": peak, "matmul_peak_gflops_median": statistics.median(peaks),
        "variants": variants,
        "fastest_exact_single_agent": max(single, key=lambda n: variants[n]["updates_per_s"] if n else 0),
        "fastest": max(variants, key=lambda n: variants[n]["updates_per_s"]),
        "training_uses": "agent_fused_adam", "compile_error": compile_error,
        "load_average_before": list(load_before), "load_average_after": list(os.getloadavg()),
        "cpu_share": share.result(),
        "cpu_count": os.cpu_count(), "torch": torch.__version__,
    }
