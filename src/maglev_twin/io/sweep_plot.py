"""`sweep.png`: a verdict map of a grid sweep, or a scatter of a Monte Carlo one.

Each point is drawn with its verdict's marker: the twin's verdict when the sweep runs the twin,
otherwise the linear model's (stable, unstable, not finite). In a Monte Carlo sweep that
evaluates the linear model, the markers' colour is the least damping ratio (colour bar). When
the sweep evaluates the linear model on a grid, the cells where it is stable are shaded behind
the markers (at full resolution). A grid's first two keys are the axes (one key: a strip along
x); any further keys give one panel per combination of their values (the first MAX_PANELS).
Numeric keys spanning a factor of 10 or more get a log axis; other values are placed in order
and labelled. Large sweeps are thinned for the markers only, and the title says so: 1 in k
values of a grid key (at most MAX_MARKERS_PER_AXIS per axis), the first MAX_SCATTER Monte
Carlo samples.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Patch
from matplotlib.ticker import NullFormatter

from .sweep import Sweep

STYLES: dict[str, tuple[str, str]] = {
    # verdict: (marker, colour)
    "levitated": ("o", "tab:green"),
    "saturated": ("s", "tab:orange"),
    "touchdown": ("v", "tab:purple"),
    "unstable": ("X", "tab:red"),
    "linear: stable": ("o", "tab:blue"),
    "linear: unstable": ("x", "tab:red"),
    "linear: not finite": ("d", "tab:gray"),
}
MAX_MARKERS_PER_AXIS = 60
MAX_SCATTER = 5000
MAX_PANELS = 12
SHADE = "#cfe3f5"


def _verdicts(columns: dict[str, list[Any]], evaluate: tuple[str, ...]) -> np.ndarray:
    if "twin" in evaluate:
        return np.array(columns["verdict"], dtype=object)
    return np.array(["linear: not finite" if s is None else
                     "linear: stable" if s else "linear: unstable"
                     for s in columns["linear_stable"]], dtype=object)


def _positions(values: list[Any], kind: str) -> tuple[np.ndarray, bool, list[str] | None]:
    """(x positions, log axis, tick labels for non-numeric values) of one key's values."""
    if kind in ("int", "float"):
        x = np.asarray(values, dtype=float)
        log = bool(np.all(x > 0) and x.max() / x.min() >= 10)
        return x, log, None
    labels = list(dict.fromkeys(str(v) for v in values))
    return np.array([labels.index(str(v)) for v in values], dtype=float), False, labels


def _edges(x: np.ndarray, log: bool) -> np.ndarray:
    """Cell edges around sorted distinct positions (geometric midpoints on a log axis)."""
    y = np.log10(x) if log else x
    if y.size == 1:
        edges = np.array([y[0] - 0.5, y[0] + 0.5])
    else:
        mid = 0.5 * (y[1:] + y[:-1])
        edges = np.concatenate([[2 * y[0] - mid[0]], mid, [2 * y[-1] - mid[-1]]])
    return 10.0**edges if log else edges


def _style_axis(ax: Any, which: str, log: bool, labels: list[str] | None) -> None:
    if log:
        getattr(ax, f"set_{which}scale")("log")
        getattr(ax, f"{which}axis").set_minor_formatter(NullFormatter())
    if labels is not None:
        getattr(ax, f"set_{which}ticks")(range(len(labels)), labels)


def _markers(ax: Any, x: np.ndarray, y: np.ndarray, verdicts: np.ndarray, size: float,
             seen: set[str], shade: np.ndarray | None = None) -> Any:
    """One scatter per verdict, in its marker and colour; with `shade`, the colour shows
    that value instead (viridis, shared range; NaN grey). Returns the last scatter."""
    drawn = None
    finite = shade[np.isfinite(shade)] if shade is not None else np.array([])
    limits = (finite.min(), finite.max()) if finite.size else (0.0, 1.0)
    for verdict, (marker, colour) in STYLES.items():
        mask = verdicts == verdict
        if mask.any():
            style = ({"c": colour} if shade is None else
                     {"c": shade[mask], "cmap": _viridis_grey(), "vmin": limits[0],
                      "vmax": limits[1], "plotnonfinite": True})
            drawn = ax.scatter(x[mask], y[mask], s=size, marker=marker, linewidths=1.0,
                               zorder=3, **style)
            seen.add(verdict)
    return drawn


def _viridis_grey() -> Any:
    from matplotlib import colormaps

    return colormaps["viridis"].with_extremes(bad="tab:gray")


def short_key(key: str) -> str:
    """An axis label for a dotted key: without the `parameters.` / `parameters.control.`
    prefix (the table's column keeps the full key)."""
    for prefix in ("parameters.control.", "parameters."):
        if key.startswith(prefix):
            return key[len(prefix):]
    return key


def _grid_panels(fig: Figure, sweep: Sweep, columns: dict[str, list[Any]],
                 verdicts: np.ndarray, seen: set[str]) -> list[str]:
    """Draw the panels of a grid sweep; returns notes for the title."""
    assert sweep.axes is not None
    shape = [len(a) for a in sweep.axes]
    notes = []
    xs, logx, xlabels = _positions(list(sweep.axes[0]), sweep.kinds[0])
    if len(shape) == 1:
        ys, logy, ylabels = np.zeros(1), False, None
    else:
        ys, logy, ylabels = _positions(list(sweep.axes[1]), sweep.kinds[1])
    nx, ny = shape[0], (shape[1] if len(shape) > 1 else 1)
    rest = shape[2:]
    n_panels = math.prod(rest)
    if n_panels > MAX_PANELS:
        notes.append(f"first {MAX_PANELS} of {n_panels} panels")
    shown = min(n_panels, MAX_PANELS)
    ncols = min(shown, 3)
    nrows = -(-shown // ncols)
    fig.set_size_inches(8.5 if ncols > 1 else 7.5, 6.0 if nrows == 1 else 1.2 + 2.4 * nrows)
    axes = fig.subplots(nrows, ncols, squeeze=False, sharex=True, sharey=True)
    ox, oy = np.argsort(xs, kind="stable"), np.argsort(ys, kind="stable")
    sx, sy = -(-nx // MAX_MARKERS_PER_AXIS), -(-ny // MAX_MARKERS_PER_AXIS)
    if sx > 1 or sy > 1:
        notes.append(f"markers on 1 in {sx} x and 1 in {sy} y values; shading: all points")
    cube = verdicts.reshape(nx, ny, n_panels)
    stable = (np.array([bool(s) for s in columns["linear_stable"]]).reshape(nx, ny, n_panels)
              if "linear_stable" in columns else None)
    panel_width_pt = 72 * 6.5 / ncols
    diameter = 0.5 * panel_width_pt / max(-(-nx // sx), -(-ny // sy))
    size = float(np.clip(diameter**2, 4.0, 300.0))
    for r, ax in enumerate(axes.ravel()[:shown]):
        if stable is not None:
            cells = np.where(stable[ox][:, oy, r].T, 1.0, np.nan)
            ax.pcolormesh(_edges(xs[ox], logx), _edges(ys[oy], logy), cells,
                          cmap=_one_colour(), vmin=0, vmax=1, zorder=1)
        gx, gy = np.meshgrid(xs[ox][::sx], ys[oy][::sy], indexing="ij")
        _markers(ax, gx.ravel(), gy.ravel(), cube[ox][:, oy, r][::sx, ::sy].ravel(), size,
                 seen)
        if rest:
            index = np.unravel_index(r, rest)
            ax.set_title(", ".join(f"{short_key(k)} = {sweep.axes[2 + i][int(j)]}"
                                   for i, (k, j) in enumerate(zip(sweep.keys[2:], index,
                                                                  strict=True))),
                         fontsize=8)
    for ax in axes.ravel()[shown:]:
        ax.set_visible(False)
    first = axes[0, 0]
    _style_axis(first, "x", logx, xlabels)
    _style_axis(first, "y", logy, ylabels)
    for ax in axes[-1, :]:
        ax.set_xlabel(short_key(sweep.keys[0]))
    for ax in axes[:, 0]:
        if len(shape) > 1:
            ax.set_ylabel(short_key(sweep.keys[1]))
        else:
            ax.set_yticks([])
    return notes


def _one_colour() -> Any:
    from matplotlib.colors import ListedColormap

    return ListedColormap([SHADE])


def _scatter(fig: Figure, sweep: Sweep, columns: dict[str, list[Any]], verdicts: np.ndarray,
             seen: set[str]) -> list[str]:
    """Draw a Monte Carlo sweep; returns notes for the title."""
    n = min(len(verdicts), MAX_SCATTER)
    notes = [f"first {n} of {len(verdicts)} samples"] if n < len(verdicts) else []
    ax = fig.subplots()
    x = np.asarray(columns[sweep.keys[0]][:n], dtype=float)
    y = (np.asarray(columns[sweep.keys[1]][:n], dtype=float) if len(sweep.keys) > 1
         else np.zeros(n))
    damping = columns.get("least_damping_ratio")
    shade = (None if damping is None else
             np.array([np.nan if d is None else d for d in damping[:n]], dtype=float))
    drawn = _markers(ax, x, y, verdicts[:n], 36.0 if n <= 200 else 10.0, seen, shade)
    if shade is not None and drawn is not None:
        fig.colorbar(drawn, ax=ax, label="least damping ratio of the linear model")
    ax.set_xlabel(short_key(sweep.keys[0]))
    if len(sweep.keys) > 1:
        ax.set_ylabel(short_key(sweep.keys[1]))
        if len(sweep.keys) > 2:
            notes.append(f"projected on the first two of {len(sweep.keys)} keys")
    else:
        ax.set_yticks([])
    return notes


def sweep_figure(sweep: Sweep, table: str | Path) -> Figure:
    """The figure of a sweep's results table (Parquet): verdict map or scatter, legend."""
    import pyarrow.parquet as pq

    linear = "linear" in sweep.evaluate
    wanted = [*sweep.keys, "verdict" if "twin" in sweep.evaluate else None,
              "linear_stable" if linear else None,
              "least_damping_ratio" if linear and not sweep.is_grid else None]
    columns = pq.read_table(table, columns=[c for c in wanted if c]).to_pydict()
    verdicts = _verdicts(columns, sweep.evaluate)
    fig = Figure(figsize=(8.5, 6.0), layout="constrained")
    seen: set[str] = set()
    notes = (_grid_panels(fig, sweep, columns, verdicts, seen) if sweep.is_grid
             else _scatter(fig, sweep, columns, verdicts, seen))
    kind = "grid" if sweep.is_grid else "Monte Carlo"
    what = "twin verdicts" if "twin" in sweep.evaluate else "linear-model verdicts"
    fig.suptitle(f"{Path(sweep.source).stem}: {kind} of {sweep.n_points} points, {what}"
                 + (f"\n({'; '.join(notes)})" if notes else ""), fontsize=10)
    shaded = linear and not sweep.is_grid  # marker colours show the damping ratio
    handles = [Line2D([], [], linestyle="", marker=STYLES[v][0],
                      color="black" if shaded else STYLES[v][1], label=v)
               for v in STYLES if v in seen]
    if sweep.is_grid and any(columns.get("linear_stable", ())):
        handles.append(Patch(facecolor=SHADE, label="linear model stable"))
    fig.legend(handles=handles, loc="outside right upper", fontsize=8)
    return fig


__all__ = ["sweep_figure"]
