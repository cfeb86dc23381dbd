"""`excavrl data summary`: per-dataset statistics, histograms, and a table for the terminal.

`summarize` reads every per-(terrain, source) dataset of a data folder (a damaged one is
rebuilt from staging first, its files kept aside: `store.sync_dataset`) and writes
`summary.json` and three PNG figures (returns, episode lengths, maximum contact force:
one panel per terrain, the sources overlaid). Combined datasets are counted, not
re-analysed: they are unions of the per-source ones.
"""

from __future__ import annotations

import io
from collections.abc import Callable
from pathlib import Path

import numpy as np

from ..terrains import terrain_names
from .episodes import SOURCES, Episode
from .store import (
    SCHEMA_VERSION,
    DamagedDatasetError,
    DataDirLike,
    as_data_dir,
    check_writable,
    list_datasets,
    load_episodes,
    open_dataset,
    parse_dataset_id,
    read_metadata,
    sync_dataset,
)

SUMMARY_FILE = "summary.json"
PLOTS = {  # file -> (per-episode quantity, axis label)
    "returns.png": ("return", "episode return"),
    "lengths.png": ("length", "episode length (agent steps)"),
    "max_contact_force.png": ("max_contact_force_N", "maximum contact force (N)"),
}


def episode_stats(episodes: list[Episode]) -> dict:
    """The statistics of one dataset's episodes (rates in [0, 1]; forces in N)."""
    returns = np.array([ep.episode_return for ep in episodes])
    lengths = np.array([ep.length for ep in episodes], dtype=float)
    forces = np.array([float(np.max(ep.infos["max_contact_force_N"])) for ep in episodes])
    return {
        "episodes": len(episodes),
        "transitions": int(lengths.sum()),
        "success_rate": float(np.mean([ep.success for ep in episodes])),
        "jam_rate": float(np.mean([ep.jammed for ep in episodes])),
        "return_mean": float(returns.mean()),
        "return_std": float(returns.std()),
        "return_min": float(returns.min()),
        "return_max": float(returns.max()),
        "length_mean": float(lengths.mean()),
        "length_std": float(lengths.std()),
        "max_contact_force_mean_N": float(forces.mean()),
        "max_contact_force_max_N": float(forces.max()),
    }


def summarize(data_dir: DataDirLike, out_dir: str | Path,
              progress: Callable[[str], None] | None = None) -> dict:
    """Statistics of every dataset in `data_dir`; writes summary.json and the PNGs into `out_dir`.

    `progress(dataset_id)` is called before each dataset is read (reading ~600 episodes
    takes seconds). Returns what summary.json holds.
    """
    from ..runtime.files import write_json_atomic
    from ..runtime.provenance import versions

    dd = as_data_dir(data_dir)
    out_dir = check_writable(out_dir)
    datasets, combined, per_episode = [], [], {}
    for ds_id in sorted(list_datasets(dd), key=_dataset_order):
        terrains, sources = parse_dataset_id(ds_id)
        if len(terrains) > 1 or len(sources) > 1:
            _repaired(open_dataset, ds_id, dd)
            meta = read_metadata(ds_id, dd)
            combined.append({"dataset_id": ds_id, "terrains": meta["excavrl_terrains"],
                             "sources": meta["excavrl_sources"], "episodes": meta["total_episodes"],
                             "transitions": meta["total_steps"]})
            continue
        if progress is not None:
            progress(ds_id)
        episodes = _repaired(load_episodes, ds_id, dd)
        if not episodes:
            continue
        datasets.append({"dataset_id": ds_id, "terrain": terrains[0], "source": sources[0],
                         **episode_stats(episodes)})
        per_episode[(terrains[0], sources[0])] = {
            "return": np.array([ep.episode_return for ep in episodes]),
            "length": np.array([ep.length for ep in episodes], dtype=float),
            "max_contact_force_N": np.array([float(np.max(ep.infos["max_contact_force_N"])) for ep in episodes]),
        }
    plots = {}
    if per_episode:
        for name, (quantity, label) in PLOTS.items():
            plots[quantity] = str(_histograms(per_episode, quantity, label, out_dir / name))
    summary = {"excavrl_schema_version": SCHEMA_VERSION, "data_dir": str(dd.root), "datasets": datasets,
               "combined": combined, "plots": plots, "versions": versions()}
    write_json_atomic(out_dir / SUMMARY_FILE, summary)
    return summary


def _repaired(read: Callable, ds_id: str, dd):
    """`read(ds_id, dd)`; a damaged dataset is first rebuilt from staging (`sync_dataset` moves the damaged
    files aside and warns), and stays an error only when nothing is staged to rebuild it from."""
    try:
        return read(ds_id, dd)
    except DamagedDatasetError:
        if sync_dataset(dd, ds_id) is None:
            raise
        return read(ds_id, dd)


def _dataset_order(ds_id: str) -> tuple:
    """Per-source datasets by terrain (registration order) and source, then the combined ones."""
    terrains, sources = parse_dataset_id(ds_id)
    if len(terrains) > 1 or len(sources) > 1:
        return (1, 0, 0, ds_id)
    names = terrain_names()
    return (0, names.index(terrains[0]) if terrains[0] in names else len(names), SOURCES.index(sources[0]), ds_id)


def _histograms(per_episode: dict, quantity: str, label: str, path: Path) -> Path:
    """One panel per terrain, the sources overlaid on shared bins; written atomically."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    terrains = list(dict.fromkeys(t for t, _ in per_episode))
    cols = min(3, len(terrains))
    rows = -(-len(terrains) // cols)
    fig = Figure(figsize=(4.2 * cols, 3.2 * rows), layout="constrained")
    FigureCanvasAgg(fig)
    for i, terrain in enumerate(terrains):
        ax = fig.add_subplot(rows, cols, i + 1)
        values = {s: v[quantity] for (t, s), v in per_episode.items() if t == terrain}
        everything = np.concatenate(list(values.values()))
        lo, hi = float(everything.min()), float(everything.max())
        hi = hi if hi > lo else lo + 1.0
        if np.abs(everything).max() > 100 * max(float(np.median(np.abs(everything))), 1.0):
            # Jams cost ~100x a normal episode's return: bins even in sign(x) log10(1 + |x|).
            f = np.linspace(_symlog(lo), _symlog(hi), 31)
            bins = np.sign(f) * (10 ** np.abs(f) - 1)
            ax.set_xscale("symlog", linthresh=1.0)
        else:
            bins = np.linspace(lo, hi, 21)
        for source, v in values.items():
            ax.hist(v, bins=bins, alpha=0.55, label=f"{source} (n={len(v)})")
        ax.set_title(terrain)
        ax.set_xlabel(label)
        ax.set_ylabel("episodes")
        ax.legend(fontsize="small")
    from ..runtime.files import write_atomic

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    return write_atomic(path, buf.getvalue())


def _symlog(x: float) -> float:
    return float(np.sign(x) * np.log10(1.0 + abs(x)))


def summary_table(summary: dict):
    """The per-dataset statistics of `summarize` as a rich Table (one row per terrain and source)."""
    from rich.markup import escape
    from rich.table import Table

    table = Table(title=escape(f"Datasets in {summary['data_dir']}"))
    for name, justify in (("terrain", "left"), ("source", "left"), ("episodes", "right"), ("steps", "right"),
                          ("success", "right"), ("jammed", "right"), (escape("return mean +- std [min, max]"), "right"),
                          ("length", "right"), ("max force mean / max (N)", "right")):
        table.add_column(name, justify=justify)
    for d in summary["datasets"]:
        table.add_row(d["terrain"], d["source"], str(d["episodes"]), str(d["transitions"]),
                      f"{d['success_rate']:.0%}", f"{d['jam_rate']:.0%}",
                      f"{d['return_mean']:.1f} +- {d['return_std']:.1f} [{d['return_min']:.1f}, "
                      f"{d['return_max']:.1f}]",
                      f"{d['length_mean']:.1f} +- {d['length_std']:.1f}",
                      f"{d['max_contact_force_mean_N']:.1f} / {d['max_contact_force_max_N']:.1f}")
    if not summary["datasets"]:
        table.caption = "No datasets yet: collect with `excavrl collect` or import with `excavrl import`."
    elif summary.get("combined"):
        table.caption = "Combined: " + ", ".join(f"{c['dataset_id']} ({c['episodes']} episodes)"
                                                 for c in summary["combined"])
    return table
