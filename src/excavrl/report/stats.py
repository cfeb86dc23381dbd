"""Statistics of one table cell (one method on one terrain) from its evaluation trials.

A *trial* is one evaluation episode as results.json records it (see
`excavrl.report.report`): {"seed", "train_seed", "return", "success", "jammed",
"steps", "duration_s", "mean_contact_force_N", "max_contact_force_N"}, SI units.

Choices (duration and force are each chosen so that jamming can never make a method look better):
- return: mean and standard deviation over all trials, the paper's "mean +- std"
  (population std, ddof=0, as numpy and `excavrl.data.summary` compute it).
- penetration duration: over the **non-jammed** trials only. A jam halts the bucket (the
  Franka-style reflex), so a jammed trial's duration is the time to the halt, not a
  penetration; counting it would reward jamming with short durations. Non-jammed trials
  that timed out keep their full duration. `duration_n` says how many trials it covers;
  None when every trial jammed.
- contact force: the mean over **all** trials of each trial's mean contact force (a jam
  is a high-force event; leaving it out would hide it).
- 95% confidence intervals: a stratified two-level percentile bootstrap over training
  seeds (resample seeds with replacement, then trials within each drawn seed), the
  statistic being the mean of the pooled resampled trials, 2000 resamples, a fixed RNG
  seed. With one training seed (or none: baselines and demonstrations have
  train_seed null) it resamples trials only and says so in `return_ci_method`.
- IQM: the interquartile mean (mean of the middle 50% of sorted values, 25% cut from each
  end as scipy.stats.trim_mean(x, 0.25) and rliable compute it).
- paired difference of two methods (return, duration or contact force): every method runs
  on the same evaluation seeds (the same bed and first contact), so on each seed both ran
  the per-seed means (over training seeds) are subtracted, and the interval is a
  bootstrap over those evaluation seeds. The bed and the first contact point move a
  return more than methods differ, and pairing removes that: the difference's interval is
  much narrower than the two cells' intervals. Verdicts use the IQM of the per-seed
  differences and its bootstrap interval: one jammed trial (a return thousands below the
  rest) cannot swing it, where it moves a mean of 10 by hundreds.
- the cell's IQM interval: the same stratified bootstrap, the statistic being the IQM of
  the pooled resampled trials (rliable's recommended aggregate and interval).
- jamming-free rate at a force limit F: the fraction of trials that did not jam and whose
  maximum contact force stayed at or below F (the paper's "maximum contact force
  allowed"); non-decreasing in F, reaching 1 - jam rate.

Why not rliable: rliable 1.2.0 (the latest) does resolve with numpy 2.4.6 on Python 3.11
(through arch 7.2, since it caps arch < 8), but it brings eleven packages (scipy, pandas,
statsmodels, seaborn, arch, absl-py and their dependencies) for what is 30 lines of numpy,
declares support only up to Python 3.8, and its StratifiedBootstrap resamples runs within
each task of a rectangular (runs x tasks) array: no two-level seeds-then-trials resampling
inside one cell, no unequal trial counts per seed, and its indices come from numpy's
global RNG (np.random.choice in update_indices), so random_state does not fix them.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from statistics import NormalDist

import numpy as np

N_BOOT = 2000  # bootstrap resamples
CONFIDENCE = 0.95  # two-sided interval level
BOOT_SEED = 0  # fixed RNG seed: the same results.json always gives the same intervals


def iqm(values: Sequence[float]) -> float:
    """Interquartile mean: drop int(0.25 n) values from each end of the sorted values, average the rest."""
    x = np.sort(np.asarray(values, dtype=float))
    if x.size == 0:
        return float("nan")
    cut = int(0.25 * x.size)
    return float(x[cut:x.size - cut].mean())


def wilson_ci(k: int, n: int, confidence: float = CONFIDENCE) -> tuple[float, float]:
    """Wilson score interval of a rate of k in n: unlike a bootstrap it stays open at 0 or n
    of n; (nan, nan) for n = 0."""
    if n == 0:
        return float("nan"), float("nan")
    p, z = k / n, NormalDist().inv_cdf(0.5 + confidence / 2)
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z / (1 + z * z / n) * np.sqrt(p * (1 - p) / n + z * z / (4 * n * n))
    return float(max(0.0, centre - half)), float(min(1.0, centre + half))


def _iqm_rows(x: np.ndarray) -> np.ndarray:
    """The IQM of each row of a (resamples, n) array."""
    n = x.shape[1]
    cut = int(0.25 * n)
    return np.sort(x, axis=1)[:, cut:n - cut].mean(axis=1)


def _strata(x: np.ndarray, groups: Sequence | None) -> tuple[list, list[np.ndarray]]:
    """The distinct group labels in order of appearance, and each label's values."""
    labels = [None] * x.size if groups is None else list(groups)
    if len(labels) != x.size:
        raise ValueError(f"groups has {len(labels)} labels for {x.size} values: one label per value is needed.")
    order = list(dict.fromkeys(labels))
    return order, [x[[i for i, g in enumerate(labels) if g == label]] for label in order]


def _percentile_interval(stats: np.ndarray, confidence: float) -> tuple[float, float]:
    alpha = 100.0 * (1.0 - confidence) / 2.0
    low, high = np.percentile(stats, [alpha, 100.0 - alpha])
    return float(low), float(high)


def iqm_ci(values: Sequence[float], groups: Sequence | None = None, *, n_boot: int = N_BOOT,
           confidence: float = CONFIDENCE, seed: int = BOOT_SEED) -> tuple[float, float]:
    """Percentile bootstrap interval of the IQM, stratified like `bootstrap_ci` (training seeds,
    then values within each drawn seed); (nan, nan) with fewer than 2 values."""
    x = np.asarray(values, dtype=float)
    if x.size < 2:
        return float("nan"), float("nan")
    order, members = _strata(x, groups)
    rng = np.random.default_rng(seed)
    if len(order) < 2:
        stats = _iqm_rows(x[rng.integers(0, x.size, (n_boot, x.size))])
    else:
        stats = np.empty(n_boot)
        for k in range(n_boot):  # unequal seed sizes: one resample at a time
            drawn = rng.integers(0, len(members), len(members))
            stats[k] = iqm(np.concatenate([members[j][rng.integers(0, members[j].size, members[j].size)]
                                           for j in drawn]))
    return _percentile_interval(stats, confidence)


def bootstrap_ci(values: Sequence[float], groups: Sequence | None = None, *, n_boot: int = N_BOOT,
                 confidence: float = CONFIDENCE, seed: int = BOOT_SEED) -> tuple[float, float, str]:
    """Percentile bootstrap interval of the mean of `values`, stratified by `groups` (training seeds).

    With two or more distinct groups each resample draws len(groups) groups with
    replacement, then within each drawn group as many values as it holds, with
    replacement; the statistic is the mean of all values drawn (the same pooled mean as
    the point estimate). With one group it resamples values only. Returns (low, high,
    method), method naming what was resampled; (nan, nan, reason) with fewer than 2 values.
    """
    x = np.asarray(values, dtype=float)
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence must lie in (0, 1), got {confidence}.")
    if n_boot < 1:
        raise ValueError(f"n_boot must be >= 1, got {n_boot}.")
    if x.size < 2:
        return float("nan"), float("nan"), f"none ({x.size} trial{'s' if x.size != 1 else ''})"
    order, members = _strata(x, groups)
    rng = np.random.default_rng(seed)
    if len(order) < 2:
        means = x[rng.integers(0, x.size, (n_boot, x.size))].mean(axis=1)
        if order == [None]:
            method = "bootstrap over trials (no training seed)"
        else:
            method = "bootstrap over trials only (1 training seed: seed-to-seed variation not captured)"
    else:
        sizes = np.array([m.size for m in members])
        picks = rng.integers(0, len(members), (n_boot, len(members)))  # which seed fills each slot
        sums = np.empty((n_boot, len(members)))
        for k, m in enumerate(members):  # a resampled sum of seed k for every (resample, slot)
            sums_k = m[rng.integers(0, m.size, (n_boot, len(members), m.size))].sum(axis=2)
            sums = np.where(picks == k, sums_k, sums)
        means = sums.sum(axis=1) / sizes[picks].sum(axis=1)
        method = f"stratified bootstrap over {len(members)} training seeds, then trials within each"
    return (*_percentile_interval(means, confidence), method)


def paired_difference(a: Sequence[dict], b: Sequence[dict], *, key: str = "return", skip_jammed: bool = False,
                      n_boot: int = N_BOOT, seed: int = BOOT_SEED) -> dict | None:
    """`key` of trials `a` minus trials `b`, paired by evaluation seed (module docstring).

    Keys: seeds (the evaluation seeds both ran), diff (per seed: a's mean over its trials on
    that seed minus b's), mean, median, ci_low, ci_high (the mean's interval), iqm,
    iqm_ci_low, iqm_ci_high (nan below 2 seeds), a_better (seeds where the difference is
    > 0). `skip_jammed` leaves jammed trials out first (a duration ends at the halt).
    None when no seed is shared.
    """
    per_seed: tuple[dict, dict] = ({}, {})
    for trials, acc in zip((a, b), per_seed, strict=True):
        for tr in trials:
            if not (skip_jammed and tr["jammed"]):
                acc.setdefault(tr["seed"], []).append(tr[key])
    seeds = sorted(set(per_seed[0]) & set(per_seed[1]))
    if not seeds:
        return None
    d = np.array([np.mean(per_seed[0][s]) - np.mean(per_seed[1][s]) for s in seeds])
    low, high, _ = bootstrap_ci(d, n_boot=n_boot, seed=seed)
    iqm_low, iqm_high = iqm_ci(d, n_boot=n_boot, seed=seed)
    return {"seeds": seeds, "diff": d.tolist(), "mean": float(d.mean()), "median": float(np.median(d)),
            "ci_low": low, "ci_high": high, "iqm": iqm(d), "iqm_ci_low": iqm_low, "iqm_ci_high": iqm_high,
            "a_better": int((d > 0).sum())}


def jamming_free_rate(trials: Sequence[dict], thresholds: Sequence[float]) -> np.ndarray:
    """For each force limit F (N): the fraction of trials not jammed with max contact force <= F."""
    f = np.array([t["max_contact_force_N"] for t in trials], dtype=float)
    ok = ~np.array([bool(t["jammed"]) for t in trials], dtype=bool)
    th = np.asarray(thresholds, dtype=float)
    if f.size == 0:
        return np.full(th.shape, np.nan)
    return ((f[None, :] <= th[:, None]) & ok[None, :]).mean(axis=1)


def jamming_free_difference(a: Sequence[dict], b: Sequence[dict], thresholds: Sequence[float], *,
                            n_boot: int = N_BOOT, seed: int = BOOT_SEED,
                            confidence: float = CONFIDENCE) -> tuple[np.ndarray, float]:
    """The jamming-free rate of trials `a` minus that of `b` at each force limit, and the
    half-width of a simultaneous `confidence` band around it: the quantile of the largest
    deviation over all limits, over bootstrap resamples of each side's trials within each
    terrain. One band for the whole curve, so reading it at many limits adds no false finds."""
    th = np.asarray(thresholds, dtype=float)
    diff = jamming_free_rate(a, th) - jamming_free_rate(b, th)
    rng = np.random.default_rng(seed)
    # Each side's trial indices by terrain (`_strata`), drawn with replacement within each.
    sa, sb = (_strata(np.arange(len(x)), [t.get("terrain") for t in x])[1] for x in (a, b))

    def resample(trials, groups):
        return [trials[i] for g in groups for i in g[rng.integers(0, g.size, g.size)]]

    deviation = np.array([np.max(np.abs(jamming_free_rate(resample(a, sa), th) - jamming_free_rate(resample(b, sb), th)
                                        - diff)) for _ in range(n_boot)])
    return diff, float(np.quantile(deviation, confidence))


def pooled_trials(cells: dict[str, dict[str, dict]], terrains: Sequence[str], method: str) -> list[dict]:
    """Every trial of `method` on those of `terrains` where it was evaluated (cells as in results.json)."""
    return [tr for t in terrains if method in cells.get(t, {}) for tr in cells[t][method]["trials"]]


def force_thresholds(trial_lists: Sequence[Sequence[dict]], n: int = 200) -> np.ndarray:
    """Force limits (N) from 0 to a little above the largest maximum force seen: a grid for the curves."""
    forces = [float(t["max_contact_force_N"]) for trials in trial_lists for t in trials]
    top = max(forces, default=1.0)
    return np.linspace(0.0, 1.05 * top if top > 0 else 1.0, n)


def _mean_std(x: np.ndarray) -> tuple[float | None, float | None]:
    return (float(x.mean()), float(x.std())) if x.size else (None, None)


def _ci(values: np.ndarray, groups: list, n_boot: int, seed: int) -> tuple[float | None, float | None, str]:
    low, high, method = bootstrap_ci(values, groups, n_boot=n_boot, seed=seed)
    return (None if np.isnan(low) else low), (None if np.isnan(high) else high), method


def cell_stats(trials: Sequence[dict], *, n_boot: int = N_BOOT, seed: int = BOOT_SEED) -> dict:
    """Everything a table cell, a figure or a claim needs from one cell's trials (see the module docstring).

    Keys: n, n_train_seeds, return_mean, return_std, return_iqm, return_iqm_ci_low,
    return_iqm_ci_high, return_ci_low, return_ci_high, return_ci_method, success_rate, jam_rate, n_jammed, duration_n,
    duration_mean_s, duration_std_s, duration_ci_low_s, duration_ci_high_s,
    contact_force_mean_N, contact_force_std_N, contact_force_ci_low_N,
    contact_force_ci_high_N, max_contact_forces_N (every trial's, in trial order),
    max_contact_force_max_N. Means are None where there is nothing to average.
    """
    n = len(trials)
    ret = np.array([t["return"] for t in trials], dtype=float)
    jammed = np.array([bool(t["jammed"]) for t in trials], dtype=bool)
    seeds = [t["train_seed"] for t in trials]
    dur = np.array([t["duration_s"] for t in trials], dtype=float)
    force = np.array([t["mean_contact_force_N"] for t in trials], dtype=float)
    fmax = [float(t["max_contact_force_N"]) for t in trials]
    keep = ~jammed
    out: dict = {"n": n, "n_train_seeds": len({s for s in seeds if s is not None})}
    out["return_mean"], out["return_std"] = _mean_std(ret)
    out["return_iqm"] = iqm(ret) if n else None
    low, high = iqm_ci(ret, seeds, n_boot=n_boot, seed=seed)
    out["return_iqm_ci_low"], out["return_iqm_ci_high"] = (None, None) if np.isnan(low) else (low, high)
    out["return_ci_low"], out["return_ci_high"], out["return_ci_method"] = _ci(ret, seeds, n_boot, seed)
    out["success_rate"] = float(np.mean([bool(t["success"]) for t in trials])) if n else None
    out["jam_rate"] = float(jammed.mean()) if n else None
    out["n_jammed"] = int(jammed.sum())
    out["duration_n"] = int(keep.sum())
    out["duration_mean_s"], out["duration_std_s"] = _mean_std(dur[keep])
    kept_seeds = [s for s, k in zip(seeds, keep, strict=True) if k]
    out["duration_ci_low_s"], out["duration_ci_high_s"], _ = _ci(dur[keep], kept_seeds, n_boot, seed)
    out["contact_force_mean_N"], out["contact_force_std_N"] = _mean_std(force)
    out["contact_force_ci_low_N"], out["contact_force_ci_high_N"], _ = _ci(force, seeds, n_boot, seed)
    out["max_contact_forces_N"] = fmax
    out["max_contact_force_max_N"] = max(fmax) if fmax else None
    return out


def all_cell_stats(cells: dict[str, dict[str, dict]], *, n_boot: int = N_BOOT, seed: int = BOOT_SEED,
                   progress: Callable[[str], None] | None = None) -> dict[str, dict[str, dict]]:
    """cell_stats for every cells[terrain][method] of results.json, in the same nesting."""
    out: dict[str, dict[str, dict]] = {}
    for terrain, methods in cells.items():
        out[terrain] = {}
        for method, cell in methods.items():
            if progress is not None:
                progress(f"{terrain}/{method}")
            out[terrain][method] = cell_stats(cell["trials"], n_boot=n_boot, seed=seed)
    return out
