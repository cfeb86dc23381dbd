"""What the check and benchmark commands print: their reports as terminal tables."""

from __future__ import annotations

from rich.markup import escape

from ..runtime.tables import text_table


def _g(v) -> str:
    return f"{v:.3g}" if isinstance(v, float) else str(v)


def _mm(q) -> str:
    return "-" if q is None else " / ".join(f"{1000 * v:.0f}" for v in q)


def check_sim_tables(report: dict, episodes: int) -> list:
    """`excavrl check-sim`: the phenomena, where the plunge halts, the acceptance targets, and
    the comparison with an earlier report when there is one."""
    cols = ["vertical_downward_jam_rate", "scripted_success_rate", "scripted_jam_rate", "scripted_mean_steps",
            "scripted_return_mean", "scripted_return_std", "mean_max_contact_force_N", "realtime_factor",
            "unstable_episodes"]
    rows = report["terrains"].items()
    tables = [
        text_table(f"check-sim ({episodes} episodes per policy)", ["terrain", *[c.replace("_", " ") for c in cols]],
                   [(t, *[_g(row[c]) for c in cols]) for t, row in rows]),
        text_table("where the plunge halts (mm; 5th / 50th / 95th percentile)",
                   ("terrain", "halt depth", "teeth to the rigid bottom at the halt", "bed under the target plane",
                    "median particle"),
                   [(t, _mm(row["plunge_halt_depth_m_q05_50_95"]), _mm(row["plunge_halt_floor_distance_m_q05_50_95"]),
                     _mm(row["target_floor_distance_m_q05_50_95"]), f"{1000 * row['median_particle_size_m']:.0f}")
                    for t, row in rows]),
        text_table("the testbed's acceptance targets", ("target", "measured", "met"),
                   [(escape(r["target"]), escape(r["measured"]),
                     {True: "yes", False: "no", None: "not measured"}[r["met"]]) for r in report["targets"]]),
    ]
    if "compare" in report:
        tables.append(text_table(
            f"before ({escape(report['compare']['before'])}) and after, 95% intervals",
            ("terrain", "phenomenon", "before", "after", "intervals"),
            [(r["terrain"], r["phenomenon"], r["before"], r["after"],
              {True: "disjoint", False: "overlap", None: "-"}[r["separated"]]) for r in report["compare"]["rows"]]))
    return tables


def bench_sim_tables(report: dict) -> list:
    """`excavrl bench sim`: the factors per terrain, and beside a reference report when given."""
    cols = ["realtime_factor", "realtime_factor_cpu", "ms_per_physics_step", "mj_step_share", "collision_share",
            "solver_share", "mean_contacts", "dynamic_particles", "peak_rss_MB"]
    tables = [text_table("bench sim (one core)", ["terrain", *[c.replace("_", " ") for c in cols]],
                         [(t, *["-" if row[c] is None else f"{row[c]:.3g}" for c in cols])
                          for t, row in report["terrains"].items()])]
    if "compare" in report:
        cmp = report["compare"]
        ref_cpu = (cmp["reference_hardware"] or {}).get("cpu_model")
        note = ("" if ref_cpu == report["hardware"]["cpu_model"] else
                " (the reference does not name its hardware)" if ref_cpu is None else
                f" (the reference ran on {ref_cpu}: the factors are not comparable)")
        keys = ("reference_realtime_factor_cpu", "realtime_factor_cpu", "speedup")
        tables.append(text_table(
            f"real-time factor per CPU second: {escape(cmp['reference'])} against this run" + escape(note),
            ("terrain", "reference", "this run", "speedup"),
            [(t, *["-" if row[k] is None else f"{row[k]:.3g}" for k in keys]) for t, row in cmp["terrains"].items()]))
    return tables


def bench_beds_table(report: dict, still_seconds: float):
    """`excavrl bench beds`: settling cost and the still-bed test per terrain."""
    def q(values, scale: float, digits: int) -> str:
        return " / ".join(f"{scale * v:.{digits}f}" for v in values)

    return text_table(
        f"bench beds (still bed: {still_seconds:g} s untouched)",
        ("terrain", "settle CPU s / bed", "particles / bed", "fill mm", "surface std mm",
         "linear speed mm/s q50/99/max", "angular rad/s q50/99/max", "drift mm q50/99/max"),
        [(t, f"{r['settle_cpu_s_per_bed']:.1f}", f"{r['particles_per_bed']:.0f}", f"{1000 * r['fill_height_m']:.0f}",
          f"{1000 * r['surface_std_m']:.1f}", q(r["linear_speed_m_s_q50_99_max"], 1000, 1),
          q(r["angular_speed_rad_s_q50_99_max"], 1, 2), q(r["drift_m_q50_99_max"], 1000, 1))
         for t, r in report["terrains"].items()])


def bench_train_lines(report: dict, threads: int) -> list:
    """`excavrl bench train`: the rates as a table, then whether the goal is met."""
    from .bench_train import summary_rows

    table = text_table(f"bench train ({threads} threads, batch 256; matmul peak "
                       f"{report['matmul_peak_gflops']:.0f} GFLOP/s)", ("variant", "agent-updates/s", "how"),
                       [(name, f"{rate:.1f}", how) for name, rate, how in summary_rows(report)])
    goal = report["goal"]
    return [table, f"goal >= {goal['updates_per_s']} updates/s: "
            + (f"met by {', '.join(goal['met_by'])}" if goal["met_by"] else "not met by any variant")]


def extraction_table(report: dict):
    """`excavrl data check-extraction`: the replay error per terrain and over all."""
    keys = ("step_position_error_median_m", "step_position_error_p95_m", "episode_max_position_error_median_m",
            "episode_max_position_error_p95_m")
    return text_table("extraction replay error (mm)",
                      ("terrain", "episodes", "step median", "step p95", "episode max median", "episode max p95"),
                      [(name, str(r["episodes"]), *[f"{1e3 * r[k]:.2f}" for k in keys])
                       for name, r in {**report["per_terrain"], "all": report["all"]}.items()])


def compare_sources_table(report: dict, episodes: int):
    """`excavrl data compare-sources`: both demonstrators per terrain and their paired difference."""
    rows = []
    for name, r in report["terrains"].items():
        sc, te = r["scripted"], r["teleop"]
        low, high = r["return_difference_ci95"]
        rows.append((name, f"{sc['return_mean']:.1f} +- {sc['return_std']:.1f}",
                     f"{te['return_mean']:.1f} +- {te['return_std']:.1f}",
                     f"{sc['success_rate']:.2f} / {te['success_rate']:.2f}",
                     f"{r['return_difference_mean']:+.1f} [{low:+.1f}, {high:+.1f}]", r["verdict"]))
    return text_table(f"demonstrators on {episodes} shared seeds (return: mean +- std)",
                      ("terrain", "scripted", "teleop", "success s / t", "teleop - scripted [95% CI]", "verdict"), rows)
