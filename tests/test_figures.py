"""Figure helpers: readable percentages, bands around the jamming-free curves, curve grouping,
filmstrips labelled by the policy each row shows."""
import numpy as np

from excavrl.report import figures as fg
from excavrl.report.stats import jamming_free_rate


def test_variance_shares_keep_the_digits_that_matter():
    assert fg._percent(0.9986) == "99.86 %" and fg._percent(0.001) == "0.10 %"
    assert fg._percent(0.42) == "42.0 %"


def test_the_jamming_free_band_holds_the_curve_and_narrows_with_more_trials():
    rng = np.random.default_rng(0)

    def trials(n):
        return [{"max_contact_force_N": float(f), "jammed": bool(j)}
                for f, j in zip(rng.uniform(20, 80, n), rng.random(n) < 0.1, strict=True)]

    grid = np.linspace(0, 100, 50)
    few, many = trials(20), trials(400)
    lo_f, hi_f = fg._jamming_free_band(few, grid, np.random.default_rng(1))
    lo_m, hi_m = fg._jamming_free_band(many, grid, np.random.default_rng(1))
    curve = jamming_free_rate(few, grid)
    assert np.all(lo_f <= curve + 1e-12) and np.all(curve <= hi_f + 1e-12)
    assert (hi_m - lo_m).max() < 0.5 * (hi_f - lo_f).max()
    assert hi_f[-1] <= 1.0 and lo_f[0] == 0.0


def test_training_curves_group_by_method_and_terrain():
    assert fg._curve_group("policies/iql/sand/seed2") == ("iql", "sand")
    assert fg._curve_group("finetune/general_finetuned/fragmented_rocks/seed0") == ("general_finetuned",
                                                                                      "fragmented_rocks")
    assert fg._curve_group("encoders") == ("encoders", "")


def test_training_curves_show_the_trained_losses_not_the_diagnostics():
    iql = {"step": np.arange(3), "value_loss": np.ones(3), "v_mean": np.ones(3), "actor_loss": np.ones(3)}
    custom = {"step": np.arange(3), "my_loss": np.ones(3)}
    rows, cols = fg.curve_panels({"policies/iql/sand/seed0": iql, "policies/iql/sand/seed1": iql,
                                  "policies/mine/wood_blocks/seed0": custom})
    assert rows == [("iql", "value_loss"), ("iql", "actor_loss"), ("mine", "my_loss")]
    assert cols == ["sand", "wood_blocks"]


def test_a_held_out_filmstrip_row_shows_its_own_policy(tmp_path):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    def png(name):
        fig = Figure(figsize=(2, 1))
        FigureCanvasAgg(fig)
        fig.add_subplot().imshow(np.zeros((4, 8, 3)))
        fig.savefig(tmp_path / name)
        return name

    results = {"terrains": {"training": [], "held_out": ["fragmented_rocks"]}, "cells": {},
               "filmstrips": {"fragmented_rocks": {"vertical_downward": png("vd.png"),
                                                   "general_finetuned": png("gf.png")}}}
    notes: list[str] = []
    fg.filmstrips(results, tmp_path, tmp_path / "strip.png", notes)
    assert (tmp_path / "strip.png").is_file() and not notes  # both pictures read: none reported missing
