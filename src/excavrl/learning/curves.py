"""Training curves: one CSV row per logged step, and a PNG of every column against the step."""

from __future__ import annotations

import csv
import io
import math
from pathlib import Path

from ..runtime.files import write_atomic


class CurveLog:
    """Appends rows {step, name: value} to a CSV; resuming drops rows after the resumed step.

    The columns are fixed by the first row written (or the existing file's header).
    """

    def __init__(self, path: str | Path, resume_step: int | None = None):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.columns: list[str] | None = None
        if resume_step is not None and self.path.exists():
            with open(self.path, newline="") as f:
                rows = list(csv.DictReader(f))
            if rows:
                self.columns = list(rows[0].keys())
            keep = [r for r in rows if int(r["step"]) <= resume_step]
            self._rewrite(keep)
        elif self.path.exists():
            self.path.unlink()

    def _rewrite(self, rows: list[dict]) -> None:
        buf = io.StringIO(newline="")
        if self.columns:
            w = csv.DictWriter(buf, fieldnames=self.columns)
            w.writeheader()
            w.writerows(rows)
        write_atomic(self.path, buf.getvalue())

    def write(self, step: int, values: dict[str, float]) -> None:
        row = {"step": step, **{k: v if isinstance(v, int) else float(v) for k, v in values.items()}}
        new = self.columns is None
        if new:
            self.columns = list(row)
        elif list(row) != self.columns:
            missing = sorted(set(self.columns) ^ set(row))
            raise ValueError(f"{self.path}: row columns differ from the header ({', '.join(missing)}).")
        with open(self.path, "a", newline="") as f:
            w = csv.DictWriter(f, fieldnames=self.columns)
            if new:
                w.writeheader()
            w.writerow(row)


def read_curves(path: str | Path) -> dict[str, list[float]]:
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    if not rows:
        return {}
    return {k: [float(r[k]) for r in rows] for k in rows[0]}


def plot_curves(csv_path: str | Path, png_path: str | Path, title: str = "") -> Path | None:
    """Every column of the CSV against its step, one small panel each (None if the CSV is empty)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    data = read_curves(csv_path)
    names = [k for k in data if k != "step"]
    if not names:
        return None
    cols = min(4, len(names))
    rows = math.ceil(len(names) / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(3.2 * cols, 2.4 * rows), squeeze=False)
    for ax, name in zip(axes.flat, names, strict=False):
        ax.plot(data["step"], data[name], lw=1.0)
        ax.set_title(name, fontsize=8)
        ax.tick_params(labelsize=7)
        if name.endswith("loss") and all(v > 0 for v in data[name]):
            ax.set_yscale("log")
    for ax in list(axes.flat)[len(names):]:
        ax.axis("off")
    if title:
        fig.suptitle(title, fontsize=9)
    fig.subplots_adjust(left=0.06, right=0.98, bottom=0.06, top=0.9 if title else 0.95, hspace=0.55, wspace=0.35)
    png_path = Path(png_path)
    fig.savefig(png_path, dpi=110)
    plt.close(fig)
    return png_path
