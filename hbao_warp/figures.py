"""Figures of sweeps and error images: the Pareto front, AO against the reference, convergence.

Every function builds a :class:`matplotlib.figure.Figure` on the Agg canvas (no pyplot, no
global backend change, nothing left open) and returns it; :func:`savefig` writes one. In a
notebook, ``display(fig)`` shows it.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from . import metrics

# One colour per method: the two HBAO formulations and the baseline estimators.
FORMULATION_COLORS = {"horizon": "tab:blue", "split": "tab:orange", "gtao": "tab:green", "bitmask": "tab:purple",
                      "ssao_so": "tab:red", "horizon_layers": "teal", "bitmask_layers": "indigo"}
# One colour per speed variant (sweep.variant_tag: half resolution, deinterleaved, fast math).
VARIANT_COLORS = {"fm": "tab:cyan", "di": "tab:olive", "di fm": "tab:brown", "half": "tab:pink", "half fm": "tab:gray",
                  "half di": "gold", "half di fm": "navy"}
BLUR_MARKERS = {False: "o", True: "s"}
# One marker per kind of scene knowledge beyond one depth layer (sweep.knowledge_tag: guard band,
# depth layers, fallback rays); rows with it show the blur by their edge (black: on) instead.
KNOWLEDGE_MARKERS = {("gb",): "^", ("L",): "D", ("gb", "L"): "h", ("fb",): "P", ("gb", "fb"): "X", ("L", "fb"): "p",
                     ("gb", "L", "fb"): "*"}
ERROR_CMAP = "RdBu_r"


def _figure(width: float, height: float) -> Figure:
    fig = Figure(figsize=(width, height), layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def _finite(value):
    try:
        v = float(value)
    except (TypeError, ValueError):
        return None
    return v if math.isfinite(v) else None


def _method(row) -> str:
    """The HBAO formulation, or the baseline estimator's name for rows of another estimator."""
    estimator = row.get("estimator") or "hbao"
    return str(row.get("formulation")) if estimator == "hbao" else str(estimator)


def _color(method: str, variant: str) -> str:
    return VARIANT_COLORS.get(variant, "black") if variant else FORMULATION_COLORS.get(method, "tab:gray")


def _variant(row) -> str:
    from .sweep import variant_tag

    return variant_tag(row)


def _knowledge(row) -> tuple:
    """The kinds of scene knowledge a row reads: a sub-tuple of ("gb", "L", "fb")."""
    from .sweep import knowledge_tag

    kinds = {word.rstrip("0123456789.") for word in knowledge_tag(row).split()}
    return tuple(k for k in ("gb", "L", "fb") if k in kinds)


def _label(row) -> str:
    from .sweep import config_label

    return config_label(row)


def _valid(rows, x, y):
    return [r for r in rows if _finite(r.get(x)) is not None and _finite(r.get(y)) is not None]


def _log_if_positive(ax, axis: str, values) -> None:
    if values and min(values) > 0:
        (ax.set_xscale if axis == "x" else ax.set_yscale)("log")
        _plain_log_ticks(ax, axis)


# Mantissas of the labelled ticks of a log axis, coarsest first: the first set that puts at least
# four ticks on the axis is used, so an axis spanning less than a decade (RMSE 0.075 to 0.17) is
# labelled 0.08, 0.1, 0.12, 0.15 instead of carrying one label, 0.1.
LOG_TICK_MANTISSAS = ((1.0,), (1.0, 2.0, 5.0), (1.0, 1.5, 2.0, 3.0, 5.0, 7.0),
                      (1.0, 1.2, 1.5, 2.0, 2.5, 3.0, 4.0, 5.0, 6.0, 8.0), tuple(1.0 + 0.1 * i for i in range(90)))


def log_ticks(lo: float, hi: float) -> list[float]:
    """The labelled ticks of a log axis from ``lo`` to ``hi`` (both > 0): round numbers, at least
    four of them where the finest mantissas allow (see :data:`LOG_TICK_MANTISSAS`)."""
    lo, hi = sorted((float(lo), float(hi)))
    if not (lo > 0 and math.isfinite(hi)):
        return []
    decades = range(math.floor(math.log10(lo)) - 1, math.ceil(math.log10(hi)) + 1)
    ticks: list[float] = []
    for mantissas in LOG_TICK_MANTISSAS:
        ticks = [float(f"{m * 10.0 ** e:.6g}") for e in decades for m in mantissas]
        ticks = [t for t in ticks if lo * (1 - 1e-9) <= t <= hi * (1 + 1e-9)]
        if len(ticks) >= 4:
            break
    return ticks


def _plain_log_ticks(ax, axis: str) -> None:
    """Label a log axis with round numbers written plainly (0.08, 0.1, 0.12, not 10^-1), at
    least four of them (:func:`log_ticks`), and keep unlabelled minor ticks for the grid."""
    from matplotlib.ticker import FuncFormatter, Locator, LogLocator, NullFormatter

    class ReadableLogLocator(Locator):
        def __call__(self):
            return self.tick_values(*self.axis.get_view_interval())

        def tick_values(self, vmin, vmax):
            return log_ticks(vmin, vmax)

    target = ax.xaxis if axis == "x" else ax.yaxis
    target.set_major_locator(ReadableLogLocator())
    target.set_major_formatter(FuncFormatter(lambda v, _: f"{v:g}"))
    target.set_minor_locator(LogLocator(subs="auto"))
    target.set_minor_formatter(NullFormatter())


def _clock_note(rows) -> str:
    clocks = sorted({str(r.get("clock")) for r in rows if r.get("clock")})
    devices = sorted({str(r.get("device")) for r in rows if r.get("device")})
    return ", ".join(clocks + devices)


def pareto_plot(rows, frontier=None, x: str = "ms_total", y: str = "rmse", title: str | None = None,
                log: bool = True, label_frontier: bool = True) -> Figure:
    """Error against time of every row, the Pareto frontier as a line, its points labelled.

    Points are coloured by formulation or estimator, or by speed variant (half resolution,
    deinterleaved, fast math: :data:`VARIANT_COLORS`), and shaped by blur (circle off, square on)
    or, for rows that read more than one depth layer, by the scene knowledge they read (guard band,
    layers, fallback rays: :data:`KNOWLEDGE_MARKERS`, blur on with a black edge); rows whose ``x``
    or ``y`` is missing are left out. ``frontier`` defaults to ``pareto(rows, x, y)``.
    ``log`` uses logarithmic axes (where all values are positive).
    """
    from .sweep import pareto

    rows = list(rows)
    valid = _valid(rows, x, y)
    frontier = pareto(rows, x, y) if frontier is None else _valid(frontier, x, y)
    fig = _figure(7.5, 5.0)
    ax = fig.add_subplot()
    groups = {}
    for r in valid:
        groups.setdefault((_method(r), _variant(r), _knowledge(r), bool(r.get("blur"))), []).append(r)
    for (formulation, variant, knowledge, blur), members in sorted(groups.items()):
        color = _color(formulation, variant)
        # A variant of another method than "horizon" (half-resolution "split") is drawn hollow.
        hollow = bool(variant) and formulation != "horizon"
        marker = KNOWLEDGE_MARKERS[knowledge] if knowledge else BLUR_MARKERS[blur]
        edge = ("black" if blur else color) if knowledge else color
        name = " ".join([formulation] + ([variant] if variant else []) + list(knowledge))
        ax.scatter([float(r[x]) for r in members], [float(r[y]) for r in members],
                   c="none" if hollow else color, edgecolors=edge, marker=marker, s=34 if knowledge else 28,
                   alpha=0.75, label=f"{name}, blur {'on' if blur else 'off'}", zorder=2)
    if frontier:
        fx = [float(r[x]) for r in frontier]
        fy = [float(r[y]) for r in frontier]
        ax.plot(fx, fy, color="black", linewidth=1.2, zorder=1, label="Pareto frontier")
        if label_frontier:
            for r, px, py in zip(frontier, fx, fy):
                ax.annotate(_label(r), (px, py), textcoords="offset points", xytext=(5, 4), fontsize=8)
    if log:
        _log_if_positive(ax, "x", [float(r[x]) for r in valid])
        _log_if_positive(ax, "y", [float(r[y]) for r in valid])
    note = _clock_note(valid)
    ax.set_xlabel(f"{x} [ms]" + (f"  ({note})" if note else "") if x.startswith("ms") else x)
    ax.set_ylabel(y)
    ax.grid(True, which="both", alpha=0.3)
    if valid:
        ax.legend(fontsize=8)
    scenes = sorted({str(r.get("scene")) for r in valid})
    ax.set_title(title or f"speed against accuracy: {', '.join(scenes)}")
    return fig


def image_grid(ao, ref, mask, titles=("HBAO", "reference", "signed error (HBAO - reference)"),
               limit: float | None = None, title: str | None = None) -> Figure:
    """AO, reference and their signed error side by side; the error in a diverging colormap
    symmetric about 0 (red: HBAO too bright) with a colour bar. Background is grey.

    ``limit`` is the colour range of the error, default the 99th percentile of |error|.
    """
    err = metrics.error_map(ao, ref, mask)  # validates shapes and values
    mask = np.asarray(mask).astype(bool)
    if limit is None:
        limit = float(np.percentile(np.abs(err[mask]), 99)) if mask.any() else 1.0
    limit = max(float(limit), 1e-3)
    if len(titles) != 3:
        raise ValueError(f"titles must name the 3 panels, got {len(titles)}")
    h, w = mask.shape
    fig = _figure(3 * 3.6, 3.6 * h / w + 0.6)
    axes = fig.subplots(1, 3)
    import matplotlib

    grey = matplotlib.colormaps["gray"].with_extremes(bad="0.55")
    diverging = matplotlib.colormaps[ERROR_CMAP].with_extremes(bad="0.55")
    for ax, img, name in zip(axes[:2], (ao, ref), titles[:2]):
        ax.imshow(np.ma.masked_where(~mask, np.asarray(img, dtype=np.float64)), cmap=grey, vmin=0.0, vmax=1.0,
                  interpolation="nearest")
        ax.set_title(name, fontsize=10)
    im = axes[2].imshow(np.ma.masked_where(~mask, err), cmap=diverging, vmin=-limit, vmax=limit,
                        interpolation="nearest")
    axes[2].set_title(titles[2], fontsize=10)
    for ax in axes:
        ax.set_xticks([])
        ax.set_yticks([])
    fig.colorbar(im, ax=axes[2], shrink=0.85, label="visibility error")
    if title:
        fig.suptitle(title)
    return fig


def convergence_plot(rows, y: str = "rmse", title: str | None = None) -> Figure:
    """``y`` against samples per pixel (directions x steps) on log-log axes, one line per
    formulation, speed variant and blur setting (and per scene and resolution, if the rows hold
    several).

    Where several configurations share a sample count (2 x 8 and 8 x 2), the line goes through
    the best of them; every configuration is also drawn as a faint point.
    """
    valid = [r for r in _valid(rows, "directions", y) if _finite(r.get("steps")) is not None and float(r[y]) > 0]
    fig = _figure(7.0, 4.8)
    ax = fig.add_subplot()
    views = sorted({(str(r.get("scene")), r.get("width"), r.get("height")) for r in valid})
    groups = {}
    for r in valid:
        key = (str(r.get("scene")), r.get("width"), r.get("height"), _method(r), _variant(r), bool(r.get("blur")))
        groups.setdefault(key, []).append(r)
    for (scene, w, h, formulation, variant, blur), members in sorted(groups.items()):
        samples = np.array([float(r["directions"]) * float(r["steps"]) for r in members])
        values = np.array([float(r[y]) for r in members])
        xs = np.unique(samples)
        best = np.array([values[samples == s].min() for s in xs])
        color = _color(formulation, variant)
        label = f"{formulation}{' ' + variant if variant else ''}, blur {'on' if blur else 'off'}"
        if len(views) > 1:
            label = f"{scene} {w}x{h}: {label}"
        ax.plot(xs, best, color=color, linestyle="--" if blur else "-", marker=BLUR_MARKERS[blur], label=label)
        ax.scatter(samples, values, color=color, alpha=0.25, s=12)
    if valid:
        ax.set_xscale("log")
        ax.set_yscale("log")
        _plain_log_ticks(ax, "x")
        _plain_log_ticks(ax, "y")
        ax.legend(fontsize=8)
    ax.set_xlabel("samples per pixel (directions x steps)")
    ax.set_ylabel(y)
    ax.grid(True, which="both", alpha=0.3)
    ax.set_title(title or f"convergence of {y}")
    return fig


def savefig(fig: Figure, path, dpi: int = 150) -> Path:
    """Write ``fig`` to ``path`` (format from the suffix), creating folders; return the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=dpi)
    return path
