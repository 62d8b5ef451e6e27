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
