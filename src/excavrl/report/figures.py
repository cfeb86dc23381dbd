"""The report's figures, one function each; every one writes a PNG atomically and returns its path.

    duration_force       average penetration duration and contact force per terrain,
                         demonstrations vs RL policies (the paper's Fig. "average force/duration")
    jamming_free         jamming-free rate vs maximum contact force allowed, pooled over the
                         training terrains and per terrain (the paper's case study figure)
    training_curves      every loss column of the training-curve CSVs, one panel per loss
    z_demo_projection    the z_demo points projected on their first two principal components
    filmstrips           per terrain, the vertical_downward and the learned-policy pictures

A figure whose inputs are missing raises `FigureSkipped` with the reason (the report
records it and goes on). Each method has one colour everywhere (`METHOD_COLOURS`), each
terrain one colour. Matplotlib is used through its object API on the Agg canvas: no
pyplot state, no display needed.
"""

from __future__ import annotations

import csv
import io
import math
import textwrap
from pathlib import Path

import numpy as np

from ..runtime.files import write_atomic
from .stats import force_thresholds, jamming_free_rate, pooled_trials
from .tables import method_label, terrain_label

METHOD_COLOURS = {
    "vertical_downward": "#7f7f7f", "fixed_action": "#393b79", "demos_scripted": "#8c564b",
    "demos_teleop": "#9467bd", "bc": "#bcbd22",
    "iql": "#1f77b4", "iql_finetuned": "#17becf", "general": "#ff7f0e", "general_finetuned": "#d62728",
}
TERRAIN_COLOURS = {
    "sand": "#e0b050", "pea_pebbles": "#7f7f7f", "marble_chips": "#1f77b4", "red_mulch": "#d62728",
    "wood_blocks": "#8c564b", "fragmented_rocks": "#2ca02c",
}
_FALLBACK = ("#e377c2", "#98df8a", "#c5b0d5", "#ffbb78", "#aec7e8", "#f7b6d2")
DEMOS = ("demos_scripted", "demos_teleop")
POLICIES = ("iql", "iql_finetuned", "general", "general_finetuned")  # learned RL policies
BAR_METHODS = (*DEMOS, *POLICIES)
CURVE_METHODS = ("vertical_downward", "fixed_action", *DEMOS, "bc", *POLICIES)
FILMSTRIP_METHODS = ("vertical_downward", "iql")  # columns: the plunge, then the row's learned policy
LEARNED_FILMSTRIP = ("iql", "iql_finetuned", "general_finetuned", "general")  # the first a terrain has
DPI = 110


class FigureSkipped(Exception):
    """A figure's inputs are missing or unreadable; the message says which and why."""


def method_colour(method: str) -> str:
    return METHOD_COLOURS.get(method) or _FALLBACK[sum(map(ord, method)) % len(_FALLBACK)]


def terrain_colour(terrain: str) -> str:
    return TERRAIN_COLOURS.get(terrain) or _FALLBACK[sum(map(ord, terrain)) % len(_FALLBACK)]


def _figure(width: float, height: float, layout: str | None = "constrained"):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width, height), layout=layout)
    FigureCanvasAgg(fig)
    return fig


def _save(fig, path: str | Path) -> Path:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=DPI)
    return write_atomic(path, buf.getvalue())


def _terrains(results: dict) -> list[str]:
    return list(dict.fromkeys([*results["terrains"]["training"], *results["terrains"]["held_out"]]))


def duration_force(results: dict, stats: dict, path: str | Path) -> Path:
    """Grouped bars per terrain: mean penetration duration (s) and mean contact force (N), +- std over trials."""
    terrains = [t for t in _terrains(results) if any(m in stats.get(t, {}) for m in BAR_METHODS)]
    methods = [m for m in BAR_METHODS if any(m in stats.get(t, {}) for t in terrains)]
    if not terrains or not {*DEMOS} & {*methods} or not {*POLICIES} & {*methods}:
        raise FigureSkipped("needs demonstration and RL-policy cells (demos_* and iql/general*); none in results")
    fig = _figure(max(7.0, 1.5 * len(terrains) + 2.5), 6.4)
    axes = fig.subplots(2, 1, sharex=True)
    width = 0.8 / len(methods)
    x = np.arange(len(terrains))
    quantities = (("duration_mean_s", "duration_ci_low_s", "duration_ci_high_s", "penetration duration (s)"),
                  ("contact_force_mean_N", "contact_force_ci_low_N", "contact_force_ci_high_N",
                   "mean contact force (N)"))
    for ax, (key, lo, hi, label) in zip(axes, quantities, strict=True):
        for j, m in enumerate(methods):
            cells = [stats.get(t, {}).get(m) for t in terrains]
            mean = np.array([np.nan if c is None or c[key] is None else c[key] for c in cells])
            low = np.array([np.nan if c is None or c[lo] is None else c[lo] for c in cells])
            high = np.array([np.nan if c is None or c[hi] is None else c[hi] for c in cells])
            err = np.nan_to_num(np.vstack([mean - low, high - mean]), nan=0.0).clip(min=0.0)
            ax.bar(x - 0.4 + width * (j + 0.5), mean, width, yerr=err, capsize=2, color=method_colour(m),
                   label=method_label(m), error_kw={"elinewidth": 0.8})
        ax.set_ylabel(label)
        ax.grid(axis="y", alpha=0.3)
    axes[0].set_title("Demonstrations vs RL policies\n(bars: mean; whiskers: 95% bootstrap interval of the "
                      "mean, as the claims use; duration over non-jammed trials)", fontsize=9)
    axes[1].set_xticks(x, [terrain_label(t) for t in terrains])
    axes[0].legend(fontsize="small", ncols=min(3, len(methods)))
    return _save(fig, path)


def _log_force_axis(ax) -> None:
    """A log force axis labelled 10, 20, 50, 100, ... in plain numbers."""
    from matplotlib.ticker import LogLocator, NullFormatter, ScalarFormatter

    ax.set_xscale("log")
    ax.xaxis.set_major_locator(LogLocator(base=10, subs=(1.0, 2.0, 5.0)))
    ax.xaxis.set_major_formatter(ScalarFormatter())
    ax.xaxis.set_minor_formatter(NullFormatter())


BAND_RESAMPLES = 500  # bootstrap resamples of a jamming-free-rate curve's band
BAND_SEED = 0  # fixed: the same results.json draws the same bands


def _jamming_free_band(trials: list[dict], grid: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, ...]:
    """Pointwise 95% percentile-bootstrap band of the jamming-free-rate curve over trials."""
    # A jammed trial never counts: give it an infinite force, then a curve is a sorted search.
    f = np.array([np.inf if t["jammed"] else t["max_contact_force_N"] for t in trials], dtype=float)
    curves = np.empty((BAND_RESAMPLES, grid.size))
    for k in range(BAND_RESAMPLES):
        drawn = np.sort(f[rng.integers(0, f.size, f.size)])
        curves[k] = np.searchsorted(drawn, grid, side="right") / f.size
    return np.percentile(curves, 2.5, axis=0), np.percentile(curves, 97.5, axis=0)


def jamming_free(results: dict, stats: dict, path: str | Path) -> Path:
    """Jamming-free rate vs the maximum contact force allowed: pooled over training terrains, and per terrain."""
    cells = results["cells"]
    terrains = [t for t in _terrains(results) if any(m in cells.get(t, {}) for m in CURVE_METHODS)]
    training = [t for t in results["terrains"]["training"] if t in terrains]
    methods = [m for m in CURVE_METHODS if any(m in cells.get(t, {}) for t in terrains)]
    if not methods:
        raise FigureSkipped("no trials of any method in results['cells']")
    all_trials = [c["trials"] for t in terrains for c in cells[t].values()]
    grid = force_thresholds(all_trials, 400)
    forces = np.array([tr["max_contact_force_N"] for trials in all_trials for tr in trials], dtype=float)
    log_x = bool((forces > 0).all() and forces.max() > 10 * forces.min())  # a jamming method dwarfs the rest
    if log_x:
        grid = np.geomspace(0.8 * forces.min(), 1.05 * forces.max(), 400)
    cols = min(3, len(terrains))
    rows = math.ceil(len(terrains) / cols)
    fig = _figure(4.6 + 3.0 * cols, max(4.2, 2.6 * rows))
    gs = fig.add_gridspec(rows, cols + 2)
    big = fig.add_subplot(gs[:, :2])
    rng = np.random.default_rng(BAND_SEED)
    for m in methods:
        trials = pooled_trials(cells, training, m)
        if trials:
            low, high = _jamming_free_band(trials, grid, rng)
            big.fill_between(grid, low, high, step="post", color=method_colour(m), alpha=0.15, lw=0)
            big.step(grid, jamming_free_rate(trials, grid), where="post", color=method_colour(m), lw=1.8,
                     label=f"{method_label(m)} (n={len(trials)})")
    big.set_title("Pooled over the training terrains", fontsize=10)
    big.set_xlabel("maximum contact force allowed (N)" + (", log scale" if log_x else ""))
    big.set_ylabel("jamming-free rate")
    big.set_ylim(-0.02, 1.02)
    big.grid(alpha=0.3, which="both")
    big.legend(fontsize="small", loc="upper center", bbox_to_anchor=(0.5, -0.13), ncols=2)
    if log_x:
        _log_force_axis(big)
    for i, t in enumerate(terrains):
        ax = fig.add_subplot(gs[i // cols, 2 + i % cols])
        for m in methods:
            if m in cells[t]:
                ax.step(grid, jamming_free_rate(cells[t][m]["trials"], grid), where="post",
                        color=method_colour(m), lw=1.2)
        ax.set_title(terrain_label(t) + (" (held out)" if t not in training else ""), fontsize=9)
        ax.set_ylim(-0.02, 1.02)
        if log_x:
            _log_force_axis(ax)
        ax.tick_params(labelsize=7)
        ax.grid(alpha=0.3)
        if i // cols == rows - 1:
            ax.set_xlabel("max force allowed (N)", fontsize=8)
        if i % cols == 0:
            ax.set_ylabel("jamming-free rate", fontsize=8)
    fig.suptitle("Jamming-free rate: fraction of trials not jammed whose max contact force stayed ≤ the limit "
                 f"(bands: 95% bootstrap over trials, {BAND_RESAMPLES} resamples)", fontsize=10)
    return _save(fig, path)


def read_curve_csv(path: str | Path) -> dict[str, np.ndarray]:
    """Columns of a training-curve CSV as float arrays (non-numeric cells become NaN); needs a 'step' column."""
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    if not rows or "step" not in rows[0]:
        raise ValueError(f"{path}: no rows, or no 'step' column (columns: {list(rows[0]) if rows else []})")

    def num(v: str | None) -> float:
        try:
            return float(v)
        except (TypeError, ValueError):
            return float("nan")

    return {k: np.array([num(r.get(k)) for r in rows]) for k in rows[0]}


def smooth(y: np.ndarray, window: int) -> np.ndarray:
    """Centred moving average over `window` points (no lag); NaNs are left out of each average."""
    y = np.asarray(y, dtype=float)
    if window <= 1 or y.size == 0:
        return y.copy()
    ok = np.isfinite(y)
    kernel = np.ones(window)
    total = np.convolve(np.where(ok, y, 0.0), kernel, mode="same")
    count = np.convolve(ok.astype(float), kernel, mode="same")
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(count > 0, total / count, np.nan)


SMOOTH_FRACTION = 0.04  # the moving-average window, as a fraction of a run's logged points


def _curve_group(name: str) -> tuple[str, str]:
    """(kind, terrain) of a training-curve name "stage/method/terrain/seedK" ("policies/iql/sand/seed0"
    -> ("iql", "sand")); names of another shape are their own kind, on no terrain."""
    parts = name.split("/")
    if len(parts) >= 3 and parts[-1].startswith("seed"):
        return parts[-3], parts[-2]
    return name, ""


# The losses each learner minimises: the curves a reader checks for convergence. The other
# columns of a curve CSV (value and advantage statistics, weights, learning rate) are
# diagnostics, read from the CSV; a CSV with none of these losses shows all its columns.
TRAINED_LOSSES = ("bc_loss", "value_loss", "critic_loss", "actor_loss", "traj_loss", "demo_loss")


def curve_panels(curves: dict[str, dict[str, np.ndarray]]) -> tuple[list[tuple[str, str]], list[str]]:
    """The figure's rows, (kind, loss), and its columns, terrains, in order of appearance."""
    rows: dict[tuple[str, str], None] = {}
    columns: dict[str, None] = {}
    for name, c in curves.items():
        kind, terrain = _curve_group(name)
        columns.setdefault(terrain)
        logged = [col for col in c if col != "step"]
        for loss in [col for col in logged if col in TRAINED_LOSSES] or logged:
            rows.setdefault((kind, loss))
    return list(rows), list(columns)


def training_curves(results: dict, out_dir: str | Path, path: str | Path, notes: list[str] | None = None) -> Path:
    """Small multiples: one row per (method, trained loss), one column per terrain; in each
    panel every training seed's smoothed curve as a thin line (its raw values fainter)."""
    from matplotlib.ticker import MaxNLocator, NullFormatter

    curves: dict[str, dict[str, np.ndarray]] = {}
    for name, rel in results["training_curves"].items():
        try:
            curves[name] = read_curve_csv(Path(out_dir) / rel)
        except (OSError, ValueError, csv.Error) as exc:
            if notes is not None:
                notes.append(f"training curve {name}: {exc}")
    if not curves:
        raise FigureSkipped("no readable training-curve CSV" + ("" if results["training_curves"]
                                                                 else " (results['training_curves'] is empty)"))
    rows, _ = curve_panels(curves)
    if not rows:
        raise FigureSkipped("the training-curve CSVs have no column besides 'step'")
    # Each curve's (kind, column). The shared trainings (the encoders, on no one terrain, and
    # the general policy on "all") share the first column: their rows then start at the left
    # edge like every other row.
    panel = {name: (kind, terrain or "all") for name, (kind, terrain) in
             ((name, _curve_group(name)) for name in curves)}
    order = {t: i for i, t in enumerate(_terrains(results))}
    cols = sorted(dict.fromkeys(col for _, col in panel.values()), key=lambda t: order.get(t, -1))
    # A fixed grid, not the constrained layout: its solver takes tens of seconds on a grid
    # of this size, and the panels' sizes are known.
    width = 2.3 * len(cols) + 1.0
    title = textwrap.wrap(f"Training curves: one thin line per training seed (faint: as logged; solid: centred "
                          f"moving average over {SMOOTH_FRACTION:.0%} of its points); log scale where a loss "
                          f"spans a decade", width=max(40, int(16 * width)))
    title_in = 0.45 + 0.17 * len(title)
    height = 1.7 * len(rows) + 0.55 + title_in
    fig = _figure(width, height, layout=None)
    fig.subplots_adjust(left=0.9 / width, right=1 - 0.15 / width, bottom=0.55 / height, top=1 - title_in / height,
                        wspace=0.35, hspace=0.45)
    axes = fig.subplots(len(rows), len(cols), squeeze=False)
    titled: set[str] = set()  # columns whose topmost drawn panel carries the terrain's name
    for i, (kind, loss) in enumerate(rows):
        colour = method_colour(kind) if kind in METHOD_COLOURS else "C0"
        labelled = False  # the row's leftmost drawn panel carries the method and loss
        for j, terrain in enumerate(cols):
            ax = axes[i, j]
            runs = [c for name, c in curves.items() if panel[name] == (kind, terrain) and loss in c]
            if not runs:
                ax.axis("off")
                continue
            values = []
            for c in runs:
                ax.plot(c["step"], c[loss], color=colour, lw=0.4, alpha=0.2)
                ax.plot(c["step"], smooth(c[loss], int(SMOOTH_FRACTION * len(c[loss]))), color=colour, lw=0.9)
                values.append(c[loss][np.isfinite(c[loss])])
            finite = np.concatenate(values)
            if finite.size and finite.min() > 0 and finite.max() > 10 * finite.min():
                ax.set_yscale("log")
                ax.yaxis.set_minor_formatter(NullFormatter())
            ax.tick_params(labelsize=6, which="both")
            ax.xaxis.set_major_locator(MaxNLocator(nbins=3))  # fine-tuning's 5-digit steps overlapped
            ax.grid(alpha=0.3)
            if terrain not in titled:
                ax.set_title("all training terrains" if terrain == "all" else terrain_label(terrain), fontsize=8)
                titled.add(terrain)
            if not labelled:
                ax.set_ylabel(f"{method_label(kind) if kind in METHOD_COLOURS else kind}\n{loss}", fontsize=7)
                labelled = True
    fig.supxlabel("training step", fontsize=8)
    fig.suptitle("\n".join(title), fontsize=9, y=1 - 0.1 / height, va="top")
    return _save(fig, path)


def _percent(fraction: float) -> str:
    """A variance share in percent with enough digits to tell 99.9 % from 100 % and 0.1 % from 0 %."""
    pct = 100.0 * fraction
    return f"{pct:.2f} %" if pct < 1.0 or pct > 99.0 else f"{pct:.1f} %"


def pca_2d(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Centred points projected on their first two principal axes (SVD) and those axes' variance fractions."""
    x = np.asarray(points, dtype=float)
    x = x - x.mean(axis=0)
    _, s, vt = np.linalg.svd(x, full_matrices=False)
    var = s**2
    frac = var / var.sum() if var.sum() > 0 else np.zeros_like(var)
    proj = x @ vt[:2].T
    if proj.shape[1] < 2:  # 1-D z: a zero second axis
        proj = np.column_stack([proj, np.zeros(len(x))])
        frac = np.append(frac, 0.0)
    return proj, frac[:2]


def z_demo_projection(results: dict, path: str | Path) -> Path:
    """The z_demo points (one per demo subset) on their first two principal components, coloured by terrain."""
    z = results.get("z_demo")
    if not z or len(z["points"]) < 2:
        raise FigureSkipped("results['z_demo'] is null or has fewer than 2 points")
    proj, frac = pca_2d(np.array(z["points"], dtype=float))
    fig = _figure(6.0, 4.8)
    ax = fig.subplots()
    for t in dict.fromkeys(z["terrains"]):
        idx = [i for i, tt in enumerate(z["terrains"]) if tt == t]
        ax.scatter(proj[idx, 0], proj[idx, 1], s=28, color=terrain_colour(t), label=terrain_label(t),
                   edgecolor="black", linewidth=0.4)
    acc, products, k = z.get("probe_accuracy"), z.get("products_probe_accuracy"), z.get("products_k")
    probe = "not measured" if acc is None else f"{acc:.2f} from one demo"
    if products is not None:  # its own line: one line of both overran the 6-inch figure
        probe += f",\n{products:.2f} from products of K = {k} (as the policy sees it)"
    ax.set_title(f"z_demo of {len(proj)} demonstration subsets, first two principal components\n"
                 f"terrain probe accuracy: {probe}", fontsize=9)
    ax.set_xlabel(f"PC1 ({_percent(frac[0])} of variance, dimensionless)")
    ax.set_ylabel(f"PC2 ({_percent(frac[1])} of variance, dimensionless)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize="small")
    return _save(fig, path)


def terrain_separation(points: np.ndarray, terrains: list[str], training: list[str]) -> dict[str, dict]:
    """How far each terrain's z_demo points lie from the training terrains' clusters.

    Distances are Euclidean in z_demo, in units of the training terrains' spread (the RMS
    distance of a training point to its own terrain's centroid). Per terrain: `own` (a
    training terrain's points to its own centroid), `nearest_other` (each point to the nearest
    centroid of another training terrain: for a held-out terrain, the nearest training
    terrain) and that terrain's name per point. A terrain whose points lie apart from every
    training cluster has nearest_other well above 1; one that a training cluster absorbs has
    it near or below 1.
    """
    z = np.asarray(points, dtype=float)
    t = np.asarray(terrains)
    train = [name for name in dict.fromkeys(training) if (t == name).any()]
    if not train:
        raise ValueError("terrain_separation needs points of at least one training terrain")
    centre = {name: z[t == name].mean(axis=0) for name in train}
    own = np.concatenate([np.linalg.norm(z[t == name] - centre[name], axis=1) for name in train])
    spread = float(np.sqrt(np.mean(own**2))) or 1.0
    out = {}
    for name in dict.fromkeys(t.tolist()):
        mine = z[t == name]
        others = [o for o in train if o != name]
        if not others:
            continue
        d = np.stack([np.linalg.norm(mine - centre[o], axis=1) for o in others], axis=1) / spread
        out[name] = {"training": name in train,
                     "own": (np.linalg.norm(mine - centre[name], axis=1) / spread).tolist() if name in train else None,
                     "nearest_other": d.min(axis=1).tolist(),
                     "nearest_terrain": [others[i] for i in d.argmin(axis=1)]}
    return out


def z_demo_separation(results: dict, path: str | Path) -> Path:
    """Per terrain, each demo's z_demo distance to the nearest other training terrain's centroid
    (and, for a training terrain, to its own), in units of the training clusters' spread: does the
    held-out terrain lie apart from the terrains the policy was trained on?"""
    z = results.get("z_demo")
    if not z or len(z["points"]) < 2:
        raise FigureSkipped("results['z_demo'] is null or has fewer than 2 points")
    training = list(results["terrains"]["training"])
    if len(set(z["terrains"]) & set(training)) < 2:
        raise FigureSkipped("z_demo has points of fewer than 2 training terrains: no cluster to lie apart from")
    sep = terrain_separation(np.array(z["points"], dtype=float), list(z["terrains"]), training)
    names = list(sep)
    fig = _figure(6.4, 0.5 * len(names) + 1.8)
    ax = fig.subplots()
    rng = np.random.default_rng(0)
    for row, name in enumerate(names):
        s = sep[name]
        near = np.array(s["nearest_other"])
        label = "to the nearest other training terrain" if row == 0 else None
        ax.scatter(near, row + 0.12 + rng.uniform(-0.06, 0.06, near.size), s=14, color=terrain_colour(name),
                   edgecolor="black", linewidth=0.3, label=label)
        if s["own"] is not None:
            own = np.array(s["own"])
            ax.scatter(own, row - 0.18 + rng.uniform(-0.05, 0.05, own.size), s=10, marker="x", color="grey",
                       linewidth=0.8, label="to its own centroid" if row == 0 else None)
        ax.text(near.max() * 1.02 if near.size else 0, row + 0.12, f" median {np.median(near):.1f}", va="center",
                fontsize=7)
    ax.axvline(1.0, color="black", linewidth=0.8, linestyle="--")
    ax.set_yticks(range(len(names)), [terrain_label(n) + ("" if sep[n]["training"] else "\n(held out)")
                                       for n in names])
    ax.invert_yaxis()
    ax.set_xlabel("distance in z_demo / the training terrains' spread\n(RMS distance to own centroid)")
    ax.set_title("Does each demo's z_demo lie apart from the other terrains' clusters?\n"
                 "one point per demo; dashed: one spread", fontsize=9)
    ax.grid(alpha=0.3, axis="x")
    # Below the axes: inside, it covered the held-out terrain's median.
    fig.legend(*ax.get_legend_handles_labels(), fontsize="small", loc="outside lower center", ncol=2)
    return _save(fig, path)


def filmstrips(results: dict, out_dir: str | Path, path: str | Path, notes: list[str] | None = None) -> Path:
    """One row per terrain: the vertical_downward and learned-policy (iql) pictures; missing ones say so."""
    import matplotlib.image as mpimg

    strips = results["filmstrips"]
    terrains = [t for t in _terrains(results) if t in strips] + [t for t in strips if t not in _terrains(results)]
    images: dict[tuple[str, str], np.ndarray | str] = {}
    learned = {t: next((m for m in LEARNED_FILMSTRIP if m in strips[t]), "iql") for t in terrains}
    for t in terrains:
        for m in ("vertical_downward", learned[t]):
            rel = strips[t].get(m)
            if rel is None:
                images[t, m] = "not recorded"
                continue
            try:
                images[t, m] = mpimg.imread(Path(out_dir) / rel, format="png")
            except (OSError, ValueError, SyntaxError) as exc:
                images[t, m] = f"missing: {rel}"
                if notes is not None:
                    notes.append(f"filmstrip {t}/{m}: cannot read {rel} ({type(exc).__name__})")
    if not any(isinstance(v, np.ndarray) for v in images.values()):
        raise FigureSkipped("no readable filmstrip picture" + ("" if strips else " (results['filmstrips'] is empty)"))
    first = next(v for v in images.values() if isinstance(v, np.ndarray))
    aspect = first.shape[0] / first.shape[1]  # height / width of the pictures
    fig = _figure(10.0, len(terrains) * min(4.0, max(1.2, 5.0 * aspect)) + 0.6)
    axes = fig.subplots(len(terrains), len(FILMSTRIP_METHODS), squeeze=False)
    for i, t in enumerate(terrains):
        for j, m in enumerate(("vertical_downward", learned[t])):
            ax = axes[i, j]
            img = images[t, m]
            if isinstance(img, np.ndarray):
                ax.imshow(img)
            else:
                ax.text(0.5, 0.5, img, ha="center", va="center", fontsize=9, transform=ax.transAxes)
            ax.set_xticks([])
            ax.set_yticks([])
            ax.set_title(method_label(m), fontsize=9)  # per panel: rows can show different policies
            if j == 0:
                ax.set_ylabel(terrain_label(t), fontsize=10)
    fig.suptitle("Filmstrips: vertical downward vs the learned policy, per terrain", fontsize=10)
    return _save(fig, path)
