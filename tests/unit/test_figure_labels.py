"""Every axis of the sweep maps names a quantity and its unit from one table (issue 22, item 11):
bridge/core/channels.py QUANTITIES, through label()."""

import numpy as np
import pandas as pd
import pytest

from bridge.core.channels import QUANTITIES, label
from bridge.sweep import plots

META = {"scenario": "cartesian", "axes": [{"key": "suboptimal.V_M1", "log": False},
                                          {"key": "scenario.rate_hz", "log": True}]}


@pytest.fixture
def figures(monkeypatch):
    """The figures the plot functions would save, kept open for the test."""
    kept = []
    monkeypatch.setattr(plots, "_save", lambda fig, path, tight=True: kept.append(fig) or path)
    yield kept
    for fig in kept:
        plots.plt.close(fig)


def _grid() -> pd.DataFrame:
    rows = [{"suboptimal.V_M1": v, "scenario.rate_hz": r, "controller": "suboptimal",
             "reaching_time_s": np.nan if v < 20 else 0.8, "converged": v >= 20,
             "max_abs_s1_after_1s": 1e-3 / r, "vm_conditions_ok": v > 47}
            for v in (10.0, 30.0, 50.0) for r in (1000.0, 2000.0)]
    return pd.DataFrame(rows)


def test_every_quantity_has_a_name_and_the_label_shows_its_unit():
    for key, q in QUANTITIES.items():
        assert q.comment, key
        assert label(key).endswith(f"[{q.unit}]") if q.unit else label(key) == q.comment
    assert label("suboptimal.V_M1") == "V_M1, sub-optimal gain of channel 1 [N/s]"
    assert "no unit in bridge/core/channels.py" in label("no.such.key")  # seen, not hidden


def test_heatmap_axes_and_colour_bar_carry_units_and_white_cells_are_explained(figures, tmp_path):
    plots.heatmap(_grid(), META, "suboptimal.V_M1", "scenario.rate_hz", "reaching_time_s",
                  tmp_path / "x.png")
    fig = figures[0]
    ax, bar = fig.axes
    assert ax.get_xlabel() == "V_M1, sub-optimal gain of channel 1 [N/s]"
    assert ax.get_ylabel() == "control rate 1/tau [Hz]"
    assert bar.get_ylabel() == "reaching time of s1, s2 [s]"
    assert any("white: no run with a finite value" in t.get_text() for t in fig.texts)


def test_a_flag_is_mapped_as_a_probability(figures, tmp_path):
    plots.heatmap(_grid(), META, "suboptimal.V_M1", "scenario.rate_hz", "converged",
                  tmp_path / "x.png")
    assert figures[0].axes[1].get_ylabel() == "P(converged) over the draws [1]"


def test_line_plot_against_tau_labels_both_axes(figures, tmp_path):
    plots.line_plot(_grid(), META, "scenario.rate_hz", "max_abs_s1_after_1s", tmp_path / "x.png",
                    tau=True)
    ax = figures[0].axes[0]
    assert (ax.get_xlabel(), ax.get_ylabel()) == ("sampling period tau [s]",
                                                  "max |s1| after 1 s [m/s]")


def test_draw_panels_have_two_line_titles_that_do_not_run_into_each_other(figures, tmp_path):
    df = pd.DataFrame({"plant.mu": [0.1, 0.2, 0.1, 0.2], "plant.m1": [1.0, 2.0, 1.5, 1.2],
                       "surfaces.adaptive": [False, False, True, True],
                       "converged": [True, False, True, True]})
    meta = {"scenario": "cartesian-adaptive", "axes": []}
    plots.draw_scatter(df, meta, "plant.mu", "plant.m1", "converged", "surfaces.adaptive",
                       tmp_path / "x.png")
    fig = figures[0]
    titles = [ax.get_title() for ax in fig.axes[:2]]
    assert titles == ["adaptive sliding outputs (16): False\nP(converged) = 0.50 over 2 draws",
                      "adaptive sliding outputs (16): True\nP(converged) = 1.00 over 2 draws"]
    fig.canvas.draw()  # the titles' boxes, as drawn, do not overlap
    boxes = [ax.title.get_window_extent() for ax in fig.axes[:2]]
    assert boxes[0].x1 < boxes[1].x0
    assert fig.axes[0].get_xlabel() == "Coulomb friction coefficient mu [1]"
