"""(K_p, K_d) stable-region figures in the style of the paper's figs. 4 and 5 (plots only).

Both gains are drawn on log axes. The region is shaded from a stable mask and its boundary is
the 0.5 contour of the mask blurred over BOUNDARY_BLUR_CELLS, on the fine log-spaced grid of
`region_grid`, so it is drawn traced rather than stepped. Figures are built with
`matplotlib.figure.Figure` (Agg), never through pyplot.
"""

from __future__ import annotations

import textwrap
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Patch
from matplotlib.text import Annotation
from matplotlib.ticker import LogLocator
from matplotlib.transforms import Bbox
from scipy.interpolate import RectBivariateSpline
from scipy.ndimage import gaussian_filter

from ..analysis.reproduction import PAPER_LIFTOFF
from ..analysis.stability import Bound, equal_gains
from ..model.parameters import Parameters
from .figures import save_png

REGION_GRID_POINTS = 320
"""Grid points per gain of `region_grid` for a Routh-Hurwitz map (about 2 px per cell on the
figure's axes; 0.1-0.3 s a map)."""
EIG_GRID_POINTS = 140
"""Grid points per gain of `region_grid` with unequal gains in a direction (the block route
fits a polynomial of degree 3 there, or falls back to eigenvalues at every cell, about
150 µs a point: about 3 s a map at worst)."""
KP_RANGE = (0.05, 1000.0)
"""K_p span of `region_grid` (V/V)."""
KD_RANGE = (1e-5, 0.3)
"""K_d span of `region_grid` (s): below the smallest K_d,min and above the largest K_d,max of
Table 1 at K_i = 0.1-10 1/s."""
METHOD_NAMES = {"routh": "Routh-Hurwitz on the modal polynomials",
                "eig": "eigenvalues of the closed-loop state matrix",
                "eig-discrete": "eigenvalues of the discrete-time closed loop, |z| < 1",
                "blocks": "Routh-Hurwitz on the closed loop's modal blocks, eigenvalues at "
                          "the boundary"}
"""Plain names of the stability_map methods."""
BOUNDARY_BLUR_CELLS = 2.0
"""Gaussian blur of the stable mask (grid cells) before its 0.5 contour is drawn: the
boundary is placed within its cell instead of stepping along cell edges."""
EDGE_PAD_FACTOR = 1.25
"""How far the axes may reach past the mask's grid (a factor)."""
TITLE_CHARS = 90
"""Longest title line (characters at 9 pt) that fits over the axes."""
MARGIN_FACTOR = 2.5
"""The axes reach this factor beyond everything drawn (region, bounds, points, boxes)."""

_REGION_COLOR = "#9ecae1"
_BOUNDARY_COLOR = "#08519c"
_BOUND_COLOR = "#d95f02"
_POINT_COLOR = "#e7298a"
_ZONE_STYLES = (("#1b9e77", "-"), ("#d95f02", "--"), ("#7570b3", ":"))
_ZONE_A_COLOR = "#a1d99b"
_ZONE_LABEL_QUANTILES = (0.35, 0.55, 0.75)


def region_grid(p: Parameters, n: int | None = None, digital: bool = False
                ) -> tuple[np.ndarray, np.ndarray]:
    """A log-spaced (K_p V/V, K_d s) grid over KP_RANGE and KD_RANGE, n points a side, or by
    default as fine as the map method for p affords: REGION_GRID_POINTS where each direction's
    gains are equal (Routh-Hurwitz on the modal loops or blocks), EIG_GRID_POINTS where
    unequal gains leave a block that needs eigenvalues at every cell, or the controller is
    digital (eigenvalues of the sampled loop at every cell)."""
    if n is None:
        n = REGION_GRID_POINTS if equal_gains(p) and not digital else EIG_GRID_POINTS
    return np.geomspace(*KP_RANGE, n), np.geomspace(*KD_RANGE, n)


def point_label(name: str, kp: float, kd: float) -> str:
    """`name (K_p, K_d s)`, and the fig. 6 gain set (K_p, K_d) it matches, if not named so."""
    text = f"{name} ({kp:g}, {kd:g} s)"
    for label, (set_kp, set_kd, _, _) in PAPER_LIFTOFF.items():
        if label != name and np.allclose((kp, kd), (set_kp, set_kd), rtol=1e-9):
            text += f" = gain set {label}"
    return text


def plot_region(mask: np.ndarray, kp: np.ndarray, kd: np.ndarray, path: str | Path,
                **options: Any) -> Path:
    """Write region_figure(mask, kp, kd, **options) as a PNG at `path` (atomically)."""
    return save_png(region_figure(mask, kp, kd, **options), path, dpi=110)


def region_figure(mask: np.ndarray, kp: np.ndarray, kd: np.ndarray, *,
                  title: str, method: str | None = None,
                  bounds: Mapping[str, Bound] | None = None,
                  points: Mapping[str, tuple[float, float]] | None = None,
                  paper_box: tuple[float, float, float, float] | None = None,
                  zones: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None,
                  twin_points: Sequence[Mapping[str, object]] | None = None) -> Figure:
    """Shade the stable set mask[len(kd), len(kp)] and mark bounds, gain points, paper ranges.

    kp, kd: increasing positive grids (V/V, s). method: the stability_map method that made
    the mask ("routh", "eig"), named in plain words in the legend.
    paper_box: (kp_min, kp_max, kd_min, kd_max) the paper states, drawn dashed (a zero
    K_d,min runs to the bottom of the axes).
    zones: (kp, kd, Ms) peak sensitivity on its own log grid (NaN where unstable); the
    ISO 14839-3 zone limits (margins.ISO_ZONE_LIMITS) are drawn as labelled contours of a
    cubic spline of 1/Ms (0 where unstable), inside the stable region, and zone A is filled.
    twin_points: verdict-sweep points (keys kp, kd, twin_stable, eig_stable, near_boundary):
    circle = twin stable, X = twin unstable; open = in the band; red = the twin and the
    eigenvalue verdict disagree.
    """
    kp, kd = np.asarray(kp, dtype=float), np.asarray(kd, dtype=float)
    keep = kd > 0.0  # a K_d = 0 row has no place on a log axis
    mask, kd = np.asarray(mask, dtype=bool)[keep], kd[keep]
    fig = Figure(figsize=(7.5, 7.0))
    FigureCanvasAgg(fig)
    ax = fig.subplots()
    ax.set_xscale("log")
    ax.set_yscale("log")
    for axis in (ax.xaxis, ax.yaxis):  # minor ticks at 2 and 5: a third of their cost
        axis.set_minor_locator(LogLocator(subs=(2.0, 5.0)))
    handles: list[object] = []
    if mask.any():
        # the blur puts the 0.5 level inside the boundary cells, not on their edges
        field = gaussian_filter(mask.astype(float), sigma=BOUNDARY_BLUR_CELLS, mode="nearest")
        ax.contourf(kp, kd, field, levels=[0.5, 1.5], colors=[_REGION_COLOR])
        ax.contour(kp, kd, field, levels=[0.5], colors=[_BOUNDARY_COLOR], linewidths=1.3)
    handles += [Patch(color=_REGION_COLOR, label="stable" + (
                    f" ({METHOD_NAMES.get(method, method)})" if method else "")),
                Line2D([], [], color=_BOUNDARY_COLOR, lw=1.3, label="stability boundary")]
    _set_limits(ax, mask, kp, kd, bounds, points, paper_box, twin_points)
    if zones is not None:
        handles += _draw_zones(ax, mask, kp, kd, *zones)
    if twin_points:
        handles += _draw_twin_points(ax, twin_points)
    if paper_box is not None:
        handles.append(_draw_paper_box(ax, paper_box))
    if bounds:
        handles.append(_draw_bounds(ax, mask, kp, kd, bounds))
    if points:
        for name, (x, y) in points.items():
            ax.plot(x, y, "s", ms=6, color=_POINT_COLOR, zorder=5)
            ax.annotate(point_label(name, x, y), (x, y), xytext=(7, 0),
                        textcoords="offset points", fontsize=8, ha="left", va="center",
                        zorder=6,
                        bbox={"boxstyle": "round,pad=0.15", "fc": "white", "ec": "none",
                              "alpha": 0.8})
        handles.append(Line2D([], [], ls="none", marker="s", ms=6, color=_POINT_COLOR,
                              label="gain points (K_p, K_d)"))
    ax.set_xlabel("K_p (V/V)")
    ax.set_ylabel("K_d (s)")
    ax.set_title(_wrap(title, TITLE_CHARS), fontsize=9)
    ax.grid(True, which="major", alpha=0.35)
    ax.grid(True, which="minor", alpha=0.12)
    ax.legend(handles=handles, loc="upper center", bbox_to_anchor=(0.5, -0.11), fontsize=7,
              ncols=2, frameon=False)
    fig.set_layout_engine("tight")
    _keep_labels_apart(fig, ax)
    fig.set_layout_engine("none")  # laid out by that draw: saving need not measure it again
    return fig


_LABEL_PLACES = ((1, 0, "left", "center"), (-1, 0, "right", "center"),
                 (0, 1, "center", "bottom"), (0, -1, "center", "top"),
                 (1, 1, "left", "bottom"), (1, -1, "left", "top"),
                 (-1, 1, "right", "bottom"), (-1, -1, "right", "top"))
"""Places tried for a label around its point: (x, y direction, ha, va)."""


def _wrap(text: str, width: int) -> str:
    """Each line of `text` wrapped to at most `width` characters, in lines of equal length."""
    out = []
    for line in text.splitlines():
        n = -(-len(line) // width)
        out.append(textwrap.fill(line, min(width, -(-len(line) // n) + 8)) if n > 1 else line)
    return "\n".join(out)


def _keep_labels_apart(fig: Figure, ax: Axes) -> None:
    """Place each annotation at its own offset or, if that runs out of the axes or onto an
    earlier label or any labelled point, at the first of _LABEL_PLACES that does not."""
    renderer = fig.canvas.get_renderer()
    fig.get_layout_engine().execute(fig)  # the layout, from text extents: no full draw
    frame = ax.get_window_extent(renderer)
    labels = [c for c in ax.texts if isinstance(c, Annotation)]
    anchors = [ax.transData.transform(a.xy) for a in labels]
    taken: list[Bbox] = [Bbox.from_bounds(x - 5.0, y - 5.0, 10.0, 10.0) for x, y in anchors]

    def free(box: Bbox) -> bool:
        return (frame.x0 <= box.x0 and box.x1 <= frame.x1 and frame.y0 <= box.y0
                and box.y1 <= frame.y1 and not any(box.overlaps(t) for t in taken))

    for ann in labels:
        first = (ann.xyann, ann.get_ha(), ann.get_va())
        distance = max(float(np.hypot(*ann.xyann)), 7.0)
        options = [first] + [((distance * dx, distance * dy), ha, va)
                             for dx, dy, ha, va in _LABEL_PLACES]
        for offset, ha, va in [*options, first]:  # none free: back to its own place
            ann.xyann = offset
            ann.set_ha(ha)
            ann.set_va(va)
            if free(ann.get_window_extent(renderer)):
                break
        taken.append(ann.get_window_extent(renderer))


def _set_limits(ax: Axes, mask: np.ndarray, kp: np.ndarray, kd: np.ndarray,
                bounds: Mapping[str, Bound] | None,
                points: Mapping[str, tuple[float, float]] | None,
                paper_box: tuple[float, float, float, float] | None,
                twin_points: Sequence[Mapping[str, object]] | None) -> None:
    """Axes around everything drawn, MARGIN_FACTOR wider, at most EDGE_PAD_FACTOR past the
    grid (so that markers on its edge are whole)."""
    xs: list[float] = []
    ys: list[float] = []
    if mask.any():
        rows, cols = np.flatnonzero(mask.any(axis=1)), np.flatnonzero(mask.any(axis=0))
        xs += [kp[cols[0]], kp[cols[-1]]]
        ys += [kd[rows[0]], kd[rows[-1]]]
    for b in (bounds or {}).values():
        xs.append(b.at_kp)
        ys.append(b.at_kd)
    for x, y in (points or {}).values():
        xs.append(x)
        ys.append(y)
    if paper_box is not None:
        xs += list(paper_box[:2])
        ys += [v for v in paper_box[2:] if v > 0]
    for pt in twin_points or ():
        xs.append(float(pt["kp"]))
        ys.append(float(pt["kd"]))
    if not xs:
        return
    pad = EDGE_PAD_FACTOR
    ax.set_xlim(max(min(xs) / MARGIN_FACTOR, kp[0] / pad),
                min(max(xs) * MARGIN_FACTOR, kp[-1] * pad))
    ax.set_ylim(max(min(ys) / MARGIN_FACTOR, kd[0] / pad),
                min(max(ys) * MARGIN_FACTOR, kd[-1] * pad))


def _draw_paper_box(ax: Axes, box: tuple[float, float, float, float]) -> Line2D:
    x0, x1, y0, y1 = box
    bottom = ax.get_ylim()[0]
    label = "paper's stated ranges"
    if y0 <= 0.0:
        y0 = bottom
        label += " (K_d,min = 0: open below)"
    ax.plot([x0, x0, x1, x1], [bottom if y0 == bottom else y0, y1, y1, y0], "k--", lw=1.0)
    if y0 > bottom:
        ax.plot([x0, x1], [y0, y0], "k--", lw=1.0)
    return Line2D([], [], color="k", ls="--", lw=1.0, label=label)


def _draw_bounds(ax: Axes, mask: np.ndarray, kp: np.ndarray, kd: np.ndarray,
                 bounds: Mapping[str, Bound]) -> Line2D:
    """Bound markers, each labelled outwards from the region's centre; bounds reached at the
    same gain pair share one label."""
    rows, cols = np.nonzero(mask)
    if rows.size:
        centre = np.array([np.log10(kp[cols]).mean(), np.log10(kd[rows]).mean()])
    else:
        centre = np.log10([np.sqrt(kp[0] * kp[-1]), np.sqrt(kd[0] * kd[-1])])
    spans = np.log10([ax.get_xlim()[1] / ax.get_xlim()[0], ax.get_ylim()[1] / ax.get_ylim()[0]])
    groups: list[tuple[np.ndarray, list[Bound]]] = []
    for b in bounds.values():
        at = np.log10([b.at_kp, b.at_kd])
        for where, members in groups:
            if np.all(np.abs(at - where) / spans < 0.02):
                members.append(b)
                break
        else:
            groups.append((at, [b]))
    for at, members in groups:
        x, y = 10.0 ** at
        ax.plot(x, y, "o", ms=5, color=_BOUND_COLOR, zorder=5)
        out = (at - centre) / spans
        out = out / max(float(np.hypot(*out)), 1e-12)
        ha = "left" if out[0] > 0.35 else "right" if out[0] < -0.35 else "center"
        va = "bottom" if out[1] > 0.35 else "top" if out[1] < -0.35 else "center"
        text = "\n".join(f"{b.name} = {b.value:.4g} ({b.limiting_mode})" for b in members)
        ax.annotate(text, (x, y), xytext=tuple(14.0 * out), textcoords="offset points",
                    ha=ha, va=va, fontsize=7, zorder=6,
                    bbox={"boxstyle": "round,pad=0.2", "fc": "white", "ec": _BOUND_COLOR,
                          "lw": 0.6, "alpha": 0.9})
    return Line2D([], [], ls="none", marker="o", ms=5, color=_BOUND_COLOR,
                  label="bounds of the stable region (limiting mode)")


def _draw_zones(ax: Axes, mask: np.ndarray, kp: np.ndarray, kd: np.ndarray,
                zkp: np.ndarray, zkd: np.ndarray, ms: np.ndarray) -> list[object]:
    """ISO 14839-3 peak-sensitivity contours (Ms = 3, 4, 5), labelled, and zone A filled."""
    from ..analysis.margins import ISO_ZONE_LIMITS

    inverse = np.where(np.isfinite(ms), 1.0 / np.asarray(ms, dtype=float), 0.0)
    if not inverse.any():
        return []
    spline = RectBivariateSpline(np.log(zkd), np.log(zkp), inverse, kx=3, ky=3)
    inside_x = (kp >= zkp[0]) & (kp <= zkp[-1])
    inside_y = (kd >= zkd[0]) & (kd <= zkd[-1])
    x, y = kp[inside_x], kd[inside_y]
    field = spline(np.log(y), np.log(x))
    field[~mask[np.ix_(inside_y, inside_x)]] = np.nan
    ms_fine = 1.0 / np.where(field > 0.0, field, np.nan)
    limits = [limit for limit, _ in ISO_ZONE_LIMITS]
    ax.contourf(x, y, np.where(ms_fine < limits[0], 1.0, np.nan), levels=[0.5, 1.5],
                colors=[_ZONE_A_COLOR], alpha=0.7)
    handles: list[object] = [Patch(color=_ZONE_A_COLOR, alpha=0.7,
                                   label=f"zone A (Ms < {limits[0]:g})")]
    for k, ((limit, zone), (color, style)) in enumerate(zip(ISO_ZONE_LIMITS, _ZONE_STYLES,
                                                           strict=True)):
        upper = chr(ord(zone) + 1)
        cs = ax.contour(x, y, ms_fine, levels=[limit], colors=[color], linewidths=1.1,
                        linestyles=[style])
        vertices = [seg for seg in cs.allsegs[0] if len(seg)]
        if vertices:  # one label per contour on its lower branch, staggered in K_p
            xy = np.log10(np.concatenate(vertices))
            lower = xy[xy[:, 1] <= np.median(xy[:, 1])]
            target = np.quantile(lower[:, 0], _ZONE_LABEL_QUANTILES[k % 3])
            ax.clabel(cs, fmt={limit: f"Ms {limit:g}"}, fontsize=7, inline_spacing=2,
                      manual=[tuple(10.0 ** lower[np.argmin(np.abs(lower[:, 0] - target))])])
        handles.append(Line2D([], [], color=color, ls=style, lw=1.1,
                              label=f"Ms = {limit:g}: zone {zone} | {upper}"))
    return handles


def _draw_twin_points(ax: Axes, points: Sequence[Mapping[str, object]]) -> list[Line2D]:
    """Twin verdicts: circle stable, X unstable; open in the band; red where they disagree."""
    styles: dict[str, dict[str, object]] = {}
    for pt in points:
        stable = bool(pt["twin_stable"])
        agree = stable == bool(pt["eig_stable"])
        band = bool(pt.get("near_boundary"))
        color = "#222222" if agree else "#e31a1c"
        label = ("twin stable" if stable else "twin unstable") + (", in band" if band else "") \
            + ("" if agree else " (disagrees)")
        style = {"marker": "o" if stable else "X", "ms": 6 if stable else 7, "color": color,
                 "mfc": "none" if band else color, "mew": 1.2, "ls": "none"}
        ax.plot([pt["kp"]], [pt["kd"]], zorder=7, **style)
        styles.setdefault(label, style)
    return [Line2D([], [], label=label, **style) for label, style in styles.items()]
