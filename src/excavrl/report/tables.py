"""Tables 2 and 3 of the paper, from the cell statistics of `excavrl.report.stats`.

Layout (both tables): one block of rows per terrain (the training terrains, then the
held-out ones), one column per method, and in each block one row per quantity:

    return       mean +- std over trials (the paper's cell); "†" where most trials jammed
                 (the paper writes "Jamming" there)
    return 95% CI  the bootstrap interval of the mean (stats.bootstrap_ci)
    return IQM [95% CI]  the interquartile mean and its stratified bootstrap interval: what
                 the verdicts' aggregate is, one outlier (a jam) cannot swing it
    paper        the paper's real-robot value for the same cell, "–" where it has none
    duration (s) mean +- std over the non-jammed trials; "(n=k)" when some jammed
    contact force (N)  mean +- std over all trials of each trial's mean contact force
    success, jammed    counts k/n

Table 2: vertical_downward, demonstrations (scripted, teleop), BC, IQL, IQL fine-tuned
(the paper's rows: policies pi_j learned on their own terrain's dataset). Table 3: the
general policy and its fine-tuned version against demonstrations and vertical downward.
A cell a method has no trials on (BC on fragmented_rocks) reads "–". Each table is written
as Markdown (what the report shows) and as a long-format CSV (one row per terrain and
method present, every number unrounded) by `write_table`, atomically.
"""

from __future__ import annotations

import csv
import html
import io
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from ..runtime.files import write_atomic

# Every method a reproduction can evaluate, in the tables' column order.
METHODS = ("vertical_downward", "fixed_action", "demos_scripted", "demos_teleop", "bc", "iql", "iql_finetuned",
           "general", "general_finetuned")
TABLE2_METHODS = ("vertical_downward", "fixed_action", "demos_scripted", "demos_teleop", "bc", "iql",
                  "iql_finetuned")
TABLE3_METHODS = ("vertical_downward", "fixed_action", "demos_scripted", "demos_teleop", "general",
                  "general_finetuned")

METHOD_LABELS = {
    "vertical_downward": "Vertically downward",
    "fixed_action": "Best fixed action",
    "demos_scripted": "Demos: scripted",
    "demos_teleop": "Demos: teleop",
    "bc": "Behavioral cloning",
    "iql": "Offline RL π_j (IQL)",
    "iql_finetuned": "Fine-tuned π_j",
    "general": "General policy π̄",
    "general_finetuned": "Fine-tuned π̄",
    "iql_no_encoders": "π_j without encoders",
    "general_no_encoders": "π̄ without encoders",
    "iql_unjammed_scale": "π_j, unjammed reward scale",
    "iql_no_reward_scale": "π_j, unscaled rewards",
    "general_unjammed_scale": "π̄, unjammed reward scale",
    "iql_prior_latent_scale": "π_j, latents on the prior's scale",
    "general_prior_latent_scale": "π̄, latents on the prior's scale",
    "general_zero_z_demo": "π̄, z_demo zeroed",
    "general_other_z_demo": "π̄, another terrain's z_demo",
}
TERRAIN_LABELS = {
    "sand": "Sand", "pea_pebbles": "Pea pebbles", "marble_chips": "Marble chips", "red_mulch": "Red mulch",
    "wood_blocks": "Wood blocks", "fragmented_rocks": "Fragmented rocks",
}

# The paper's Tables 2 and 3 (real robot, 10 trials a cell): return mean, std; "Jamming" for vertical downward.
PAPER_RETURNS: dict[str, dict[str, tuple[float, float] | str]] = {
    "vertical_downward": {t: "Jamming" for t in TERRAIN_LABELS},
    "bc": {"sand": (-48.90, 11.06), "pea_pebbles": (-35.40, 6.72), "marble_chips": (-45.23, 10.08),
           "red_mulch": (-30.20, 9.96), "wood_blocks": (-25.52, 7.82)},
    "iql": {"sand": (-39.23, 9.30), "pea_pebbles": (-30.63, 5.49), "marble_chips": (-35.39, 15.12),
            "red_mulch": (-26.84, 6.54), "wood_blocks": (-22.20, 7.94)},
    "iql_finetuned": {"sand": (-26.76, 4.60), "pea_pebbles": (-28.83, 2.50), "marble_chips": (-30.58, 3.30),
                      "red_mulch": (-27.03, 3.96), "wood_blocks": (-24.53, 7.09)},
    "general": {"sand": (-28.51, 7.02), "pea_pebbles": (-32.37, 7.72), "marble_chips": (-36.14, 9.46),
                "red_mulch": (-57.90, 25.94), "wood_blocks": (-25.37, 8.32), "fragmented_rocks": (-40.17, 11.17)},
    "general_finetuned": {"sand": (-26.07, 3.48), "pea_pebbles": (-29.50, 4.01), "marble_chips": (-31.11, 7.29),
                          "red_mulch": (-23.02, 5.81), "wood_blocks": (-23.98, 6.60),
                          "fragmented_rocks": (-37.05, 10.81)},
}
PAPER_NOTE = ("Paper: the real-robot values of the paper's Table 2/3. Its Table 2 marks vertical downward "
              "'Jamming' on all six terrains, while its text says 5 of 6 jam (sand does not).")
MOSTLY_JAMMED = 0.5  # a return gets "†" when at least this fraction of its trials jammed

CSV_FIELDS = ("table", "terrain", "method", "n", "n_train_seeds", "return_mean", "return_std", "return_iqm",
              "return_iqm_ci_low", "return_iqm_ci_high",
              "return_ci_low", "return_ci_high", "return_ci_method", "success_rate", "jam_rate", "n_jammed",
              "duration_n", "duration_mean_s", "duration_std_s", "contact_force_mean_N", "contact_force_std_N",
              "max_contact_force_max_N", "paper_return_mean", "paper_return_std")


def method_label(method: str) -> str:
    return METHOD_LABELS.get(method, method)


def terrain_label(terrain: str) -> str:
    return TERRAIN_LABELS.get(terrain, terrain.replace("_", " ").capitalize())


@dataclass(frozen=True)
class Table:
    """A table for display (blocks of rows per terrain) and its unrounded records for CSV."""

    name: str  # file stem: "table2" or "table3"
    title: str
    header: tuple[str, ...]  # "Terrain", "Metric", one label per method
    blocks: tuple[tuple[str, tuple[tuple[str, ...], ...]], ...]  # (terrain label, rows of (metric, *cells))
    records: tuple[dict, ...]  # one per (terrain, method) present, keys CSV_FIELDS
    notes: tuple[str, ...]

    def markdown(self) -> str:
        lines = [f"### {self.title}", "", "| " + " | ".join(self.header) + " |",
                 "|" + "|".join(["---", "---"] + ["---:"] * (len(self.header) - 2)) + "|"]
        for terrain, rows in self.blocks:
            for i, row in enumerate(rows):
                lines.append("| " + " | ".join([f"**{terrain}**" if i == 0 else "", *row]) + " |")
        lines += [""] + [f"{note}  " for note in self.notes]
        return "\n".join(lines).rstrip() + "\n"

    def html(self) -> str:
        e = html.escape
        out = [f"<h3>{e(self.title)}</h3>", "<table>", "<thead><tr>"
               + "".join(f"<th>{e(h)}</th>" for h in self.header) + "</tr></thead>", "<tbody>"]
        for terrain, rows in self.blocks:
            for i, row in enumerate(rows):
                first = f'<th rowspan="{len(rows)}">{e(terrain)}</th>' if i == 0 else ""
                out.append(f'<tr class="{"first" if i == 0 else ""}">{first}<td class="metric">{e(row[0])}</td>'
                           + "".join(f"<td>{e(c)}</td>" for c in row[1:]) + "</tr>")
        out += ["</tbody>", "</table>"] + [f'<p class="note">{e(n)}</p>' for n in self.notes]
        return "\n".join(out) + "\n"

    def csv(self) -> str:
        buf = io.StringIO()
        w = csv.DictWriter(buf, fieldnames=CSV_FIELDS, lineterminator="\n")
        w.writeheader()
        w.writerows(self.records)
        return buf.getvalue()


def _pm(mean: float | None, std: float | None, digits: int) -> str:
    return "–" if mean is None else f"{mean:.{digits}f} ± {std:.{digits}f}"


def _paper(method: str, terrain: str) -> str:
    v = PAPER_RETURNS.get(method, {}).get(terrain)
    if v is None:
        return "–"
    return v if isinstance(v, str) else f"{v[0]:.2f} ± {v[1]:.2f}"


def _cells(s: dict | None, method: str, terrain: str) -> list[str]:
    """The display strings of one method's column in one terrain block (rows as in the module docstring)."""
    paper = _paper(method, terrain)
    if s is None or s["n"] == 0:
        return ["–", "–", "–", paper, "–", "–", "–", "–"]
    ret = _pm(s["return_mean"], s["return_std"], 2) + (" †" if s["jam_rate"] >= MOSTLY_JAMMED else "")
    if s["return_ci_low"] is None:
        ci = "–"
    else:
        ci = f"[{s['return_ci_low']:.2f}, {s['return_ci_high']:.2f}]"
        ci += " ¹" if s["return_ci_method"].startswith("bootstrap over trials only") else ""
    iqm = "–" if s["return_iqm"] is None else f"{s['return_iqm']:.2f}"
    if s.get("return_iqm_ci_low") is not None:
        iqm += f" [{s['return_iqm_ci_low']:.2f}, {s['return_iqm_ci_high']:.2f}]"
    if s["duration_n"] == 0:
        dur = "– (all jammed)"
    else:
        dur = _pm(s["duration_mean_s"], s["duration_std_s"], 2) + (f" (n={s['duration_n']})"
                                                                   if s["duration_n"] < s["n"] else "")
    n_success = round(s["success_rate"] * s["n"])
    return [ret, ci, iqm, paper, dur, _pm(s["contact_force_mean_N"], s["contact_force_std_N"], 1),
            f"{n_success}/{s['n']}", f"{s['n_jammed']}/{s['n']}"]


ROW_NAMES = ("return (mean ± std)", "return 95% CI", "return IQM [95% CI]", "paper (real robot)", "duration (s)",
             "contact force (N)", "success", "jammed")


def _record(table: str, terrain: str, method: str, s: dict) -> dict:
    paper = PAPER_RETURNS.get(method, {}).get(terrain)
    paper_mean, paper_std = paper if isinstance(paper, tuple) else ("", "")
    rec = {k: s.get(k) for k in CSV_FIELDS if k in s}
    rec.update(table=table, terrain=terrain, method=method, paper_return_mean=paper_mean,
               paper_return_std=paper_std)
    return {k: "" if rec.get(k) is None else rec[k] for k in CSV_FIELDS}


def build_table(name: str, title: str, methods: Sequence[str], terrains: Sequence[str],
                stats: dict[str, dict[str, dict]], notes: Sequence[str] = ()) -> Table:
    """A table of `methods` (columns) over `terrains` (row blocks) from stats[terrain][method]."""
    blocks, records = [], []
    for terrain in terrains:
        columns = [_cells(stats.get(terrain, {}).get(m), m, terrain) for m in methods]
        rows = tuple((metric, *(col[i] for col in columns)) for i, metric in enumerate(ROW_NAMES))
        blocks.append((terrain_label(terrain), rows))
        records += [_record(name, terrain, m, stats[terrain][m]) for m in methods
                    if m in stats.get(terrain, {}) and stats[terrain][m]["n"] > 0]
    all_notes = ["mean ± std over trials; duration over non-jammed trials; contact force: mean over all trials "
                 "of each trial's mean contact force.",
                 "Every column ran on the same evaluation seeds (paired), the demos too: the scripted demonstrator "
                 "and the simulated operator, run there (not the datasets' episodes).",
                 f"† at least {MOSTLY_JAMMED:.0%} of the trials jammed (the paper writes 'Jamming').",
                 "¹ one training seed: the interval resamples trials only (seed-to-seed variation not captured).",
                 PAPER_NOTE, *notes]
    return Table(name, title, ("Terrain", "Metric", *(method_label(m) for m in methods)), tuple(blocks),
                 tuple(records), tuple(all_notes))


def _terrains(results: dict) -> list[str]:
    return list(dict.fromkeys([*results["terrains"]["training"], *results["terrains"]["held_out"]]))


def table2(results: dict, stats: dict[str, dict[str, dict]]) -> Table:
    """Paper Table 2: per-terrain policies pi_j (BC, IQL, IQL fine-tuned) against the baselines."""
    return build_table("table2", "Table 2: policies learned on their own terrain's dataset", TABLE2_METHODS,
                       _terrains(results), stats,
                       ["No BC / IQL cells on held-out terrains: no offline dataset is collected there."])


def table3(results: dict, stats: dict[str, dict[str, dict]]) -> Table:
    """Paper Table 3: the general policy (all training datasets) and its fine-tuned version, held-out terrain incl."""
    return build_table("table3", "Table 3: one general policy learned on all training datasets", TABLE3_METHODS,
                       _terrains(results), stats)


def table4(results: dict, stats: dict[str, dict[str, dict]]) -> Table | None:
    """The ablations (learning.ablations) beside the policies they ablate, with the paired
    difference full - ablation per terrain in the notes; None when the run has none."""
    from ..learning.ablations import ABLATIONS
    from .stats import paired_difference

    names = [m for m in results["methods"] if m in ABLATIONS]
    if not names:
        return None
    methods = []
    for kind in ("iql", "general"):
        mine = [n for n in names if ABLATIONS[n].kind == kind]
        methods += [kind, *mine] if mine else []
    notes = []
    for name in names:
        base = ABLATIONS[name].kind
        for t in _terrains(results):
            cells = results["cells"].get(t, {})
            if base in cells and name in cells:
                p = paired_difference(cells[base]["trials"], cells[name]["trials"])
                if p is not None and len(p["seeds"]) > 1:
                    notes.append(f"{method_label(base)} − {name} on {terrain_label(t)}: paired IQM "
                                 f"{p['iqm']:+.2f} [{p['iqm_ci_low']:+.2f}, {p['iqm_ci_high']:+.2f}] over "
                                 f"{len(p['seeds'])} seeds (> 0: the ablated part helps).")
    return build_table("table4", "Table 4: ablations, each beside the policy it ablates", methods,
                       _terrains(results), stats, notes)


def write_table(table: Table, out_dir: str | Path) -> list[Path]:
    """`<out_dir>/<name>.md` and `<name>.csv`, each written atomically; returns both paths."""
    out_dir = Path(out_dir)
    return [write_atomic(out_dir / f"{table.name}.md", table.markdown()),
            write_atomic(out_dir / f"{table.name}.csv", table.csv())]
