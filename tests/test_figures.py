"""The figures explain themselves: log axes carry readable labels over the whole range."""

import numpy as np
import pytest

from hbao_warp import figures


@pytest.mark.parametrize("lo, hi, expected", [
    (0.075, 0.17, [0.08, 0.1, 0.12, 0.15]),  # less than a decade: finer round numbers
    (0.04, 2.6, [0.05, 0.1, 0.2, 0.5, 1.0, 2.0]),
    (1e-3, 10.0, [1e-3, 1e-2, 0.1, 1.0, 10.0]),  # four decades: the decades alone
    (0.081, 0.086, [0.081, 0.082, 0.083, 0.084, 0.085, 0.086]),
    (0.0, 1.0, []),
])
def test_log_ticks_are_round_and_at_least_four(lo, hi, expected):
    assert figures.log_ticks(lo, hi) == pytest.approx(expected, rel=1e-12)


def sweep_rows():
    """A sweep's rows whose RMSE runs from 0.075 to 0.17: within one decade, above and below 0.1."""
    rows = []
    for d in (2, 4, 8, 16):
        for s in (2, 4, 8, 16):
            rows.append(dict(scene="courtyard", width=96, height=72, estimator="hbao", formulation="horizon",
                             directions=d, steps=s, blur=False, rmse=0.07 + 0.3 / (d * s) ** 0.7,
                             ms_total=0.01 * d * s, clock="cpu-wall", device="cpu"))
    return rows


@pytest.mark.parametrize("plot", ["pareto", "convergence"])
def test_log_axes_label_values_above_and_below_a_tenth(plot):
    rows = sweep_rows()
    fig = figures.pareto_plot(rows) if plot == "pareto" else figures.convergence_plot(rows)
    fig.canvas.draw()
    ax = fig.axes[0]
    assert ax.get_yscale() == "log"
    lo, hi = ax.get_ylim()
    labelled = [(t, label.get_text()) for t, label in zip(ax.get_yticks(), ax.get_yticklabels())
                if label.get_text() and lo <= t <= hi]
    values = [t for t, _ in labelled]
    assert len(values) >= 4 and min(values) < 0.1 < max(values), labelled
    # Written plainly, as the values they are: no powers of ten.
    assert all(float(text) == pytest.approx(t) for t, text in labelled), labelled
    assert np.all(np.diff(values) > 0)


def test_scene_knowledge_has_its_own_markers_and_colours():
    """Rows that read a guard band, depth layers or fallback rays get their own marker, and the
    layered estimators their own colour, apart from the one-layer rows of the same method."""
    base = dict(scene="courtyard", width=96, height=72, formulation="horizon", directions=8, steps=8, blur=True,
                clock="cpu-wall", device="cpu", guard_band="0", layers=1, fallback_rays=0)
    rows = [dict(base, estimator="hbao", rmse=0.1, ms_total=1.0),
            dict(base, estimator="hbao", guard_band="16", rmse=0.09, ms_total=1.1),
            dict(base, estimator="horizon_layers", layers=2, rmse=0.08, ms_total=1.3),
            dict(base, estimator="horizon_layers", layers=2, guard_band="0.1", fallback_rays=4, rmse=0.05,
                 ms_total=3.0)]
    fig = figures.pareto_plot(rows)
    ax = fig.axes[0]
    legend = [t.get_text() for t in ax.get_legend().get_texts()]
    assert {"horizon, blur on", "horizon gb, blur on", "horizon_layers L, blur on",
            "horizon_layers gb L fb, blur on"} <= set(legend), legend
    points = ax.collections
    markers = {c.get_label(): tuple(np.round(c.get_paths()[0].vertices, 3).ravel()) for c in points}
    assert len(set(markers.values())) == 4  # four shapes: square, triangle, diamond, star
    colours = {c.get_label(): tuple(np.round(c.get_facecolor()[0][:3], 3)) for c in points}
    assert colours["horizon, blur on"] == colours["horizon gb, blur on"]
    assert colours["horizon_layers L, blur on"] != colours["horizon, blur on"]
